"""Faults injected through the sim's control endpoint, the typed error each driver must raise,
and recovery once the fault clears, in the same process (no restart)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from drivers.axis import Axis
from drivers.camera import SimCamera
from drivers.errors import (
    CameraError,
    CommunicationTimeout,
    DriveAlarm,
    ModbusExceptionError,
)
from drivers.protocol.az_map import ALARM_POSITION_DEVIATION
from drivers.protocol.cia402 import emcy_code
from tests.support.simproc import SimProcess
from tests.unit.drivers.sim_axes import sim_axis

TIME_SCALE = 10.0


@pytest.fixture(scope="module")
def sim() -> Iterator[SimProcess]:
    with SimProcess("--time-scale", str(TIME_SCALE)) as proc:
        yield proc


def fault(sim: SimProcess, **command: Any) -> None:
    reply = sim.control({"cmd": "fault", **command})
    assert reply["ok"], reply


def eventually(check: Callable[[], Any], timeout: float = 3.0) -> Any:
    """Retry ``check`` until it stops raising (the recovery path); its last error otherwise."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return check()
        except (CommunicationTimeout, DriveAlarm):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.02)


def ready_axis(axis: Axis) -> Axis:
    axis.enable()
    axis.home(10.0)
    return axis


ALARM_CASES = [("modbus-tcp", "x", ALARM_POSITION_DEVIATION),
               ("modbus-rtu", "y", ALARM_POSITION_DEVIATION),
               ("canopen-socketcand", "z", emcy_code(ALARM_POSITION_DEVIATION)),
               ("canopen-slcan", "theta", emcy_code(ALARM_POSITION_DEVIATION))]


@pytest.mark.parametrize(("backend", "name", "code"), ALARM_CASES,
                         ids=[f"{b}-{n}" for b, n, _ in ALARM_CASES])
def test_drive_alarm_mid_move_raises_drive_alarm_then_recovers(
        sim: SimProcess, backend: str, name: str, code: int) -> None:
    with sim_axis(sim.ready, backend, name) as axis:
        ready_axis(axis)
        far, back = (-9.0, -1.0) if name == "z" else (150.0, 10.0)
        axis.move_to(far, velocity=abs(far) / 3.0)  # 3 s machine time from home (0)
        time.sleep(0.05)
        fault(sim, kind="drive_alarm", axis=name, code=ALARM_POSITION_DEVIATION)
        with pytest.raises(DriveAlarm) as info:
            axis.wait_in_position(5.0)
        assert info.value.axis == name and info.value.code == code
        assert axis.status.alarm_code == code and axis.status.alarm_text
        axis.reset_alarm()
        axis.enable()
        assert axis.status.alarm_code == 0
        axis.move_to(back)
        axis.wait_in_position(5.0)
        assert axis.position == pytest.approx(back, abs=1e-3)


@pytest.mark.parametrize("backend", ["modbus-tcp", "modbus-rtu"])
def test_a_start_refused_by_a_drive_in_alarm_names_the_alarm(sim: SimProcess,
                                                             backend: str) -> None:
    """An AZ drive in alarm answers a start with exception 4; the driver says which alarm."""
    with sim_axis(sim.ready, backend, "x") as axis:
        ready_axis(axis)
        fault(sim, kind="drive_alarm", axis="x", code=ALARM_POSITION_DEVIATION)
        with pytest.raises(DriveAlarm) as info:
            axis.move_to(20.0)
        assert info.value.code == ALARM_POSITION_DEVIATION
        assert isinstance(info.value.__cause__, ModbusExceptionError)
        assert info.value.__cause__.code == 4
        axis.reset_alarm()
        axis.enable()
        axis.move_to(20.0)
        axis.wait_in_position(5.0)


SILENT_CASES = [("modbus-tcp", "x"), ("modbus-rtu", "y"), ("canopen-socketcand", "z"),
                ("canopen-slcan", "theta")]


@pytest.mark.parametrize(("backend", "name"), SILENT_CASES,
                         ids=[f"{b}-{n}" for b, n in SILENT_CASES])
