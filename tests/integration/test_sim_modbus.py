"""An independent Modbus client (Debian's ``mbpoll``, libmodbus) reads and writes the X/Y drive
registers of the sim process over TCP, and sees the exceptions a real drive sends."""

from __future__ import annotations

import re
import shutil
import subprocess
import time
from collections.abc import Iterator

import pytest

from drivers.protocol import az_map
from drivers.protocol.az_map import ORIENTAL_AZ as M
from drivers.protocol.az_map import split32
from tests.support.simproc import SimProcess

pytestmark = pytest.mark.skipif(
    shutil.which("mbpoll") is None,
    reason="mbpoll is not installed (Debian package 'mbpoll'; .ci/run installs it)",
)


@pytest.fixture(scope="module")
def sim() -> Iterator[SimProcess]:
    with SimProcess("--time-scale", "10") as proc:
        yield proc


def _mbpoll(sim: SimProcess, device: int, ref: int, *args: str,
            values: tuple[int, ...] = ()) -> subprocess.CompletedProcess[str]:
    ep = sim.ready["modbus"]["tcp"]
    command = ["mbpoll", "-m", "tcp", "-p", str(ep["port"]), "-a", str(device), "-r", str(ref),
               "-o", "1", *args]
    if not values:
        command.append("-1")
    command.append(ep["host"])
    command.extend(str(v) for v in values)
    return subprocess.run(command, capture_output=True, text=True, timeout=20, check=False)


def _read(sim: SimProcess, device: int, address: int, count: int = 1,
          kind: str = "4") -> list[int]:
    """Read holding registers at 0-based ``address`` (mbpoll references are 1-based)."""
    extra = ["-B"] if kind == "4:int" else []
    done = _mbpoll(sim, device, address + 1, "-c", str(count), "-t", kind, *extra)
    assert done.returncode == 0, done.stderr
    return [int(v) for v in re.findall(r"^\[\d+\]:\s+(-?\d+)", done.stdout, re.M)]


def _write(sim: SimProcess, device: int, address: int,
           *values: int) -> subprocess.CompletedProcess[str]:
    return _mbpoll(sim, device, address + 1, "-t", "4", values=values)


def _status(sim: SimProcess, device: int) -> int:
    return _read(sim, device, M.output_status.address + 1)[0]


def _wait_status(sim: SimProcess, device: int, bit: int, timeout: float = 10.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = _status(sim, device)
        if status & bit:
            return status
        time.sleep(0.05)
    raise TimeoutError(f"device {device}: status bit {bit:#06x} never set")


def _direct_data(target: int, trigger: int = 1) -> tuple[int, ...]:
    words: list[int] = []
    for value in (0, az_map.OPERATION_ABSOLUTE, target, 2_000_000, 20_000_000, 20_000_000,
                  1000, trigger):
        words.extend(split32(value))
    return tuple(words)


def test_read_status_and_positions(sim: SimProcess) -> None:
    for device in sim.ready["modbus"]["devices"].values():
        status = _status(sim, device)
        assert status & az_map.OUTPUT_READY
        assert not status & az_map.OUTPUT_ALM_A
        (alarm,) = _read(sim, device, M.present_alarm.address, kind="4:int")
        assert alarm == 0


def test_home_and_move_by_direct_data(sim: SimProcess) -> None:
    device = sim.ready["modbus"]["devices"]["y"]
    done = _write(sim, device, M.input_command.address + 1, az_map.INPUT_ZHOME)
    assert done.returncode == 0, done.stderr
    _write(sim, device, M.input_command.address + 1, 0)
    _wait_status(sim, device, az_map.OUTPUT_HOME_END)
    target = 1_000_000  # 100.0000 mm
    done = _write(sim, device, M.operation_data_number.address, *_direct_data(target))
    assert done.returncode == 0, done.stderr
    _wait_status(sim, device, az_map.OUTPUT_IN_POS)
    assert _read(sim, device, M.feedback_position.address, kind="4:int") == [target]
    axes = sim.control({"cmd": "status"})["axes"]
    assert axes["y"]["position"] == pytest.approx(100.0)


def test_exception_replies(sim: SimProcess) -> None:
    device = sim.ready["modbus"]["devices"]["x"]
    gap = _mbpoll(sim, device, 0x0070 + 1, "-c", "2", "-t", "4")
    assert gap.returncode != 0 and "Illegal data address" in gap.stderr
    read_only = _write(sim, device, M.output_status.address + 1, 1)
    assert read_only.returncode != 0 and "Illegal data address" in read_only.stderr
    # home first: a target beyond the hard limit is then refused
    _write(sim, device, M.input_command.address + 1, az_map.INPUT_ZHOME)
    _write(sim, device, M.input_command.address + 1, 0)
    _wait_status(sim, device, az_map.OUTPUT_HOME_END)
    beyond = _write(sim, device, M.operation_data_number.address,
                    *_direct_data(int(310.0 * 10000)))
    assert beyond.returncode != 0 and "Illegal data value" in beyond.stderr
    sim.control({"cmd": "fault", "kind": "drive_alarm", "axis": "x", "code": 0x30})
    in_alarm = _write(sim, device, M.operation_data_number.address, *_direct_data(10_000))
    assert in_alarm.returncode != 0 and "failure" in in_alarm.stderr.lower()
    assert _read(sim, device, M.present_alarm.address, kind="4:int") == [0x30]
    _write(sim, device, M.input_command.address + 1, az_map.INPUT_ALM_RST)
    _write(sim, device, M.input_command.address + 1, 0)
    assert _read(sim, device, M.present_alarm.address, kind="4:int") == [0]
