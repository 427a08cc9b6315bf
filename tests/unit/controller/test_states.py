"""PackML state model: every command from every state, SC transitions, modes, listeners,
and the interlocks acting on their own (injected clock and readings, no sleeps)."""

from __future__ import annotations

import threading

import pytest

from controller.station.interlocks import Condition, Interlocks, SafetyInputs, Trip
from controller.station.states import (
    ACTING_STATES,
    MODE_CHANGE_STATES,
    STATE_COMPLETE,
    TRANSITIONS,
    WAIT_STATES,
    Command,
    CommandRefused,
    Mode,
    ModeRefused,
    State,
    StateMachine,
    StateTimeoutError,
    Transition,
)

S, C = State, Command

# The PackML (ISA-TR88.00.02) model written out independently of the module's table: for each
# state, the commands it accepts and where they lead. Stop and Abort are added below.
EXPECTED_SPECIFIC = {
    S.STOPPED: {C.RESET: S.RESETTING},
    S.IDLE: {C.START: S.STARTING},
    S.EXECUTE: {C.HOLD: S.HOLDING, C.SUSPEND: S.SUSPENDING},
    S.COMPLETE: {C.RESET: S.RESETTING},
    S.HELD: {C.UNHOLD: S.UNHOLDING},
    S.UNHOLDING: {C.HOLD: S.HOLDING},
    S.SUSPENDING: {C.HOLD: S.HOLDING},
    S.SUSPENDED: {C.UNSUSPEND: S.UNSUSPENDING, C.HOLD: S.HOLDING},
    S.UNSUSPENDING: {C.HOLD: S.HOLDING},
    S.ABORTED: {C.CLEAR: S.CLEARING},
}
NO_STOP = {S.STOPPED, S.STOPPING, S.ABORTING, S.ABORTED, S.CLEARING}
NO_ABORT = {S.ABORTING, S.ABORTED}


def expected_transitions() -> dict[tuple[State, Command], State]:
    out: dict[tuple[State, Command], State] = {}
    for state in State:
        for cmd, target in EXPECTED_SPECIFIC.get(state, {}).items():
            out[(state, cmd)] = target
        if state not in NO_STOP:
            out[(state, C.STOP)] = S.STOPPING
        if state not in NO_ABORT:
            out[(state, C.ABORT)] = S.ABORTING
    return out


EXPECTED = expected_transitions()
EXPECTED_SC = {
    S.RESETTING: S.IDLE,
    S.STARTING: S.EXECUTE,
    S.EXECUTE: S.COMPLETING,
    S.COMPLETING: S.COMPLETE,
    S.HOLDING: S.HELD,
    S.UNHOLDING: S.EXECUTE,
    S.SUSPENDING: S.SUSPENDED,
    S.UNSUSPENDING: S.EXECUTE,
    S.STOPPING: S.STOPPED,
    S.ABORTING: S.ABORTED,
    S.CLEARING: S.STOPPED,
}


def test_table_matches_the_packml_model() -> None:
    assert dict(TRANSITIONS) == EXPECTED
    assert dict(STATE_COMPLETE) == EXPECTED_SC
    assert len(State) == 17
    assert {S.STOPPED, S.IDLE, S.COMPLETE, S.HELD, S.SUSPENDED, S.ABORTED} == WAIT_STATES
    assert set(State) == ACTING_STATES | WAIT_STATES


@pytest.mark.parametrize("state", list(State), ids=lambda s: s.value)
@pytest.mark.parametrize("command", list(Command), ids=lambda c: c.value)
def test_every_command_from_every_state(state: State, command: Command) -> None:
    machine = StateMachine(initial=state)
    seen: list[Transition] = []
    machine.on_change(seen.append)
    target = EXPECTED.get((state, command))
    if target is None:
        with pytest.raises(CommandRefused) as info:
            machine.command(command)
        message = str(info.value)
        assert command.value in message and state.value in message
        assert info.value.state == state and info.value.command == command
        assert machine.state == state
        assert seen == []
        assert not machine.can(command)
    else:
        assert machine.can(command)
        assert machine.command(command.value.lower()) == target
        assert machine.state == target
        assert [(t.source, t.target, t.cause) for t in seen] == [(state, target, command)]


@pytest.mark.parametrize("state", list(State), ids=lambda s: s.value)
def test_state_complete_from_every_state(state: State) -> None:
    machine = StateMachine(initial=state)
    if state in EXPECTED_SC:
        assert machine.complete_transition() == EXPECTED_SC[state]
    else:
        with pytest.raises(CommandRefused, match=f"wait state {state.value}"):
            machine.complete_transition()
        assert machine.state == state


