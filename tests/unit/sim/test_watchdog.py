"""Communication watchdogs on an injected wall clock: the CommWatchdog itself and the AZ-style
drive's communication timeout (alarm 0x85). The CiA 402 heartbeat consumer is tested in
``test_cia402.py`` on the CAN hub."""

from __future__ import annotations

import pytest

from drivers.protocol import az_map
from drivers.protocol.az_map import ORIENTAL_AZ as M
from drivers.protocol.az_map import join32, split32
from sim.clock import ManualClock
from sim.faults import FaultBoard
from sim.modbus_drive import AzDrive, DriveSilentError
from sim.motion import Axis, AxisConfig
from sim.watchdog import CommWatchdog

SCALE = 10000.0


# --- CommWatchdog -----------------------------------------------------------------------------
def test_watchdog_waits_for_the_first_kick_then_trips_once() -> None:
    wall = ManualClock()
    dog = CommWatchdog(wall.now)
    dog.set_time(0.1)
    wall.advance(5.0)
    assert not dog.monitoring and not dog.expired()  # not kicked yet: not watching
    dog.kick()
    wall.advance(0.099)
    assert not dog.expired()
    wall.advance(0.002)
    assert dog.expired()
    assert not dog.expired()  # once
    assert not dog.heard_since_trip()
    wall.advance(10.0)
    assert not dog.expired()  # silent on: no repeated trip
    dog.kick()
    assert dog.heard_since_trip() and dog.monitoring


def test_watchdog_kicks_keep_it_quiet_and_zero_is_off() -> None:
    wall = ManualClock()
    dog = CommWatchdog(wall.now)
    dog.kick()  # no time set: nothing to watch
    wall.advance(1.0)
    assert not dog.expired()
    dog.set_time(0.05)
    dog.kick()
    for _ in range(100):
        wall.advance(0.04)
        dog.kick()
        assert not dog.expired()
    dog.set_time(0.0)
    dog.kick()
    wall.advance(100.0)
    assert not dog.expired() and not dog.monitoring
    with pytest.raises(ValueError, match="watchdog time"):
        dog.set_time(-1.0)


# --- AZ-style drive: communication timeout ------------------------------------------------------
def _drive() -> tuple[AzDrive, ManualClock, ManualClock]:
    machine, wall = ManualClock(), ManualClock()
    faults = FaultBoard(clock=machine.now)
    axis = Axis(AxisConfig(name="x", home_speed=100.0, home_accel=1000.0, home_latch=0.2,
                           start=150.0, quick_stop_decel=8000.0), machine)
    return AzDrive(axis, faults, "x", SCALE, wall=wall.now), machine, wall


def _read32(drive: AzDrive, reg: az_map.Register) -> int:
    words = drive.handle(3, reg.address, 2, None)
    assert isinstance(words, list)
    return join32(words[0], words[1], reg.signed)


def _write32(drive: AzDrive, reg: az_map.Register, value: int) -> object:
    return drive.handle(16, reg.address, 2, list(split32(value, reg.signed)))


def _input(drive: AzDrive, bits: int) -> object:
    return drive.handle(6, M.input_command.address + 1, 1, [bits])


def _start_move(drive: AzDrive, target_mm: float) -> None:
    words: list[int] = []
    for value in (0, az_map.OPERATION_ABSOLUTE, round(target_mm * SCALE), 2_000_000,
                  20_000_000, 20_000_000, 1000, 1):
        words.extend(split32(value))
    assert drive.handle(16, M.operation_data_number.address, len(words), words) is None


def test_comm_timeout_register_reads_back_and_is_off_by_default() -> None:
    drive, _, wall = _drive()
    assert _read32(drive, M.comm_timeout) == 0
    wall.advance(3600.0)
    drive.check_watchdog()
    assert drive.axis.alarm == 0  # 0 = off
    assert _write32(drive, M.comm_timeout, 250) is None
    assert _read32(drive, M.comm_timeout) == 250
    assert drive.comm_watch.time == pytest.approx(0.25)


