"""The stop listener: every drive quick-stopped on the transitions into Holding, Stopping and
Aborting (each one, whatever the others do), the cycle's cancel event set there and cleared on
the way back, one StopRecord per stop timed by an injected clock. Fakes only, no sleeps."""

from __future__ import annotations

import threading

import pytest

from controller.station.motion_stop import CLEAR_STATES, STOP_STATES, MotionStopper, StopRecord
from controller.station.states import (
    STATE_COMPLETE,
    TRANSITIONS,
    Command,
    Mode,
    State,
    StateMachine,
)
from drivers.errors import CommunicationTimeout, DriveAlarm

S, C = State, Command

# written out independently of the module's sets
WANT_STOP = {S.HOLDING, S.STOPPING, S.ABORTING}
WANT_CLEAR = {S.RESETTING, S.STARTING, S.UNHOLDING, S.UNSUSPENDING, S.CLEARING, S.EXECUTE}


class Clock:
    """Manual clock; each fake drive's quick stop takes ``step`` s of it."""

    def __init__(self, step: float = 0.001) -> None:
        self.now = 100.0
        self.step = step

    def __call__(self) -> float:
        return self.now


class FakeAxis:
    """Records its quick stops (with the clock's time) into a shared list; may raise."""

    def __init__(self, name: str, calls: list[tuple[str, float]], clock: Clock,
                 error: BaseException | None = None) -> None:
        self.name = name
        self.calls = calls
        self.clock = clock
        self.error = error

    def quick_stop(self) -> None:
        self.clock.now += self.clock.step
        self.calls.append((self.name, self.clock.now))
        if self.error is not None:
            raise self.error


class Rig:
    def __init__(self, state: State = S.EXECUTE, mode: Mode = Mode.PRODUCE,
                 errors: dict[str, BaseException] | None = None) -> None:
        self.clock = Clock()
        self.calls: list[tuple[str, float]] = []
        errors = errors or {}
        self.axes = {n: FakeAxis(n, self.calls, self.clock, errors.get(n))
                     for n in ("x", "y", "z", "theta")}
        self.machine = StateMachine(initial=state, mode=mode, clock=self.clock)
        self.cancel = threading.Event()
        self.heard: list[StopRecord] = []
        self.stopper = MotionStopper(self.machine, self.axes, self.cancel,
                                     on_stop=self.heard.append, clock=self.clock)

    @property
    def stopped(self) -> list[str]:
        return [name for name, _ in self.calls]


def test_the_module_sets_are_the_packml_stop_and_restart_states() -> None:
    assert set(STOP_STATES) == WANT_STOP
    assert set(CLEAR_STATES) == WANT_CLEAR


@pytest.mark.parametrize("cmd", [C.HOLD, C.STOP, C.ABORT], ids=lambda c: c.value)
def test_hold_stop_abort_quick_stop_every_axis_before_the_command_returns(cmd: Command
                                                                         ) -> None:
    rig = Rig()
    rig.machine.command(cmd, reason="operator")
    assert rig.stopped == ["x", "y", "z", "theta"]  # done in the caller's thread
    assert rig.cancel.is_set()
    (record,) = rig.stopper.records
    assert rig.heard == [record]
    assert record.transition.target is TRANSITIONS[(S.EXECUTE, cmd)]
    assert record.transition.reason == "operator"
    assert record.failures == ()
    assert record.seconds == pytest.approx(0.004)  # four stops of 1 ms of the clock each
    rig.stopper.close()


def test_one_failing_drive_does_not_keep_the_others_moving() -> None:
    rig = Rig(errors={"y": DriveAlarm("y", 0x85, "comm timeout"),
                      "x": CommunicationTimeout("drive x: no reply")})
    rig.machine.command(C.ABORT)
    assert rig.stopped == ["x", "y", "z", "theta"]
    assert rig.cancel.is_set()
    failures = rig.stopper.records[0].failures
    assert len(failures) == 2
    assert failures[0].startswith("x: CommunicationTimeout") and "no reply" in failures[0]
    assert failures[1].startswith("y: DriveAlarm")
    rig.stopper.close()