def test_full_production_cycle_with_hold_and_suspend() -> None:
    m = StateMachine()
    m.command(C.RESET)
    m.complete_transition(expected=S.RESETTING)
    m.command(C.START)
    m.complete_transition()
    m.command(C.HOLD)
    m.complete_transition()
    assert m.state == S.HELD
    m.command(C.UNHOLD)
    m.complete_transition()
    m.command(C.SUSPEND)
    m.complete_transition()
    m.command(C.UNSUSPEND)
    m.complete_transition()
    assert m.state == S.EXECUTE
    m.complete_transition()
    m.complete_transition()
    assert m.state == S.COMPLETE
    m.command(C.RESET)
    assert m.state == S.RESETTING


def test_expected_state_guards_a_racing_complete() -> None:
    m = StateMachine(initial=S.HOLDING)
    m.command(C.ABORT)  # another thread aborted while Holding was finishing
    with pytest.raises(CommandRefused, match="state is now Aborting"):
        m.complete_transition(expected=S.HOLDING)
    assert m.state == S.ABORTING


def test_unknown_command_is_refused_with_its_name() -> None:
    m = StateMachine()
    with pytest.raises(CommandRefused, match="unknown command 'jump'"):
        m.command("jump")
    assert m.state == S.STOPPED


def test_manual_mode_has_no_hold_suspend_or_complete() -> None:
    m = StateMachine(initial=S.EXECUTE, mode=Mode.MANUAL)
    for cmd in (C.HOLD, C.SUSPEND):
        with pytest.raises(CommandRefused, match="mode Manual"):
            m.command(cmd)
    with pytest.raises(CommandRefused, match="has no state Completing"):
        m.complete_transition()
    assert m.state == S.EXECUTE
    m.command(C.STOP)
    assert m.state == S.STOPPING


def test_maintenance_mode_holds_but_does_not_suspend() -> None:
    m = StateMachine(initial=S.EXECUTE, mode=Mode.MAINTENANCE)
    with pytest.raises(CommandRefused):
        m.command(C.SUSPEND)
    assert m.command(C.HOLD) == S.HOLDING


@pytest.mark.parametrize("state", list(State), ids=lambda s: s.value)
def test_mode_changes_only_in_stopped_idle_aborted(state: State) -> None:
    m = StateMachine(initial=state)
    seen: list[Transition] = []
    m.on_change(seen.append)
    if state in MODE_CHANGE_STATES:
        m.set_mode("maintenance")
        assert m.mode == Mode.MAINTENANCE
        assert seen[-1].cause == "mode" and seen[-1].mode == Mode.MAINTENANCE
    else:
        with pytest.raises(ModeRefused, match=f"refused in state {state.value}"):
            m.set_mode(Mode.MANUAL)
        assert m.mode == Mode.PRODUCE and seen == []
    assert {S.STOPPED, S.IDLE, S.ABORTED} == MODE_CHANGE_STATES


def test_unknown_mode_and_state_names() -> None:
    with pytest.raises(ValueError, match="unknown mode 'turbo'"):
        Mode.parse("turbo")
    with pytest.raises(ValueError, match="unknown state"):
        State.parse("running")
    assert State.parse("held") is S.HELD


def test_listener_errors_do_not_break_the_machine_and_remove_works() -> None:
    m = StateMachine()
    calls: list[State] = []

    def bad(t: Transition) -> None:
        raise RuntimeError("listener bug")

    m.on_change(bad)
    remove = m.on_change(lambda t: calls.append(t.target))
    m.command(C.RESET)
    remove()
    m.complete_transition()
    assert calls == [S.RESETTING]
    assert m.state == S.IDLE


def test_guard_refuses_a_legal_command_and_can_be_removed() -> None:
    m = StateMachine(initial=S.IDLE)
    remove = m.add_guard(lambda s, c: "door open" if c is C.START else None)
    with pytest.raises(CommandRefused, match="Start refused in state Idle: door open"):
        m.command(C.START)
    assert not m.can(C.START)
    assert m.legal_commands() == [C.START, C.STOP, C.ABORT]
    remove()
    assert m.command(C.START) == S.STARTING


