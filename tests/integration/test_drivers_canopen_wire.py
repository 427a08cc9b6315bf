"""CANopen axis in one process: the sim's CiA 402 drive on a python-can ``virtual`` bus, a
recording listener on the same bus. Golden RPDO1 frames written by hand from the CiA 402
mapping in drivers/protocol/cia402.py (RPDO1 COB-ID 0x200 + node: controlword u16 LE, then
target position i32 LE); EMCY becomes DriveAlarm."""

from __future__ import annotations

import sys
import threading
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass

import can
import canopen
import pytest

from drivers.can_network import CanNetwork
from drivers.canopen_axis import CanopenAxis
from drivers.errors import DriveAlarm, MotionCancelled
from sim.cia402_drive import Cia402Drive
from sim.clock import ScaledClock
from sim.faults import FaultBoard
from sim.motion import Axis as SimAxis
from sim.motion import AxisConfig

NODE = 3
RPDO1 = 0x200 + NODE


@dataclass
class Rig:
    axis: CanopenAxis
    faults: FaultBoard
    frames: list[can.Message]


@pytest.fixture
def rig() -> Iterator[Rig]:
    channel = f"chipcell-cia402-{time.monotonic_ns()}"
    clock = ScaledClock(20.0)
    faults = FaultBoard(clock=clock.now)
    sim_axis = SimAxis(AxisConfig(name="z", soft_min=-10.0, soft_max=0.0, hard_min=-11.0,
                                  hard_max=0.5, max_speed=100.0, max_accel=2000.0,
                                  home_speed=20.0, start=-3.0), clock)
    drive_net = canopen.Network()
    drive_net.NOTIFIER_CYCLE = 0.05
    drive_net.connect(interface="virtual", channel=channel)
    drive = Cia402Drive(sim_axis, faults, "z", NODE, 10000.0, drive_net)
    drive.start()
    stop = threading.Event()

    def tick() -> None:
        while not stop.is_set():
            drive.poll()
            time.sleep(0.001)

    ticker = threading.Thread(target=tick, name="cia402-tick", daemon=True)
    ticker.start()
    frames: list[can.Message] = []
    recorder = can.Bus(interface="virtual", channel=channel)
    notifier = can.Notifier(recorder, [frames.append], timeout=0.05)
    net = CanNetwork("virtual", channel, sync_period=0.002).open()
    axis = CanopenAxis("z", net, NODE, unit="mm", scale=10000.0, default_velocity=50.0,
                       default_accel=1000.0)
    try:
        axis.connect()
        yield Rig(axis, faults, frames)
    finally:
        axis.close()
        net.close()
        notifier.stop()
        recorder.shutdown()
        stop.set()
        ticker.join(2.0)
        drive.close()
        drive_net.disconnect()


def rpdo_payloads(frames: list[can.Message], at_least: int = 0) -> list[bytes]:
    """RPDO1 payloads recorded so far (waiting up to 1 s for ``at_least`` of them: the
    recorder's notifier delivers asynchronously)."""
    deadline = time.monotonic() + 1.0
    while True:
        found = [bytes(m.data) for m in list(frames) if m.arbitration_id == RPDO1]
        if len(found) >= at_least or time.monotonic() > deadline:
            return found
        time.sleep(0.005)


def test_move_sends_the_set_point_handshake_golden_frames(rig: Rig) -> None:
    rig.axis.enable()
    rig.axis.home(timeout=5.0)
    rig.frames.clear()
    rig.axis.move_to(-2.0)  # -20000 counts = 0xFFFFB1E0
    sent = rpdo_payloads(rig.frames, at_least=3)
    time.sleep(0.05)  # nothing more may follow
    sent = rpdo_payloads(rig.frames)
    assert sent == [
        bytes.fromhex("2F00 E0B1FFFF"),  # enable operation + change immediately, bit 4 low
        bytes.fromhex("3F00 E0B1FFFF"),  # + new set-point (rising bit 4)
        bytes.fromhex("2F00 E0B1FFFF"),  # acknowledged: bit 4 low again
    ]
    rig.axis.wait_in_position(5.0)
    assert rig.axis.position == pytest.approx(-2.0, abs=1e-3)