def test_drive_silent_3s_raises_communication_timeout_then_recovers(
        sim: SimProcess, backend: str, name: str) -> None:
    # short enough that the 0.3 s (real) silence is seen, long enough for a loaded machine
    options = ({"timeout": 0.1, "retries": 1} if backend.startswith("modbus")
               else {"status_timeout": 0.1})
    with sim_axis(sim.ready, backend, name, **options) as axis:
        eventually(lambda: ready_axis(axis), timeout=5.0)
        fault(sim, kind="drive_silent", axis=name, seconds=3.0)  # 0.3 s real at scale 10
        with pytest.raises(CommunicationTimeout) as info:
            _silent_probe(axis)  # only a silent drive makes this time out
        assert info.value.part == name
        assert isinstance(info.value, TimeoutError)
        status = eventually(lambda: axis.status, timeout=3.0)
        assert status.enabled and status.alarm_code == 0
        target = -2.0 if name == "z" else 5.0

        def move() -> None:  # the short test timeouts may trip on a loaded machine: retry
            axis.move_to(target)
            axis.wait_in_position(5.0)

        eventually(move, timeout=5.0)
        assert axis.position == pytest.approx(target, abs=1e-3)


def _silent_probe(axis: Axis) -> None:
    """Keep asking for status until the silence shows (CANopen: TPDOs go stale)."""
    deadline = time.monotonic() + 3.0 / TIME_SCALE
    while time.monotonic() < deadline:
        axis.status  # noqa: B018
        time.sleep(0.005)


@pytest.mark.parametrize("backend", ["modbus-tcp", "modbus-rtu"])
def test_modbus_exception_names_register_and_drive_then_recovers(
        sim: SimProcess, backend: str) -> None:
    with sim_axis(sim.ready, backend, "x") as axis:
        ready_axis(axis)
        fault(sim, kind="modbus_exception", axis="x", code=4, count=1)
        with pytest.raises(ModbusExceptionError) as info:
            axis.move_to(20.0)
        err = info.value
        assert err.part == "x" and err.code == 4
        assert "operation_data_number@0x0058" in err.register and "trigger@0x0066" in err.register
        assert "server device failure" in str(err)
        axis.move_to(20.0)
        axis.wait_in_position(5.0)
        assert axis.position == pytest.approx(20.0, abs=1e-3)


@pytest.mark.parametrize("backend", ["canopen-socketcand", "canopen-slcan"])
def test_can_frame_loss_is_retried_or_raised_then_recovers(sim: SimProcess,
                                                            backend: str) -> None:
    with sim_axis(sim.ready, backend, "theta", status_timeout=0.3, sdo_timeout=0.1) as axis:
        ready_axis(axis)
        # a few lost frames (set-point, ack or SDO): the driver's bounded retries absorb them
        for target in (15.0, -15.0):
            fault(sim, kind="can_frame_loss", count=3)
            axis.move_to(target)
            axis.wait_in_position(5.0)
            assert axis.position == pytest.approx(target, abs=1e-3)
        # every frame lost: a typed timeout, not a hang
        fault(sim, kind="can_frame_loss", rate=1.0)
        with pytest.raises(CommunicationTimeout) as info:
            axis.move_to(30.0)
        assert info.value.part == "theta"
        fault(sim, kind="clear")
        eventually(lambda: axis.status, timeout=3.0)
        axis.move_to(30.0)
        axis.wait_in_position(5.0)
        assert axis.position == pytest.approx(30.0, abs=1e-3)


def test_camera_that_returns_no_frame_raises_camera_error_then_recovers(sim: SimProcess
                                                                        ) -> None:
    ep = sim.ready["camera"]
    with SimCamera(ep["host"], ep["port"], "bottom") as cam:
        first = cam.grab()
        fault(sim, kind="camera_missing", camera="bottom", count=1)
        with pytest.raises(CameraError) as info:
            cam.grab()
        assert info.value.camera == "bottom" and "no frame" in str(info.value)
        again = cam.grab()
        assert again.image.shape == first.image.shape == (640, 640)
        assert again.seq > first.seq