def test_transition_time_from_injected_clock() -> None:
    now = [10.0]
    m = StateMachine(clock=lambda: now[0])
    seen: list[Transition] = []
    m.on_change(seen.append)
    now[0] = 12.5
    m.command(C.RESET, reason="operator")
    assert seen[0].time == 12.5 and seen[0].reason == "operator"
    assert m.since == 12.5


def test_concurrent_commands_leave_a_consistent_state() -> None:
    m = StateMachine(initial=S.EXECUTE)
    seen: list[Transition] = []
    m.on_change(seen.append)
    barrier = threading.Barrier(8)
    results: list[str] = []

    def worker(cmd: Command) -> None:
        barrier.wait()
        try:
            m.command(cmd)
            results.append("ok")
        except CommandRefused:
            results.append("refused")

    threads = [
        threading.Thread(target=worker, args=(C.HOLD if i % 2 else C.ABORT,)) for i in range(8)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    # every accepted command is one legal transition from the state before it
    for tr in seen:
        assert isinstance(tr.cause, Command)
        assert EXPECTED[(tr.source, tr.cause)] == tr.target
    assert results.count("ok") == len(seen)
    assert m.state in (S.ABORTING, S.HOLDING)


def test_wait_for_returns_at_once_or_times_out() -> None:
    m = StateMachine(initial=S.HELD)
    assert m.wait_for([S.HELD, S.EXECUTE], timeout=0.01) == S.HELD
    with pytest.raises(StateTimeoutError, match="waited for Execute"):
        m.wait_for(S.EXECUTE, timeout=0.01)


def test_wait_for_wakes_on_change() -> None:
    m = StateMachine(initial=S.UNHOLDING)
    t = threading.Timer(0.01, m.complete_transition)
    t.start()
    try:
        assert m.wait_for(S.EXECUTE, timeout=5.0) == S.EXECUTE
    finally:
        t.join()


# ---- interlocks ------------------------------------------------------------------------------


class Rig:
    """A machine, settable safety inputs, a manual clock and the interlocks under test."""

    def __init__(self, state: State = S.EXECUTE, debounce: float = 0.05,
                 mode: Mode = Mode.PRODUCE) -> None:
        self.now = 0.0
        self.inputs = SafetyInputs()
        self.fail: Exception | None = None
        self.machine = StateMachine(initial=state, mode=mode, clock=lambda: self.now)
        self.trips: list[Trip] = []
        self.interlocks = Interlocks(
            self.machine,
            self.read,
            supply_min_kpa=60.0,
            debounce_s=debounce,
            clock=lambda: self.now,
            on_trip=self.trips.append,
        )

    def read(self) -> SafetyInputs:
        if self.fail is not None:
            raise self.fail
        return self.inputs

    def set(self, **kw: object) -> None:
        self.inputs = SafetyInputs(**{**self.inputs.__dict__, **kw})

    def step(self, dt: float) -> list[Trip]:
        self.now += dt
        return self.interlocks.poll()


def test_door_open_holds_after_debounce_and_unhold_waits_for_the_door() -> None:
    rig = Rig()
    rig.set(door_open=True)
    assert rig.step(0.0) == []  # just opened: debouncing
    assert rig.step(0.03) == []
    assert rig.machine.state == S.EXECUTE
    trips = rig.step(0.03)
    assert [(t.condition, t.command) for t in trips] == [(Condition.DOOR_OPEN, C.HOLD)]
    assert rig.machine.state == S.HOLDING and rig.trips == trips
    rig.machine.complete_transition()
    with pytest.raises(CommandRefused, match="door open"):
        rig.machine.command(C.UNHOLD)
    rig.set(door_open=False)
    rig.step(0.01)
    assert Condition.DOOR_OPEN in rig.interlocks.active  # release is debounced too
    rig.step(0.06)
    assert rig.interlocks.active == frozenset()
    assert rig.machine.command(C.UNHOLD) == S.UNHOLDING
    rig.interlocks.close()


def test_a_door_blip_shorter_than_debounce_does_nothing() -> None:
    rig = Rig()
    rig.set(door_open=True)
    rig.step(0.0)
    rig.set(door_open=False)
    rig.step(0.04)
    rig.step(0.1)
    assert rig.machine.state == S.EXECUTE and rig.trips == []
    rig.interlocks.close()


def test_estop_aborts_at_once_then_clear_needs_release() -> None:
    rig = Rig()
    rig.set(estop=True)
    trips = rig.step(0.0)
    assert [(t.condition, t.command) for t in trips] == [(Condition.ESTOP, C.ABORT)]
    assert rig.machine.state == S.ABORTING
    rig.machine.complete_transition()
    with pytest.raises(CommandRefused, match="e-stop"):
        rig.machine.command(C.CLEAR)
    rig.set(estop=False)
    rig.step(0.1)
    rig.step(0.1)
    rig.machine.command(C.CLEAR)
    rig.machine.complete_transition()
    assert rig.machine.command(C.RESET) == S.RESETTING
    rig.interlocks.close()


@pytest.mark.parametrize("state", [S.IDLE, S.STOPPED, S.HELD, S.STARTING, S.CLEARING])
def test_estop_aborts_from_any_state(state: State) -> None:
    rig = Rig(state=state)
    rig.set(estop=True)
    rig.step(0.0)
    assert rig.machine.state == S.ABORTING
    rig.interlocks.close()


def test_supply_low_holds_and_blocks_start_but_not_reset() -> None:
    rig = Rig()
    rig.set(supply_kpa=40.0)
    rig.step(0.0)
    rig.step(0.1)
    assert rig.machine.state == S.HOLDING
    assert rig.trips[0].condition == Condition.SUPPLY_LOW
    assert "below 60 kPa" in rig.trips[0].message
    idle = Rig(state=S.STOPPED)
    idle.set(supply_kpa=40.0)
    idle.step(0.0)
    idle.step(0.1)
    assert idle.machine.command(C.RESET) == S.RESETTING
    idle.machine.complete_transition()
    with pytest.raises(CommandRefused, match="vacuum supply"):
        idle.machine.command(C.START)
    rig.interlocks.close()
    idle.interlocks.close()


def test_door_open_while_starting_stops() -> None:
    rig = Rig(state=S.STARTING)
    rig.set(door_open=True)
    rig.step(0.0)
    rig.step(0.1)
    assert rig.machine.state == S.STOPPING
    rig.interlocks.close()


def test_condition_active_when_execute_begins_holds_at_next_poll() -> None:
    rig = Rig(state=S.IDLE)
    rig.set(door_open=True)
    rig.step(0.0)
    rig.step(0.1)
    assert rig.machine.state == S.IDLE  # nothing moves: nothing to do
    with pytest.raises(CommandRefused):
        rig.machine.command(C.START)
    rig.interlocks.close()


def test_unreadable_inputs_hold_after_repeated_failures() -> None:
    rig = Rig()
    rig.fail = TimeoutError("io board silent")
    rig.step(0.0)
    rig.step(0.1)
    assert rig.machine.state == S.EXECUTE  # two failures: not yet
    rig.step(0.1)
    rig.step(0.1)
    assert rig.machine.state == S.HOLDING
    assert rig.trips[0].condition == Condition.IO_LOST
    assert "io board silent" in rig.interlocks.describe()[0]
    rig.interlocks.close()


def test_close_removes_the_guard() -> None:
    rig = Rig(state=S.IDLE)
    rig.set(door_open=True)
    rig.step(0.0)
    rig.step(0.1)
    rig.interlocks.close()
    assert rig.machine.command(C.START) == S.STARTING


def test_poller_thread_acts_and_stops() -> None:
    machine = StateMachine(initial=S.EXECUTE)
    interlocks = Interlocks(machine, lambda: SafetyInputs(estop=True), debounce_s=0.0)
    interlocks.start(period_s=0.005)
    try:
        assert machine.wait_for(S.ABORTING, timeout=5.0) == S.ABORTING
    finally:
        interlocks.close()


# ---- door, supply and IO-lost in every mode ----------------------------------------------------

# Written out independently of the module: what a holding condition (door open, supply low,
# inputs unreadable) does in each mode and state. Hold where the state and the mode allow it;
# Stop in the other acting states that can move the machine; nothing in the wait states and in
# Holding / Stopping / Aborting / Clearing (already stopping, or not moving).
_HOLDS = {S.EXECUTE, S.UNHOLDING, S.SUSPENDING, S.SUSPENDED, S.UNSUSPENDING}
_STOPS = {S.RESETTING, S.STARTING, S.COMPLETING}
HOLDING_CONDITION_ACTS = {
    Mode.PRODUCE: {**{s: C.HOLD for s in _HOLDS}, **{s: C.STOP for s in _STOPS}},
    Mode.MAINTENANCE: {S.EXECUTE: C.HOLD, S.UNHOLDING: C.HOLD, S.RESETTING: C.STOP,
                       S.STARTING: C.STOP},
    Mode.MANUAL: {S.EXECUTE: C.STOP, S.RESETTING: C.STOP, S.STARTING: C.STOP},
}
_MODE_HAS = {
    Mode.PRODUCE: set(State),
    Mode.MAINTENANCE: set(State) - {S.SUSPENDING, S.SUSPENDED, S.UNSUSPENDING, S.COMPLETING,
                                    S.COMPLETE},
    Mode.MANUAL: set(State) - {S.HOLDING, S.HELD, S.UNHOLDING, S.SUSPENDING, S.SUSPENDED,
                               S.UNSUSPENDING, S.COMPLETING, S.COMPLETE},
}
_RAISE = {
    Condition.DOOR_OPEN: lambda rig: rig.set(door_open=True),
    Condition.SUPPLY_LOW: lambda rig: rig.set(supply_kpa=20.0),
    Condition.IO_LOST: lambda rig: setattr(rig, "fail", OSError("io board gone")),
}


def _mode_states() -> list[tuple[Mode, State]]:
    return [(m, s) for m in Mode for s in State if s in _MODE_HAS[m]]


@pytest.mark.parametrize("mode,state", _mode_states(),
                         ids=lambda v: v.value if hasattr(v, "value") else str(v))
@pytest.mark.parametrize("cond", list(_RAISE), ids=lambda c: c.value)
def test_holding_conditions_act_in_every_mode_and_state(mode: Mode, state: State,
                                                        cond: Condition) -> None:
    rig = Rig(state=state, mode=mode)
    _RAISE[cond](rig)
    for _ in range(4):  # 4 polls, 0.1 s apart: debounced, and enough read failures
        rig.step(0.1)
    want = HOLDING_CONDITION_ACTS[mode].get(state)
    if want is None:
        assert rig.trips == [] and rig.machine.state is state
    else:
        assert [(t.condition, t.command, t.state) for t in rig.trips] == [(cond, want, state)]
        assert rig.machine.state is TRANSITIONS[(state, want)]
        assert rig.machine.mode is mode
    rig.interlocks.close()


def test_door_in_manual_execute_stops_at_once_after_the_debounce() -> None:
    rig = Rig(mode=Mode.MANUAL, debounce=0.02)
    rig.set(door_open=True)
    assert rig.step(0.0) == [] and rig.step(0.01) == []
    trips = rig.step(0.01)
    assert [(t.condition, t.command) for t in trips] == [(Condition.DOOR_OPEN, C.STOP)]
    assert rig.machine.state is S.STOPPING and trips[0].time == pytest.approx(0.02)
    assert "door open -> Stop" in trips[0].message
    rig.machine.complete_transition()
    with pytest.raises(CommandRefused, match="door open"):
        rig.machine.command(C.RESET)  # nothing moves again while the door is open
    rig.interlocks.close()


def test_door_in_produce_execute_holds() -> None:
    rig = Rig(mode=Mode.PRODUCE)
    rig.set(door_open=True)
    rig.step(0.0)
    trips = rig.step(0.05)
    assert [(t.condition, t.command) for t in trips] == [(Condition.DOOR_OPEN, C.HOLD)]
    assert rig.machine.state is S.HOLDING
    rig.interlocks.close()


def test_door_in_held_does_nothing_and_keeps_unhold_refused() -> None:
    rig = Rig(state=S.HELD)
    rig.set(door_open=True)
    for _ in range(5):
        assert rig.step(0.05) == []
    assert rig.machine.state is S.HELD
    assert Condition.DOOR_OPEN in rig.interlocks.active
    with pytest.raises(CommandRefused, match="door open"):
        rig.machine.command(C.UNHOLD)
    assert rig.machine.command(C.STOP) is S.STOPPING  # stopping is never refused
    rig.interlocks.close()


@pytest.mark.parametrize("mode", list(Mode), ids=lambda m: m.value)
def test_door_while_resetting_stops_in_every_mode(mode: Mode) -> None:
    rig = Rig(state=S.RESETTING, mode=mode)
    rig.set(door_open=True)
    rig.step(0.0)
    trips = rig.step(0.05)
    assert [(t.command, t.state) for t in trips] == [(C.STOP, S.RESETTING)]
    assert rig.machine.state is S.STOPPING
    rig.interlocks.close()


def test_door_open_through_stopping_and_stopped_acts_no_more_and_blocks_reset() -> None:
    # Held -> the operator stops: Stopping is not re-commanded by the interlocks, and once
    # Stopped nothing acts until the door closes (Reset refused)
    rig = Rig(state=S.HELD)
    rig.set(door_open=True)
    rig.step(0.0)
    rig.step(0.05)
    rig.machine.command(C.STOP)
    assert rig.step(0.05) == [] and rig.machine.state is S.STOPPING
    rig.machine.complete_transition()
    assert rig.step(0.05) == [] and rig.machine.state is S.STOPPED
    with pytest.raises(CommandRefused, match="door open"):
        rig.machine.command(C.RESET)
    rig.set(door_open=False)
    rig.step(0.0)
    rig.step(0.06)
    assert rig.machine.command(C.RESET) is S.RESETTING
    rig.interlocks.close()


def test_unreadable_inputs_warn_a_few_times_not_at_every_poll(caplog: pytest.LogCaptureFixture
                                                              ) -> None:
    rig = Rig()
    rig.fail = OSError("pty gone")
    with caplog.at_level("DEBUG", logger="controller.station.interlocks"):
        for _ in range(250):
            rig.step(0.01)
        rig.fail = None
        rig.step(0.01)
    unreadable = [r for r in caplog.records if "in a row" in r.getMessage()]
    warned = [r.getMessage() for r in unreadable if r.levelname == "WARNING"]
    assert len(unreadable) == 250  # every failure is still logged, at debug level
    assert [w.split("(")[1].split(" ")[0] for w in warned] == ["1", "3", "100", "200"]
    assert any("readable again after 250" in r.getMessage() for r in caplog.records)
    assert rig.machine.state is S.HOLDING  # io_lost acted meanwhile
    rig.interlocks.close()


# ---- the state service in a mode without Completing --------------------------------------------


@pytest.mark.parametrize("mode", [Mode.MANUAL, Mode.MAINTENANCE], ids=lambda m: m.value)
def test_execute_done_in_a_mode_without_completing_waits_for_stop_not_in_a_loop(mode: Mode
                                                                               ) -> None:
    from controller.station.service import OperatorTimeoutError, StateService

    machine = StateMachine(initial=S.EXECUTE, mode=mode)
    calls: list[State] = []
    said: list[str] = []
    now = [0.0]

    def clock() -> float:  # every read a second later: the wait ends at the second look
        now[0] += 1.0
        return now[0]

    def execute() -> None:
        calls.append(machine.state)
        if len(calls) > 3:  # called again and again: end it (the test fails, not hangs)
            machine.command(C.STOP)
            return
        service.complete(S.EXECUTE)  # refused by the mode: the work is done

    service = StateService(machine, {S.STOPPING: lambda: None}, execute, on_error=lambda s, e: None,
                           on_pause=lambda: None, say=said.append, auto_start=False,
                           operator_timeout_s=1.5, clock=clock)
    with pytest.raises(OperatorTimeoutError) as info:
        service.serve()
    assert calls == [S.EXECUTE]  # once, not again and again
    assert info.value.state is S.EXECUTE and machine.state is S.EXECUTE
    assert any("has no Completing: waiting for Stop" in line for line in said)


def test_execute_done_is_forgotten_once_the_state_moves_on() -> None:
    from controller.station.service import OperatorTimeoutError, StateService

    machine = StateMachine(initial=S.EXECUTE, mode=Mode.MAINTENANCE)
    calls: list[State] = []
    now = [0.0]

    def clock() -> float:
        now[0] += 1.0
        return now[0]

    def execute() -> None:
        calls.append(machine.state)
        if len(calls) == 1:
            service.complete(S.EXECUTE)  # done: refused by the mode
            machine.command(C.HOLD)  # then the operator holds
        elif len(calls) == 2:  # Holding: the routine runs for it, as it should
            machine.complete_transition()
            machine.command(C.UNHOLD)
            machine.complete_transition()
        else:  # back in Execute: the routine runs again (not "done" any more)
            machine.command(C.STOP)

    service = StateService(machine, {S.STOPPING: lambda: None}, execute,
                           on_error=lambda s, e: None, on_pause=lambda: None,
                           say=lambda line: None, auto_start=False, operator_timeout_s=1.5,
                           clock=clock)
    with pytest.raises(OperatorTimeoutError) as info:
        service.serve()
    assert calls == [S.EXECUTE, S.HOLDING, S.EXECUTE]
    assert info.value.state is S.STOPPED