def test_homing_ends_with_0x0f_before_the_next_set_point(rig: Rig) -> None:
    rig.axis.enable()
    rig.frames.clear()
    rig.axis.home(timeout=5.0)
    time.sleep(0.05)
    controlwords = [int.from_bytes(p[:2], "little") for p in rpdo_payloads(rig.frames)]
    assert 0x1F in controlwords, "homing starts on the rising edge of bit 4"
    assert controlwords[-1] == 0x0F, "bit 4 is cleared once homing is attained"
    assert controlwords.index(0x1F) < len(controlwords) - 1


def test_emcy_becomes_drive_alarm_and_reset_recovers(rig: Rig) -> None:
    rig.axis.enable()
    rig.axis.home(timeout=5.0)
    rig.axis.move_to(-8.0, velocity=5.0)
    rig.faults.apply({"kind": "drive_alarm", "axis": "z", "code": 0x10})
    with pytest.raises(DriveAlarm) as info:
        rig.axis.wait_in_position(5.0)
    assert info.value.code == 0x8611 and info.value.axis == "z"
    emcy = [m for m in rig.frames if m.arbitration_id == 0x80 + NODE]
    assert emcy and bytes(emcy[0].data[:2]) == bytes.fromhex("1186")
    rig.axis.reset_alarm()
    assert rig.axis.status.alarm_code == 0 and rig.axis.status.enabled
    rig.axis.move_to(-1.0)
    rig.axis.wait_in_position(5.0)
    assert rig.axis.position == pytest.approx(-1.0, abs=1e-3)


def test_quick_stop_needs_no_move_lock_and_voids_a_move_waiting_for_it(rig: Rig) -> None:
    rig.axis.enable()
    rig.axis.home(timeout=5.0)
    outcome: list[BaseException | None] = []

    def move() -> None:
        try:
            rig.axis.move_to(-5.0)
            outcome.append(None)
        except BaseException as exc:  # handed to the assertions
            outcome.append(exc)

    held, release = threading.Event(), threading.Event()

    def hold_the_move_lock() -> None:  # another move's set-point handshake, in its thread
        with rig.axis._lock:
            held.set()
            release.wait(5.0)

    holder = threading.Thread(target=hold_the_move_lock, name="holder")
    mover = threading.Thread(target=move, name="mover")
    holder.start()
    assert held.wait(2.0)
    try:
        mover.start()
        deadline = time.monotonic() + 2.0
        while "_start_move" not in _stack_of(mover):  # the mover waits for the lock now
            assert time.monotonic() < deadline
            time.sleep(0.002)
        rig.frames.clear()
        t0 = time.monotonic()
        rig.axis.quick_stop()
        took = time.monotonic() - t0
        sent = rpdo_payloads(rig.frames, at_least=1)
        assert [int.from_bytes(p[:2], "little") for p in sent] == [0x0B]
    finally:
        release.set()
    holder.join(5.0)
    mover.join(5.0)
    assert took < 0.1, f"quick_stop() took {took * 1000:.1f} ms with the move lock held"
    assert isinstance(outcome[0], MotionCancelled)
    time.sleep(0.05)
    assert [int.from_bytes(p[:2], "little") for p in rpdo_payloads(rig.frames)] == [0x0B], \
        "nothing of the overtaken move was sent"
    rig.axis.move_to(-1.0)  # a move after the stop: resumes from QUICK STOP ACTIVE
    rig.axis.wait_in_position(5.0)
    assert rig.axis.position == pytest.approx(-1.0, abs=1e-3)


def _stack_of(thread: threading.Thread) -> list[str]:
    """Function names on ``thread``'s stack now (innermost last)."""
    frame = sys._current_frames().get(thread.ident or -1)
    return [f.name for f in traceback.extract_stack(frame)] if frame is not None else []
