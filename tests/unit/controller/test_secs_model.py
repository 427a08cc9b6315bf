"""The pure GEM model: remote command plans (HCACK per state and control state), station
events -> collection events (UnitPlaced once per unit, with or without a verify), and the
alarm set/clear rule."""

from __future__ import annotations

from typing import Any

from controller.line.secs_alarms import ALARMS, AlarmTracker
from controller.line.secs_model import CE, DV, HCACK, EventMapper, plan_command
from controller.station.states import Command, State, StateMachine
from controller.vocabulary import FaultClass


def legal(state: State) -> frozenset[Command]:
    return frozenset(StateMachine(initial=state).legal_commands())


def plan(rcmd: str, state: State, params: dict[str, Any] | None = None,
         remote: bool = True) -> tuple[int, Command | None]:
    p = plan_command(rcmd, params or {}, state, remote, legal(state))
    return p.hcack, p.command


def test_remote_commands_follow_the_state_table() -> None:
    assert plan("START", State.IDLE) == (HCACK.OK, Command.START)
    assert plan("START", State.STOPPED) == (HCACK.CANNOT_PERFORM_NOW, None)
    assert plan("START", State.EXECUTE) == (HCACK.ALREADY_IN_CONDITION, None)
    assert plan("PAUSE", State.EXECUTE) == (HCACK.OK, Command.HOLD)
    assert plan("PAUSE", State.HELD) == (HCACK.ALREADY_IN_CONDITION, None)
    assert plan("PAUSE", State.IDLE) == (HCACK.CANNOT_PERFORM_NOW, None)
    assert plan("RESUME", State.HELD) == (HCACK.OK, Command.UNHOLD)
    assert plan("RESUME", State.SUSPENDED) == (HCACK.OK, Command.UNSUSPEND)
    assert plan("STOP", State.EXECUTE) == (HCACK.OK, Command.STOP)
    assert plan("STOP", State.STOPPED) == (HCACK.ALREADY_IN_CONDITION, None)
    assert plan("ABORT", State.ABORTED) == (HCACK.ALREADY_IN_CONDITION, None)
    assert plan("ABORT", State.EXECUTE) == (HCACK.OK, Command.ABORT)
    assert plan("CLEAR", State.ABORTED) == (HCACK.OK, Command.CLEAR)


def test_bad_commands_and_local_control() -> None:
    assert plan("LAUNCH", State.IDLE) == (HCACK.INVALID_COMMAND, None)
    assert plan("STOP", State.EXECUTE, {"NOW": 1}) == (HCACK.PARAMETER_INVALID, None)
    assert plan("PP-SELECT", State.IDLE) == (HCACK.PARAMETER_INVALID, None)
    assert plan("PP-SELECT", State.IDLE, {"PPID": "a", "X": 1}) == (HCACK.PARAMETER_INVALID,
                                                                     None)
    assert plan("PP-SELECT", State.IDLE, {"PPID": "a"}) == (HCACK.OK, None)
    local = plan_command("STOP", {}, State.EXECUTE, False, legal(State.EXECUTE))
    assert local.hcack == HCACK.CANNOT_PERFORM_NOW and "ONLINE REMOTE" in local.reason


def unit(unit_id: int, result: str, **more: Any) -> dict[str, Any]:
    return {"unit_id": unit_id, "job_id": "J", "wafer_id": "W1", "die_id": f"W1-R00C0{unit_id}",
            "site_id": f"S1-0{unit_id}", "result": result, "post_dx_mm": None,
            "post_dy_mm": None, "post_dtheta_deg": None, **more}


def ceids(outs: list[Any]) -> list[int]:
    return [o.ceid for o in outs]