def test_a_drive_raising_outside_the_driver_errors_still_lets_the_rest_stop() -> None:
    # a bug or a raw socket error in one backend must not leave the axes after it moving
    rig = Rig(errors={"x": OSError("connection reset"), "z": RuntimeError("backend bug")})
    rig.machine.command(C.STOP)
    assert rig.stopped == ["x", "y", "z", "theta"]
    assert rig.cancel.is_set()
    failures = rig.stopper.records[0].failures
    assert [f.split(":")[0] for f in failures] == ["x", "z"]
    assert "OSError" in failures[0] and "connection reset" in failures[0]
    assert "RuntimeError" in failures[1]
    assert rig.heard == rig.stopper.records
    rig.stopper.close()


def _changes() -> list[tuple[State, Command | None, State]]:
    """Every command transition and every state complete (None) of the table."""
    out: list[tuple[State, Command | None, State]] = [
        (s, c, t) for (s, c), t in TRANSITIONS.items()]
    out += [(s, None, t) for s, t in STATE_COMPLETE.items()]
    return out


@pytest.mark.parametrize("source,cmd,target", _changes(),
                         ids=lambda v: getattr(v, "value", "SC"))
@pytest.mark.parametrize("cancel_before", [False, True], ids=["clear", "set"])
def test_every_transition_stops_clears_or_leaves_alone(source: State, cmd: Command | None,
                                                       target: State, cancel_before: bool
                                                       ) -> None:
    rig = Rig(state=source)
    if cancel_before:
        rig.cancel.set()
    if cmd is None:
        rig.machine.complete_transition()
    else:
        rig.machine.command(cmd)
    assert rig.machine.state is target
    if target in WANT_STOP:
        assert rig.stopped == ["x", "y", "z", "theta"] and rig.cancel.is_set()
    elif target in WANT_CLEAR:
        assert rig.stopped == [] and not rig.cancel.is_set()
    else:  # a wait state reached: nothing moves, the event stays as it was
        assert rig.stopped == [] and rig.cancel.is_set() is cancel_before
    rig.stopper.close()


def test_held_keeps_motion_cancelled_until_unhold() -> None:
    rig = Rig()
    rig.machine.command(C.HOLD)
    rig.machine.complete_transition()
    assert rig.machine.state is S.HELD and rig.cancel.is_set()
    rig.machine.command(C.UNHOLD)
    assert not rig.cancel.is_set()
    assert len(rig.stopper.records) == 1
    rig.stopper.close()


def test_manual_mode_stop_quick_stops_every_axis() -> None:
    rig = Rig(mode=Mode.MANUAL)
    rig.machine.command(C.STOP)
    assert rig.stopped == ["x", "y", "z", "theta"] and rig.cancel.is_set()
    rig.stopper.close()


def test_a_failing_on_stop_callback_does_not_undo_the_stop() -> None:
    clock = Clock()
    calls: list[tuple[str, float]] = []
    machine = StateMachine(initial=S.EXECUTE, clock=clock)
    cancel = threading.Event()

    def bad(record: StopRecord) -> None:
        raise RuntimeError("journal gone")

    stopper = MotionStopper(machine, {"x": FakeAxis("x", calls, clock)}, cancel, on_stop=bad,
                            clock=clock)
    assert machine.command(C.ABORT) is S.ABORTING
    assert [n for n, _ in calls] == ["x"] and cancel.is_set()
    assert len(stopper.records) == 1
    stopper.close()


def test_close_stops_listening_and_is_idempotent() -> None:
    rig = Rig()
    rig.stopper.close()
    rig.stopper.close()
    rig.machine.command(C.ABORT)
    assert rig.stopped == [] and not rig.cancel.is_set()
    assert rig.stopper.records == []


def test_stop_all_by_hand_records_the_transition_given() -> None:
    rig = Rig(state=S.STOPPED)
    rig.machine.command(C.ABORT)
    rig.calls.clear()
    record = rig.stopper.stop_all(rig.stopper.records[0].transition)
    assert rig.stopped == ["x", "y", "z", "theta"]
    assert record.transition.target is S.ABORTING
    assert rig.stopper.records[-1] is record
    rig.stopper.close()
