"""Modbus link retries/reconnects with a fake pymodbus client (no sockets, injected sleep);
Axis base-class waiting with an injected clock; group moves; the folder camera."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np
import pytest
from pymodbus.exceptions import ConnectionException, ModbusIOException

from drivers.axis import move_together, wait_all
from drivers.camera import FolderCamera
from drivers.errors import CameraError, CommunicationTimeout, DriveAlarm, MotionTimeout
from drivers.modbus_link import ModbusLink
from sim.clock import ManualClock
from tests.unit.drivers.fakes import MemoryAxis


class Response:
    def __init__(self, registers: list[int] | None = None, exception_code: int = 0) -> None:
        self.registers = registers or []
        self.exception_code = exception_code

    def isError(self) -> bool:  # noqa: N802 (pymodbus API)
        return bool(self.exception_code)


class FakeClient:
    """Fails the first ``failures`` calls (shared script), then answers."""

    script: ClassVar[list[Any]] = []
    made = 0

    def __init__(self) -> None:
        FakeClient.made += 1
        self.closed = False

    def connect(self) -> bool:
        return True

    def close(self) -> None:
        self.closed = True

    def read_holding_registers(self, address: int, *, count: int, device_id: int) -> Response:
        step = FakeClient.script.pop(0) if FakeClient.script else None
        if isinstance(step, Exception):
            raise step
        if isinstance(step, Response):
            return step
        return Response(list(range(count)))


def make_link(script: list[Any], retries: int = 2) -> tuple[ModbusLink, list[float]]:
    FakeClient.script = script
    FakeClient.made = 0
    slept: list[float] = []
    return ModbusLink(FakeClient, "fake", retries=retries, sleep=slept.append), slept


def test_broken_request_reconnects_and_retries() -> None:
    link, slept = make_link([ModbusIOException("timeout"), ConnectionException("reset")])
    assert link.read_registers(1, 0x7C, 3, "status", "x") == [0, 1, 2]
    assert FakeClient.made == 3, "each failure drops the client, the retry opens a new one"
    assert slept == [link.retry_delay] * 2


def test_retries_are_bounded() -> None:
    link, _ = make_link([ModbusIOException("t")] * 5, retries=1)
    with pytest.raises(CommunicationTimeout) as info:
        link.read_registers(1, 0x7C, 3, "output_status@0x007E", "y")
    assert info.value.part == "y" and "output_status@0x007E" in str(info.value)
    assert len(FakeClient.script) == 3  # 2 tries used of 5


def test_wrong_length_reply_is_retried_then_a_protocol_error() -> None:
    from drivers.errors import ProtocolError

    link, _ = make_link([Response([1])])  # e.g. a late reply to an earlier request
    assert link.read_registers(1, 0x7C, 3, "status", "x") == [0, 1, 2]
    assert FakeClient.made == 2
    link, _ = make_link([Response([1])] * 3, retries=2)
    with pytest.raises(ProtocolError, match="returned 1 registers, expected 3"):
        link.read_registers(1, 0x7C, 3, "status", "x")


def test_wait_in_position_times_out_on_the_injected_clock() -> None:
    clock = ManualClock()
    axis = MemoryAxis("x")
    axis._clock, axis._sleep = clock.now, clock.sleep
    axis.move_to(5.0)
    axis.moving = True
    with pytest.raises(MotionTimeout) as info:
        axis.wait_in_position(0.5)
    assert isinstance(info.value, CommunicationTimeout) and isinstance(info.value, TimeoutError)
    assert 0.5 <= clock.now() < 0.6


def test_wait_in_position_raises_drive_alarm() -> None:
    axis = MemoryAxis("theta", unit="deg")
    axis.move_to(10.0)
    axis.alarm = 0x10
    with pytest.raises(DriveAlarm) as info:
        axis.wait_in_position(1.0)
    assert info.value.axis == "theta" and info.value.code == 0x10


def test_units_to_counts_and_group_wait() -> None:
    x, t = MemoryAxis("x", scale=10000), MemoryAxis("theta", unit="deg", scale=1000)
    move_together({x: 12.34567, t: -90.0}, velocity=5.0)
    assert x.calls[-1] == ("move", (123457, 50000, 1000000))
    assert t.calls[-1] == ("move", (-90000, 5000, 100000))
    wait_all([x, t], timeout=1.0)
    assert x.position == pytest.approx(12.3457) and t.position == pytest.approx(-90.0)


def test_folder_camera_replays_in_name_order(tmp_path: Path) -> None:
    for i, name in enumerate(["b.png", "a.png"]):
        cv2.imwrite(str(tmp_path / name), np.full((4, 6), 10 * (i + 1), np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    cam = FolderCamera(tmp_path, name="replay")
    first, second = cam.grab(), cam.grab()
    assert first.image.shape == (4, 6) and first.image.dtype == np.uint8
    assert int(first.image[0, 0]) == 20 and int(second.image[0, 0]) == 10  # a.png first
    assert (first.seq, second.seq) == (1, 2)
    with pytest.raises(CameraError) as info:
        cam.grab()
    assert info.value.camera == "replay"
    looping = FolderCamera(tmp_path, loop=True)
    assert [int(looping.grab().image[0, 0]) for _ in range(3)] == [20, 10, 20]
    cam.close()
    with pytest.raises(CameraError):
        FolderCamera(tmp_path / "missing")


def test_can_network_interfaces_and_a_clean_virtual_bus() -> None:
    from drivers.can_network import CanNetwork, bus_kwargs
    from drivers.errors import DriverConfigError

    assert bus_kwargs("socketcand", "can0", 500_000, "127.0.0.1", 29536)["tcp_tune"] is True
    assert bus_kwargs("slcan", "/dev/ttyACM0", 500_000)["sleep_after_open"] == 0
    assert bus_kwargs("socketcan", "can0", 500_000) == {"interface": "socketcan",
                                                        "channel": "can0"}
    with pytest.raises(DriverConfigError, match=r"^drivers\.can\.interface:"):
        bus_kwargs("pcan", "x", 500_000)
    with pytest.raises(DriverConfigError, match=r"^drivers\.can\.host:"):
        bus_kwargs("socketcand", "can0", 500_000)
    import can

    net = CanNetwork("virtual", "chipcell-unit", sync_period=0.01)
    with can.Bus(interface="virtual", channel="chipcell-unit") as listener, net:
        msg = listener.recv(timeout=1.0)  # SYNC produced by the network
        assert msg is not None and msg.arbitration_id == 0x80
    net.close()  # twice is fine


def test_homing_waits_for_a_drive_that_still_shows_the_old_home_end() -> None:
    clock = ManualClock()
    axis = MemoryAxis("x", homed=True)
    axis._clock, axis._sleep = clock.now, clock.sleep
    axis.home(timeout=5.0)  # never saw it start: "homed, at rest" must hold home_settle
    assert axis.home_settle <= clock.now() < axis.home_settle + 0.01
    slow = MemoryAxis("y", homed=False)
    slow._clock, slow._sleep = clock.now, clock.sleep
    slow._start_homing = lambda: None  # type: ignore[method-assign]
    with pytest.raises(MotionTimeout):
        slow.home(timeout=1.0)


def test_after_a_stop_waiting_means_waiting_for_rest() -> None:
    clock = ManualClock()
    axis = MemoryAxis("x")
    axis._clock, axis._sleep = clock.now, clock.sleep
    axis.move_to(50.0)
    axis.moving = True
    axis.stop()
    assert axis.target is None and axis.calls[-1] == ("stop", ())
    with pytest.raises(MotionTimeout):
        axis.wait_in_position(0.1)
    axis.moving = False
    axis.counts = axis.to_counts(12.0)  # stopped short of 50: that is fine after a stop
    axis.wait_in_position(0.1)