def test_unit_placed_once_when_its_offsets_arrive() -> None:
    m = EventMapper()
    assert m.apply("unit", unit(1, "pending")) == []
    assert m.apply("unit", unit(1, "placed")) == []  # the verify runs later
    assert m.apply("unit", unit(2, "pending")) == []
    (out,) = m.apply("unit", unit(1, "placed", post_dx_mm=0.0012, post_dy_mm=-0.0005,
                                  post_dtheta_deg=0.01))
    assert out.ceid == CE.UNIT_PLACED
    assert out.values[DV.DIE_ID] == "W1-R00C01" and out.values[DV.SITE_ID] == "S1-01"
    assert abs(out.values[DV.POST_DX_UM] - 1.2) < 1e-9
    assert abs(out.values[DV.POST_DY_UM] + 0.5) < 1e-9
    assert m.apply("unit", unit(1, "placed", post_dx_mm=0.002, post_dy_mm=0.0,
                                post_dtheta_deg=0.0)) == []  # never twice
    assert m.placed == 1


def test_unit_without_verify_is_reported_when_a_later_unit_ends_or_the_state_changes() -> None:
    m = EventMapper()
    m.apply("unit", unit(1, "placed"))
    m.apply("unit", unit(2, "pending"))
    (out,) = m.apply("unit", unit(2, "placed"))  # unit 2 finished: unit 1's verify is over
    assert out.values[DV.UNIT_ID] == 1 and out.values[DV.POST_DX_UM] is None
    outs = m.apply("state", {"source": "Execute", "target": "Stopping"})
    assert ceids(outs) == [CE.UNIT_PLACED, CE.STATE_CHANGED]
    assert outs[0].values[DV.UNIT_ID] == 2
    assert m.apply("unit", unit(3, "missing")) == []


def test_job_and_wafer_events() -> None:
    m = EventMapper()
    assert m.apply("state", {"source": "Idle", "target": "Idle"}) == []  # a mode change
    assert ceids(m.apply("state", {"source": "Starting", "target": "Execute"})) == [
        CE.STATE_CHANGED, CE.JOB_STARTED]
    (loaded,) = m.apply("event", {"kind": "wafer_mapped", "ref": "W1", "job_id": "J"})
    assert loaded.values == {DV.JOB_ID: "J", DV.WAFER_ID: "W1"}
    (done,) = m.apply("event", {"kind": "wafer_request", "ref": "W1", "job_id": "J"})
    assert done.ceid == CE.WAFER_DONE and done.values[DV.WAFER_ID] == "W1"
    outs = m.apply("state", {"source": "Completing", "target": "Complete"})
    assert ceids(outs) == [CE.STATE_CHANGED, CE.JOB_COMPLETE]  # W1 is done already
    m2 = EventMapper()
    m2.apply("event", {"kind": "wafer_mapped", "ref": "W2", "job_id": "K"})
    assert ceids(m2.apply("state", {"source": "Completing", "target": "Complete"})) == [
        CE.STATE_CHANGED, CE.WAFER_DONE, CE.JOB_COMPLETE]


def test_alarms_set_once_and_clear_when_the_station_is_past_them() -> None:
    t = AlarmTracker()
    door = {"fault_class": FaultClass.INTERLOCK.value, "message": "door open", "fault_id": 7}
    (on,) = t.apply("fault", door, 10.0)
    interlock = next(a for a in ALARMS if a.fault_class is FaultClass.INTERLOCK)
    assert on.on and on.alarm == interlock and on.fault_id == 7
    assert on.alarm.category == 1 and on.text == "interlock: door open"
    assert t.apply("fault", door, 11.0) == []  # already set
    assert t.apply("state", {"source": "Execute", "target": "Holding"}, 12.0) == []
    (off,) = t.apply("state", {"source": "Unholding", "target": "Execute"}, 13.0)
    assert not off.on and off.alarm == interlock and t.active == []
    t.apply("fault", {"fault_class": "vacuum_not_reached", "message": "x" * 300}, 14.0)
    assert len(t.active[0].text) == 120
    (off,) = t.apply("unit", {"result": "placed"}, 15.0)
    assert off.alarm.fault_class is FaultClass.VACUUM_NOT_REACHED
    assert t.apply("fault", {"fault_class": "no_such_class"}, 16.0) == []
