"""AZ-style drive logic on its register image (no transport), on a manual clock."""

from __future__ import annotations

import pytest

from drivers.protocol import az_map
from drivers.protocol.az_map import ORIENTAL_AZ as M
from drivers.protocol.az_map import join32, split32
from sim.clock import ManualClock
from sim.faults import FaultBoard
from sim.modbus_drive import AzDrive, DriveSilentError
from sim.motion import Axis, AxisConfig, move_time

SCALE = 10000.0


def _drive(start: float = 150.0) -> tuple[AzDrive, ManualClock, FaultBoard]:
    clock = ManualClock()
    faults = FaultBoard(clock=clock.now)
    axis = Axis(AxisConfig(name="x", home_speed=100.0, home_accel=1000.0, home_latch=0.2,
                           start=start), clock)
    return AzDrive(axis, faults, "x", SCALE), clock, faults


def _read32(drive: AzDrive, reg: az_map.Register) -> int:
    words = drive.handle(3, reg.address, 2, None)
    assert isinstance(words, list)
    return join32(words[0], words[1], reg.signed)


def _status(drive: AzDrive) -> int:
    return _read32(drive, M.output_status) & 0xFFFF


def _direct_data(target: int, speed: int = 2_000_000, acc: int = 20_000_000,
                 dec: int = 20_000_000, op: int = az_map.OPERATION_ABSOLUTE,
                 trigger: int = 1) -> list[int]:
    words: list[int] = []
    for value, signed in ((0, False), (op, False), (target, True), (speed, False), (acc, False),
                          (dec, False), (1000, False), (trigger, False)):
        words.extend(split32(value, signed))
    return words


def _input(drive: AzDrive, bits: int) -> object:
    return drive.handle(6, M.input_command.address + 1, 1, [bits])


def _home(drive: AzDrive, clock: ManualClock) -> None:
    assert _input(drive, az_map.INPUT_ZHOME) is None
    _input(drive, 0)
    clock.advance(3.0)


def test_power_up_status_is_ready_not_homed() -> None:
    drive, _, _ = _drive()
    status = _status(drive)
    assert status & az_map.OUTPUT_READY
    assert not status & az_map.OUTPUT_HOME_END
    assert not status & (az_map.OUTPUT_ALM_A | az_map.OUTPUT_MOVE)
    assert _read32(drive, M.feedback_position) == 0
    assert _read32(drive, M.present_alarm) == 0


def test_zhome_flags_home_end_only_when_done() -> None:
    drive, clock, _ = _drive(start=150.0)
    assert _input(drive, az_map.INPUT_ZHOME) is None
    status = _status(drive)
    assert status & az_map.OUTPUT_SYS_BSY and status & az_map.OUTPUT_MOVE
    assert not status & (az_map.OUTPUT_HOME_END | az_map.OUTPUT_READY)
    duration = move_time(150.0, 100.0, 1000.0, 1000.0) + 0.2
    clock.advance(duration - 0.05)
    assert not _status(drive) & az_map.OUTPUT_HOME_END
    clock.advance(0.1)
    status = _status(drive)
    assert status & az_map.OUTPUT_HOME_END and status & az_map.OUTPUT_READY
    assert _read32(drive, M.feedback_position) == 0
    assert drive.axis.position(clock.now()) == 0.0


def test_direct_data_move_with_trigger() -> None:
    drive, clock, _ = _drive()
    _home(drive, clock)
    target = 1_234_567  # 123.4567 mm
    assert drive.handle(16, M.operation_data_number.address, 16, _direct_data(target)) is None
    status = _status(drive)
    assert status & az_map.OUTPUT_MOVE and not status & az_map.OUTPUT_IN_POS
    clock.advance(move_time(123.4567, 200.0, 2000.0, 2000.0) + 1e-6)
    status = _status(drive)
    assert status & az_map.OUTPUT_IN_POS and status & az_map.OUTPUT_READY
    assert _read32(drive, M.feedback_position) == target
    assert _read32(drive, M.command_position) == target
    assert _read32(drive, M.trigger) == 0  # the trigger reads back 0 once taken


def test_start_bit_and_incremental_move() -> None:
    drive, clock, _ = _drive()
    _home(drive, clock)
    words = _direct_data(100_000, op=az_map.OPERATION_INCREMENTAL, trigger=0)
    assert drive.handle(16, M.operation_data_number.address, 16, words) is None
    for _ in range(2):
        assert _input(drive, az_map.INPUT_START) is None
        _input(drive, 0)
        clock.advance(1.0)
    assert _read32(drive, M.feedback_position) == 200_000