def test_silence_trips_alarm_0x85_and_stops_the_axis_at_once() -> None:
    drive, machine, wall = _drive()
    assert _input(drive, az_map.INPUT_ZHOME) is None
    _input(drive, 0)
    machine.advance(3.0)
    _write32(drive, M.comm_timeout, 100)  # ms
    _start_move(drive, 280.0)
    for _ in range(20):  # requests every 90 ms keep it quiet
        machine.advance(0.01)
        wall.advance(0.09)
        _read32(drive, M.output_status)
        drive.check_watchdog()
    assert drive.axis.alarm == 0 and drive.axis.is_moving(machine.now())
    wall.advance(0.099)
    drive.check_watchdog()  # the sim's tick: no request comes
    assert drive.axis.alarm == 0
    wall.advance(0.003)
    t_trip = machine.now()
    v = drive.axis.velocity(t_trip)
    drive.check_watchdog()
    assert drive.axis.alarm == az_map.ALARM_COMM_TIMEOUT
    stops = [e for e in drive.axis.motion_log() if e["event"] == "stop"]
    assert [(s["kind"], s["t"]) for s in stops] == [("watchdog", t_trip)]
    machine.advance(abs(v) / 8000.0 + 1e-6)  # quick-stop deceleration 8000 mm/s^2
    assert not drive.axis.is_moving(machine.now())
    rest = drive.axis.motion_log()[-1]
    assert rest["event"] == "rest"
    assert rest["t"] == pytest.approx(t_trip + abs(v) / 8000.0)
    # the master speaks again: the alarm is readable, starts are refused until ALM-RST
    assert _read32(drive, M.present_alarm) == 0x85
    status = _read32(drive, M.output_status)
    assert status & az_map.OUTPUT_ALM_A and not status & az_map.OUTPUT_READY
    assert az_map.alarm_text(0x85) == "RS-485 communication timeout"
    words: list[int] = []
    for value in (0, az_map.OPERATION_ABSOLUTE, 0, 2_000_000, 20_000_000, 20_000_000, 1000, 1):
        words.extend(split32(value))
    assert drive.handle(16, M.operation_data_number.address, len(words), words) == \
        az_map.EXC_DEVICE_FAILURE
    _input(drive, az_map.INPUT_ALM_RST)
    _input(drive, 0)
    assert _read32(drive, M.present_alarm) == 0
    assert _read32(drive, M.output_status) & az_map.OUTPUT_READY
    _start_move(drive, 100.0)  # moves again
    assert drive.axis.is_moving(machine.now())


def test_every_request_restarts_the_timer_and_zero_switches_it_off() -> None:
    drive, _, wall = _drive()
    _write32(drive, M.comm_timeout, 50)
    for request in (lambda: _read32(drive, M.feedback_position),
                    lambda: drive.handle(4, M.output_status.address, 2, None),
                    lambda: _input(drive, 0),
                    lambda: _write32(drive, M.speed, 1000)):
        wall.advance(0.045)
        request()
        drive.check_watchdog()
        assert drive.axis.alarm == 0
    _write32(drive, M.comm_timeout, 0)
    wall.advance(60.0)
    drive.check_watchdog()
    assert drive.axis.alarm == 0
    _write32(drive, M.comm_timeout, 50)  # the write itself starts the timer
    wall.advance(0.051)
    drive.check_watchdog()
    assert drive.axis.alarm == az_map.ALARM_COMM_TIMEOUT


def test_a_silenced_drive_hears_nothing_so_it_times_out() -> None:
    drive, _, wall = _drive()
    _write32(drive, M.comm_timeout, 100)
    drive.faults.apply({"kind": "drive_silent", "axis": "x", "seconds": 1.0})
    wall.advance(0.06)
    with pytest.raises(DriveSilentError):
        _read32(drive, M.output_status)  # not received: no kick
    wall.advance(0.06)
    drive.check_watchdog()
    assert drive.axis.alarm == az_map.ALARM_COMM_TIMEOUT
