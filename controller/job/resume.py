"""Crash-safe resume: settle an interrupted unit by asking the hardware, never by replaying.

After a kill (or an Abort) the journal holds at most one ``pending`` unit whose last steps may
be ``begun`` without an end: the action may or may not have happened. :func:`recover_unit`
first makes the head safe (Z straight up, nothing else moves), then asks:

1. Is there a die on the nozzle? (the vacuum sensor above the sealed threshold: with the valve
   on, or with it off when the valve sticks and the die stayed on the nozzle at release; the
   valve is then switched on again, so the die is held by command and the next release is a
   real one.) Then it is this unit's die: an open release step is closed ``failed`` (not
   released, so its site is free again) and the unit goes on from ``measure_on_nozzle``: the
   die's pose on the nozzle is measured again (a pick interrupted before it was measured left
   none, and a die that was nearly released may have moved), then the cross is located again.
2. Otherwise, did a release begin or finish? Look at the site with the top camera: a die there
   means it was placed (the look gives its post-place offset); none means it was lost.
3. Otherwise, did a pick begin? Look at the die's wafer position: still there -> the unit starts
   again from ``move_to_die`` (it is located again before anything touches it); gone -> dropped
   if the pick had sealed, missing if it never did.
4. Otherwise only moves and looks happened: start the unit again from ``move_to_die``.

Open steps that did not happen are closed ``abandoned`` (never replayed as such).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from controller.cycle import Pose, UnitState
from controller.job.unit_journal import RELEASE_STEP
from controller.journal import Journal, StepStatus
from controller.vocabulary import UnitResult


class RecoveryHardware(Protocol):
    """What recovery asks and does (the operation loop adapts the station to this)."""

    def raise_z(self) -> None: ...  # Z straight up to travel height (no XY motion)

    def vacuum_valve(self) -> bool: ...

    def vacuum_kpa(self) -> float: ...

    def set_vacuum(self, on: bool) -> None: ...

    def look_for_die(self, x: float, y: float) -> Pose | None: ...  # camera over (x, y), locate


@dataclass
class Recovery:
    """What to do with the interrupted unit: continue at ``start_at`` or end as ``result``."""

    unit: UnitState
    start_at: str | None = None
    result: UnitResult | None = None
    reason: str = ""
    notes: list[str] = field(default_factory=list)


def recover_unit(
    journal: Journal,
    unit: UnitState,
    hw: RecoveryHardware,
    sealed_kpa: float,
    log: Callable[[str], None] = lambda msg: None,
) -> Recovery:
    """Settle ``unit`` (rebuilt from the journal) against the hardware; see the module doc."""
    if unit.unit_id is None:
        raise ValueError(f"unit {unit.die.die_id}: no journal row to recover")
    steps = journal.steps(unit.unit_id)
    open_steps = [s for s in steps if s.status is StepStatus.BEGUN]
    releases = [s for s in steps if s.step == RELEASE_STEP
                and s.status in (StepStatus.BEGUN, StepStatus.DONE)]
    picks = [s for s in steps if s.step == "pick"]
    pick_sealed = any(s.status is StepStatus.DONE for s in picks)
    rec = Recovery(unit)

    def note(msg: str) -> None:
        rec.notes.append(msg)
        log(f"resume {unit.die.die_id}: {msg}")

    hw.raise_z()
    valve = hw.vacuum_valve()
    kpa = hw.vacuum_kpa()
    on_nozzle = kpa >= sealed_kpa  # a sealed nozzle holds a die, whatever the valve says
    note(f"vacuum valve {'on' if valve else 'off'}, {kpa:.1f} kPa -> "
         f"{'die on the nozzle' if on_nozzle else 'nozzle empty'}")
    if on_nozzle and not valve:
        hw.set_vacuum(True)
        note("the die stayed on the nozzle with the valve off (valve stuck): vacuum on again")

    def close_open(status: StepStatus, why: str) -> None:
        for s in open_steps:
            journal.end_step(s.step_id, status, {"resume": why})

    if on_nozzle:
        for s in open_steps:
            if s.step == RELEASE_STEP:
                journal.end_step(s.step_id, StepStatus.FAILED,
                                 {"resume": "die still on the nozzle: not released"})
            else:
                journal.end_step(s.step_id, StepStatus.ABANDONED, {"resume": "interrupted"})
        if any(s.status is StepStatus.DONE for s in releases):
            note("a release is journaled done but the die is on the nozzle; needs a new site")
            rec.reason = "new_site"
        if unit.nozzle_offset is None:
            # the pick put the tip on the measured die centre with theta at the die angle
            unit.nozzle_offset = (0.0, 0.0, 0.0)
            note("nozzle offset from the pick target (pick step not closed)")
        unit.site_pose = None
        unit.place_target = None
        rec.start_at = "measure_on_nozzle"
        return rec

    if valve:
        hw.set_vacuum(False)
    if releases:
        target = unit.site_pose
        seen = hw.look_for_die(target.x, target.y) if target is not None else None
        if seen is not None and target is not None:
            for s in open_steps:
                status = StepStatus.DONE if s.step == RELEASE_STEP else StepStatus.ABANDONED
                journal.end_step(s.step_id, status, {"resume": "die found on its site"})
            unit.post_place = ((seen.x - target.x) * 1000.0, (seen.y - target.y) * 1000.0,
                               seen.angle - target.angle)
            note("die found on its site: placed")
            rec.result = UnitResult.PLACED
            return rec
        close_open(StepStatus.ABANDONED, "die neither on the nozzle nor on its site")
        note("die neither on the nozzle nor on its site: dropped")
        rec.result, rec.reason = UnitResult.DROPPED, "lost between release and restart"
        return rec

    if picks:
        where = unit.die_pose or Pose(unit.die.x, unit.die.y, 0.0)
        seen = hw.look_for_die(where.x, where.y)
        close_open(StepStatus.ABANDONED, "interrupted before the die was carried away")
        if seen is not None:
            note("die still on the wafer: unit starts again")
            rec.start_at = "move_to_die"
            unit.die_pose = None
            unit.nozzle_offset = None
            return rec
        if pick_sealed:
            note("die was picked, is not on the nozzle nor on the wafer: dropped")
            rec.result, rec.reason = UnitResult.DROPPED, "lost after pick"
        else:
            note("die not on the wafer and never sealed: missing")
            rec.result, rec.reason = UnitResult.MISSING, "gone at pick"
        return rec

    close_open(StepStatus.ABANDONED, "interrupted before any pick")
    note("no pick began: unit starts again")
    rec.start_at = "move_to_die"
    unit.die_pose = None
    return rec
