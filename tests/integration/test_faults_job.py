"""Faults during a job against ``chipcell-sim`` (subprocess, 10x), injected through the sim's
control endpoint at chosen cycle steps: each ends as its fault policy says, nothing is lost
(journal and truth agree on every die), and the job completes."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from controller.demo.fault_profiles import Trigger, profile
from controller.job.result import JobResult
from controller.station.states import State
from tests.integration import job_support

SEED = 1


def run_with_faults(tmp_path: Path, triggers: Sequence[Trigger], dies: int = 4
                    ) -> tuple[JobResult, list[dict[str, Any]], dict[str, Any], list[State]]:
    run = job_support.run_with_faults(tmp_path, triggers, dies, seed=SEED)
    return run.result, run.units, run.truth, run.states


def in_order(states: list[State], wanted: list[State]) -> bool:
    """Whether ``wanted`` occurs in ``states`` in this order (not necessarily adjacent)."""
    it = iter(states)
    return all(any(s is w for s in it) for w in wanted)


def test_a_die_missing_at_pick_is_retried_then_recorded_missing(tmp_path: Path) -> None:
    trig = Trigger("move_to_pick", 2, (("fault", {"kind": "die_missing", "die": "{die}"}),))
    result, units, _, _ = run_with_faults(tmp_path, [trig])
    assert result.status == "complete"
    gone = next(u for u in units if u["die_id"] == units[1]["die_id"])
    assert gone["result"] == "missing"
    vac = [f for f in result.faults if f["fault_class"] == "vacuum_not_reached"]
    assert vac and vac[0]["die_id"] == gone["die_id"] and vac[0]["action"] == "retry 1/2"
    assert sum(u["result"] == "placed" for u in units) == 4


def test_vacuum_lost_in_the_air_records_the_die_dropped(tmp_path: Path) -> None:
    result, units, truth, _ = run_with_faults(tmp_path, profile("drop"))
    assert result.status == "complete"
    dropped = [u for u in units if u["result"] == "dropped"]
    assert len(dropped) == 1
    truth_state = {d["id"]: d["state"] for d in truth["dies"]}
    assert truth_state[dropped[0]["die_id"]] == "dropped"
    lost = [f for f in result.faults if f["fault_class"] == "vacuum_lost"]
    assert lost and lost[0]["die_id"] == dropped[0]["die_id"]
    assert lost[0]["action"] == "skip_unit"
    assert sum(u["result"] == "placed" for u in units) == 4


def test_a_drive_alarm_aborts_and_the_job_goes_on_after_clear_reset_start(tmp_path: Path
                                                                          ) -> None:
    result, units, _, states = run_with_faults(tmp_path, profile("drive_alarm"))
    alarm = [f for f in result.faults if f["fault_class"] == "drive_alarm"]
    assert alarm and alarm[0]["axis"] == "x" and alarm[0]["action"] == "abort"
    assert in_order(states, [State.ABORTING, State.ABORTED, State.CLEARING, State.STOPPED,
                             State.RESETTING, State.IDLE, State.STARTING, State.EXECUTE,
                             State.COMPLETE])
    assert result.status == "complete"
    assert sum(u["result"] == "placed" for u in units) == 4


def test_lost_camera_frames_beyond_the_driver_retries_are_retried_by_policy(tmp_path: Path
                                                                            ) -> None:
    trig = Trigger("locate_die", 2, (("fault", {"kind": "camera_missing", "camera": "top",
                                                "count": 4}),))
    result, units, _, _ = run_with_faults(tmp_path, [trig])
    cam = [f for f in result.faults if f["fault_class"] == "camera_frame"]
    # 4 lost frames: 3 grabs of the first try (then the policy's retry 1/3), 1 of the retry
    assert [f["action"] for f in cam if f["action"] != "retried in the step"] == ["retry 1/3"]
    assert sum(f["action"] == "retried in the step" for f in cam) == 4
    assert all(f["die_id"] == units[1]["die_id"] for f in cam)
    assert result.status == "complete"
    assert sum(u["result"] == "placed" for u in units) == 4


def test_door_open_holds_and_unhold_resumes(tmp_path: Path) -> None:
    result, units, _, states = run_with_faults(tmp_path, profile("door"))
    assert State.HELD in states
    held = states.index(State.HELD)
    assert states[held + 1:held + 3] == [State.UNHOLDING, State.EXECUTE]
    assert any(f["fault_class"] == "interlock" for f in result.faults)
    assert result.status == "complete"
    assert sum(u["result"] == "placed" for u in units) == 4


def test_estop_aborts_then_clear_reset_start_finish_the_job(tmp_path: Path) -> None:
    result, units, _, states = run_with_faults(tmp_path, profile("estop"))
    assert in_order(states, [State.ABORTING, State.ABORTED, State.CLEARING, State.STOPPED,
                             State.RESETTING, State.IDLE, State.STARTING, State.EXECUTE,
                             State.COMPLETE]), states
    assert any(f["fault_class"] == "interlock" for f in result.faults)
    assert result.status == "complete"
    assert sum(u["result"] == "placed" for u in units) == 4
