"""Faults at place against ``chipcell-sim`` (subprocess, 10x), injected through the sim's control
endpoint when the job reaches the place step of its second unit:

- ``vacuum_stuck`` (count 2: the vacuum-off and the blow-off pulse of one place, since the
  sim lets a blow-off free a die the valve held once): the die rides up with the nozzle. The
  place step sees the vacuum still sealed after the rise: ``die_on_nozzle``, the default policy
  holds; after Unhold the die is placed on a free site and the job completes.
- ``place_slip`` (dx 0.05 mm, beyond ``place_tolerance_mm`` 0.020): the die lands 50 um off its
  cross. The post-place verify sees it: ``place_verify``, the policy holds; after Unhold the job
  completes with the slipped die where it lies (on its site) and every other die on its own.

- ``io_reply_lost`` (the IO board opens the valve at place but its replies to the three tries
  of ``SET VAC 0`` are lost): a ``communication`` fault, retried; recovery finds the nozzle
  empty and the die on its site, so the unit is ``placed`` (it was written off as dropped
  before, and its site given to the next die, whose cross it covered).

All are judged on the journal's faults (class, die, site, action) and on the sim's truth (every
die where the journal says; no site with two dies)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from controller.demo.fault_profiles import Trigger
from controller.job.result import JobResult
from controller.station.states import State
from tests.integration.job_support import run_with_faults

SEED = 1
DIES = 4
NTH_PLACE = 2  # the fault hits the second place of the job


def _unhold_after(fault: dict[str, Any]) -> Trigger:
    return Trigger("place", NTH_PLACE, (
        ("fault", fault),
        ("wait_state", "Held"),
        ("sleep", 0.3),
        ("command", "Unhold"),
    ))


def _run(tmp_path: Path, trigger: Trigger
         ) -> tuple[JobResult, list[dict[str, Any]], dict[str, Any], list[State], str]:
    """The job with ``trigger``; (result, journal units, truth, states, die it fired on)."""
    run = run_with_faults(tmp_path, [trigger], DIES, seed=SEED)
    assert len(run.fired) == 1, run.fired
    return run.result, run.units, run.truth, run.states, run.fired[0][2]


def _held_then_resumed(states: list[State]) -> bool:
    if State.HELD not in states:
        return False
    held = states.index(State.HELD)
    return states[held + 1:held + 3] == [State.UNHOLDING, State.EXECUTE]


def _sites_of(truth: dict[str, Any]) -> dict[str, str]:
    """site id -> the die on it, from the truth; fails on a site that holds two dies."""
    on: dict[str, str] = {}
    for d in truth["dies"]:
        if d["state"] == "placed":
            assert d["site"], f"{d['id']} placed off any free site"
            assert d["site"] not in on, f"site {d['site']} holds {on[d['site']]} and {d['id']}"
            on[d["site"]] = d["id"]
    return on


def test_a_die_stuck_on_the_nozzle_at_place_holds_and_is_placed_after_unhold(
        tmp_path: Path) -> None:
    result, units, truth, states, die = _run(
        tmp_path, _unhold_after({"kind": "vacuum_stuck", "count": 2}))
    stuck = [f for f in result.faults if f["fault_class"] == "die_on_nozzle"]
    assert len(stuck) == 1, result.faults
    unit = next(u for u in units if u["die_id"] == die)
    assert stuck[0]["die_id"] == die
    assert stuck[0]["site_id"], stuck[0]
    assert stuck[0]["action"].startswith("hold"), stuck[0]
    assert _held_then_resumed(states), states
    assert result.status == "complete", result.message
    assert unit["result"] == "placed"
    truth_die = next(d for d in truth["dies"] if d["id"] == die)
    assert truth_die["state"] == "placed" and truth_die["site"] == unit["site_id"]
    on = _sites_of(truth)
    assert len(on) == DIES == sum(u["result"] == "placed" for u in units)


def test_a_die_that_slips_at_place_is_a_place_verify_fault_and_holds(tmp_path: Path) -> None:
    result, units, truth, states, die = _run(
        tmp_path, _unhold_after({"kind": "place_slip", "dx": 0.05, "count": 1}))
    slips = [f for f in result.faults if f["fault_class"] == "place_verify"]
    assert len(slips) == 1, result.faults
    unit = next(u for u in units if u["die_id"] == die)
    assert slips[0]["die_id"] == die
    assert slips[0]["site_id"] == unit["site_id"]
    assert slips[0]["action"].startswith("hold"), slips[0]
    assert "dx 5" in slips[0]["message"] or "dx 4" in slips[0]["message"], slips[0]["message"]
    assert _held_then_resumed(states), states
    assert result.status == "complete", result.message
    assert unit["result"] == "placed"
    # the truth: the slipped die lies ~50 um off its cross; the others are within 1 um
    sites = {s["id"]: s for s in truth["sites"]}
    on = _sites_of(truth)
    assert len(on) == DIES == sum(u["result"] == "placed" for u in units)
    for site_id, die_id in on.items():
        d = next(x for x in truth["dies"] if x["id"] == die_id)
        err_um = math.hypot(d["x"] - sites[site_id]["x"], d["y"] - sites[site_id]["y"]) * 1e3
        if die_id == die:
            assert 45.0 < err_um < 55.0, f"{die_id}: {err_um:.1f} um off its cross"
        else:
            assert err_um < 1.0, f"{die_id}: {err_um:.1f} um off its cross"


def test_a_lost_reply_to_the_release_is_settled_by_looking_at_the_site(tmp_path: Path) -> None:
    trigger = Trigger("place", NTH_PLACE, (
        ("fault", {"kind": "io_reply_lost", "command": "SET VAC 0", "count": 3}),))
    result, units, truth, _, die = _run(tmp_path, trigger)
    lost = [f for f in result.faults if f["fault_class"] == "communication"]
    assert lost and lost[0]["die_id"] == die, result.faults
    assert result.status == "complete", result.message
    unit = next(u for u in units if u["die_id"] == die)
    assert unit["result"] == "placed", unit
    truth_die = next(d for d in truth["dies"] if d["id"] == die)
    assert truth_die["state"] == "placed" and truth_die["site"] == unit["site_id"]
    assert len(_sites_of(truth)) == sum(u["result"] == "placed" for u in units)