def test_feedback_speed_while_moving() -> None:
    drive, clock, _ = _drive()
    _home(drive, clock)
    drive.handle(16, M.operation_data_number.address, 16, _direct_data(2_000_000))
    clock.advance(0.5)
    assert _read32(drive, M.feedback_speed) == 2_000_000


def test_exception_codes_a_drive_sends() -> None:
    drive, clock, faults = _drive()
    _home(drive, clock)
    beyond = int(303.0 * SCALE)
    assert drive.handle(16, 0x58, 16, _direct_data(beyond)) == az_map.EXC_ILLEGAL_VALUE
    assert drive.handle(16, 0x58, 16, _direct_data(1000, speed=0)) == az_map.EXC_ILLEGAL_VALUE
    assert drive.handle(16, 0x5A, 2, [0, 7]) == az_map.EXC_ILLEGAL_VALUE  # operation type
    assert drive.handle(16, 0x64, 2, [0, 1001]) == az_map.EXC_ILLEGAL_VALUE  # current
    assert drive.write(M.output_status.address, [0, 1]) == az_map.EXC_ILLEGAL_ADDRESS
    assert drive.write(0x70, [1]) == az_map.EXC_ILLEGAL_ADDRESS
    faults.apply({"kind": "drive_alarm", "axis": "x", "code": 0x30})
    assert drive.handle(16, 0x58, 16, _direct_data(1000)) == az_map.EXC_DEVICE_FAILURE
    assert _input(drive, az_map.INPUT_ZHOME) == az_map.EXC_DEVICE_FAILURE


def test_injected_alarm_and_reset() -> None:
    drive, _clock, faults = _drive()
    faults.apply({"kind": "drive_alarm", "axis": "x", "code": 0x30})
    status = _status(drive)
    assert status & az_map.OUTPUT_ALM_A and not status & az_map.OUTPUT_READY
    assert _read32(drive, M.present_alarm) == 0x30
    _input(drive, az_map.INPUT_ALM_RST)
    _input(drive, 0)
    assert _read32(drive, M.present_alarm) == 0
    assert _status(drive) & az_map.OUTPUT_READY


def test_estop_alarm_cannot_be_reset_while_pressed() -> None:
    drive, _clock, faults = _drive()
    faults.apply({"kind": "estop", "on": True})
    assert _read32(drive, M.present_alarm) == az_map.ALARM_EMERGENCY_STOP
    _input(drive, az_map.INPUT_ALM_RST)
    _input(drive, 0)
    assert _read32(drive, M.present_alarm) == az_map.ALARM_EMERGENCY_STOP
    faults.apply({"kind": "estop", "on": False})
    _input(drive, az_map.INPUT_ALM_RST)
    assert _read32(drive, M.present_alarm) == 0


def test_silent_drive_and_injected_exceptions() -> None:
    drive, clock, faults = _drive()
    faults.apply({"kind": "drive_silent", "axis": "x", "seconds": 2.0})
    with pytest.raises(DriveSilentError):
        drive.handle(3, 0x7E, 2, None)
    clock.advance(2.1)
    assert isinstance(drive.handle(3, 0x7E, 2, None), list)
    faults.apply({"kind": "modbus_exception", "axis": "x", "code": 6, "count": 2})
    assert drive.handle(3, 0x7E, 2, None) == 6
    assert drive.handle(16, 0x58, 16, _direct_data(0)) == 6
    assert isinstance(drive.handle(3, 0x7E, 2, None), list)


def test_stop_and_free() -> None:
    drive, clock, _ = _drive()
    _home(drive, clock)
    drive.handle(16, 0x58, 16, _direct_data(2_500_000))
    clock.advance(0.3)
    _input(drive, az_map.INPUT_STOP)
    _input(drive, 0)
    clock.advance(1.0)
    stopped = _read32(drive, M.feedback_position)
    assert 0 < stopped < 2_500_000
    assert not _status(drive) & az_map.OUTPUT_MOVE
    _input(drive, az_map.INPUT_FREE)
    assert not _status(drive) & az_map.OUTPUT_READY
    assert drive.handle(16, 0x58, 16, _direct_data(0)) == az_map.EXC_DEVICE_FAILURE
    _input(drive, 0)
    assert _status(drive) & az_map.OUTPUT_READY
