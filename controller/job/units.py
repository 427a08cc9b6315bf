"""Execute: the units of the job, one after another, each under the fault policy.

:class:`UnitRunner` takes the dies in the recipe's pick order, gives each the next free site
and runs it through the cycle. A step that fails is a fault of a named class; before the policy
acts, the machine is put in a known state (the cycle already quick-stopped the axes of the move
in flight; Z goes up to travel height, vertically; the vacuum stays as it is). Then:

- ``retry``: the unit goes on from the step the fault's step maps to (pick and place go through
  recovery, which asks the hardware what happened);
- ``skip_unit``: the unit ends with the result of its fault (``missing`` after the retries of
  ``die_not_found``, ``pick_failed``, ...), recorded with the fault: never silently. A die still
  on the nozzle is never skipped: the station holds instead;
- ``hold`` / ``stop`` / ``abort``: the command, then the unit waits at the gate (after Unhold
  it goes on, as after a retry).

``[mapping] max_consecutive_not_found`` dies in a row not found hold the station
(``wafer_map``): the map or the teach is suspect, and the rest of the wafer is not written off.
With a prober's wafer map (``[wafer] map``), more than ``[mapping] max_map_mismatches`` dies
the map calls good but vision finds inked or missing hold the station too
(:class:`controller.job.maps.mismatch.MapMismatches`).
A wait cut short by Hold, Stop, Abort or an interlock (:class:`CycleInterrupted`) is not a
fault: the unit waits at the gate and goes on after Unhold, through recovery.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from controller.cycle import CycleError, CycleInterrupted, DieTarget, UnitState
from controller.job.context import JobContext
from controller.job.fault_log import FaultLog
from controller.job.maps import BinClass
from controller.job.maps.mismatch import MapMismatches
from controller.job.recovery import StationRecovery
from controller.job.resume import recover_unit
from controller.job.sites import NoSiteError, Sites
from controller.journal import UnitResult
from controller.station.service import StateService
from controller.station.states import Command
from controller.vocabulary import FaultClass
from drivers.errors import DriverError

log = logging.getLogger(__name__)

#: final unit result of a skipped unit, by the fault that decided it
SKIP_RESULT: dict[FaultClass, UnitResult] = {
    FaultClass.VACUUM_NOT_REACHED: UnitResult.PICK_FAILED,
    FaultClass.VACUUM_LOST: UnitResult.DROPPED,
    FaultClass.DIE_NOT_FOUND: UnitResult.MISSING,
}
#: where a unit starts again after a retried fault or an interruption in a step (the physical
#: pick and place steps are never replayed blindly: they go through recovery). A locate starts
#: again from the move before it: with overlap the head has already left the spot the frame
#: was grabbed at (or was stopped half-way there by a Hold)
RETRY_FROM: dict[str, str] = {
    "move_to_die": "move_to_die", "locate_die": "move_to_die", "move_to_pick": "move_to_die",
    "measure_on_nozzle": "measure_on_nozzle", "move_to_site": "move_to_site",
    "locate_site": "move_to_site", "verify": "verify",
}
_RECOVER_STEPS = frozenset({"pick", "place", "move_to_place"})
_COMMANDS = {"hold": Command.HOLD, "stop": Command.STOP, "abort": Command.ABORT}


class UnitRunner:
    """Runs ``ctx``'s units; ``service`` gives the gate and commands, ``faults`` the log."""

    def __init__(self, ctx: JobContext, service: StateService, sites: Sites, faults: FaultLog,
                 recovery: StationRecovery, clock: Callable[[], float] = time.monotonic
                 ) -> None:
        self.ctx = ctx
        self.service = service
        self.sites = sites
        self.faults = faults
        self.recovery = recovery
        self._clock = clock
        self.not_found: list[UnitState] = []  # dies not found in a row
        self.reopened = False  # dies of a not-found streak were set back to pending
        die_map = ctx.job.wafer.die_map
        self.map_check = (None if die_map is None else
                          MapMismatches(die_map, ctx.config.mapping.max_map_mismatches))

    # ---- the units ---------------------------------------------------------------------
    def execute_units(self) -> bool:
        """Run the units of the wafer on the chuck; True when its dies ran out before the
        job's count (a ``wafer_request``: the runner loads the next wafer of the magazine)."""
        ctx = self.ctx
        job, wafer, mapping = ctx.job, ctx.job.wafer, ctx.mapping
        if mapping is None:
            raise CycleError(FaultClass.SEQUENCE, "no wafer map", "execute")
        if ctx.current_unit is not None:
            unit, start = ctx.current_unit, ctx.resume_from
            ctx.resume_from = None
            self.run_unit(unit, start)
            self.learn_position(unit)
            self.check_map(unit)
            self.check_spc(unit)
        for row, col in wafer.pick_order():
            if self.placed() >= job.die_count:
                return False
            die_id = wafer.die_id(row, col)
            rec = ctx.journal.unit_for_die(die_id)
            if rec is not None and rec.result is not UnitResult.PENDING:
                continue
            x, y = mapping.position(row, col)
            if ctx.local is not None:  # local alignment: the recent dies' residuals
                x, y = ctx.local.refine((x, y))
            common = {"wafer_id": wafer.wafer_id, "wafer_row": row, "wafer_col": col,
                      "expected_x_mm": x, "expected_y_mm": y}
            if (row, col) in wafer.bad or (row, col) in wafer.skip:
                result = UnitResult.SKIPPED_BAD if (row, col) in wafer.bad else UnitResult.SKIPPED
                by_map = (wafer.die_map is not None
                          and wafer.die_map.bin_class(row, col) is not BinClass.GOOD)
                ctx.journal.record_unit(die_id, result=result,
                                        reason="wafer map" if by_map else "recipe", **common)
                continue
            self.service.gate("unit")
            if ctx.between_units is not None:
                ctx.between_units()  # e.g. a drift check (Z up, no die on the nozzle)
            try:
                site = self.sites.next_site()
            except NoSiteError as exc:
                ctx.journal.record_event("substrate_full", data={"message": str(exc)})
                ctx.say(str(exc))
                return False
            unit_id = ctx.journal.record_unit(die_id, result="pending", **common)
            unit = UnitState(DieTarget(die_id, row, col, x, y), site, unit_id=unit_id)
            ctx.current_unit = unit
            self.run_unit(unit, None)
            self.learn_position(unit)
            self.check_map(unit)
            self.check_spc(unit)
        if self.reopened and self.placed() < job.die_count:
            self.reopened = False  # the streak's dies again, after the operator's Unhold
            return self.execute_units()
        if self.placed() < job.die_count:
            ctx.journal.record_event("wafer_request", wafer.wafer_id,
                                     {"placed": self.placed(), "wanted": job.die_count})
            ctx.say(f"wafer {wafer.wafer_id} done with {self.placed()} of "
                    f"{job.die_count} placed: load a new wafer (wafer_request)")
            return True
        return False

    def learn_position(self, unit: UnitState) -> None:
        """Local alignment learns where the unit's die was found against the wafer map."""
        ctx = self.ctx
        if ctx.local is None or ctx.mapping is None or unit.die_pose is None:
            return
        mapped = ctx.mapping.position(unit.die.row, unit.die.col)
        ctx.local.observe(mapped, (unit.die_pose.x, unit.die_pose.y))

    def check_spc(self, unit: UnitState) -> None:
        """Hold with the rule named when the post-place x-bar chart signals (the feedback
        module doc); Unhold goes on with the chart's run rules started over."""
        feedback = self.ctx.feedback
        if feedback is None:
            return
        signals = feedback.take_signals()
        if not signals:
            return
        message = signals[0].message()
        self.ctx.journal.record_event("spc_signal", unit.die.die_id, {
            "axis": signals[0].axis, "rule": signals[0].rule, "mean": signals[0].mean,
            "sigma": signals[0].sigma, "subgroup": signals[0].subgroup,
            "feedback": feedback.to_dict()})
        self.faults.record(FaultClass.PLACE_VERIFY, message, unit=unit, action="hold")
        self.service.command(Command.HOLD, message)
        self.service.gate("spc")

    def check_map(self, unit: UnitState) -> None:
        """Hold when the wafer map and vision disagree on too many dies (module doc)."""
        die_map = self.ctx.job.wafer.die_map
        if die_map is None or unit.unit_id is None:
            return
        if self.map_check is None or self.map_check.die_map is not die_map:  # a new wafer
            self.map_check = MapMismatches(die_map, self.ctx.config.mapping.max_map_mismatches)
        rec = self.ctx.journal.unit(unit.unit_id)
        if self.map_check.observe(unit.die.die_id, unit.die.row, unit.die.col, rec.result):
            message = self.map_check.message()
            self.map_check.reset()
            self.faults.record(FaultClass.WAFER_MAP, message, unit=unit, action="hold")
            self.service.command(Command.HOLD, message)
            self.service.gate("wafer_map")

    def placed(self) -> int:
        return self.ctx.journal.counters().placed

    def run_unit(self, unit: UnitState, start_at: str | None) -> None:
        """One unit through the cycle under the fault policy, until it has a final result."""
        ctx = self.ctx
        cycle = ctx.cycle
        if cycle is None:
            raise CycleError(FaultClass.SEQUENCE, "cycle not ready", "execute")
        attempts: dict[FaultClass, int] = {}
        while True:
            try:
                cycle.run_unit(unit, start_at)
            except CycleInterrupted as intr:
                ctx.observer.step_failed(unit, str(intr))
                self.journal_incidents(unit)
                self.service.gate(intr.step)  # Held until Unhold; raises on Stop / Abort
                start_at = self.retry_from(unit, intr.step)
            except CycleError as err:
                ctx.observer.step_failed(unit, str(err))
                self.journal_incidents(unit)
                start_at = self.handle_fault(unit, err, attempts)
            else:
                self.journal_incidents(unit)
                self.not_found.clear()
                self.finish_unit(unit, unit.outcome or UnitResult.FAILED, "")
                return
            if start_at is None:
                return

    def journal_incidents(self, unit: UnitState) -> None:
        """Record the faults the steps absorbed themselves (retried within the step)."""
        cycle = self.ctx.cycle
        if cycle is None:
            return
        found, cycle.cx.incidents = cycle.cx.incidents, []
        for fault_class, message, source in found:
            self.faults.record(fault_class, message, unit=unit, source=source,
                               action="retried in the step")

    # ---- faults ------------------------------------------------------------------------
    def handle_fault(self, unit: UnitState, err: CycleError, attempts: dict[FaultClass, int]
                     ) -> str | None:
        """Make safe, apply the policy; returns the step to go on from, or None when done."""
        self.faults.note_interlocks()
        err = self.faults.alarm_behind(err)
        cls = FaultClass(err.fault_class)
        attempts[cls] = attempts.get(cls, 0) + 1
        policy = self.ctx.config.faults
        decision = policy.decide(cls, attempts[cls])
        if err.outcome is not None and decision.retry:
            decision = policy.decide(cls, 10**6)
        safe = self.make_safe()
        action = decision.action
        if action == "skip_unit" and err.outcome is None and self.die_on_nozzle():
            action = "hold"  # a die still held is never written off
            safe.append("a die is on the nozzle: holding instead of skipping")
        self.faults.record(cls, str(err), unit=unit, source=err.source,
                           action=str(decision) if action == decision.action
                           else f"{decision} -> hold ({'; '.join(safe)})")
        if err.outcome is not None:  # the fault decided the unit (e.g. dropped)
            self.finish_unit(unit, err.outcome, str(err))
            return None
        if decision.retry:
            return self.retry_from(unit, err.step)
        if action == "skip_unit":
            if cls is FaultClass.DIE_NOT_FOUND and self.count_not_found(unit):
                return self.retry_from(unit, "move_to_die")
            self.finish_unit(unit, SKIP_RESULT.get(cls, UnitResult.FAILED), str(err))
            return None
        self.service.command(_COMMANDS[action], f"{cls}: {err}")
        self.service.gate(err.step)  # Held until Unhold; raises on Stop / Abort
        return self.retry_from(unit, err.step)

    def on_deferred_fault(self, unit: UnitState, err: CycleError) -> None:
        """A deferred job of an earlier unit failed (its post-place verify): record it against
        that unit and apply the policy's fallback (a placed die cannot be retried)."""
        cls = FaultClass(err.fault_class)
        decision = self.ctx.config.faults.decide(cls, 10**6)
        self.faults.record(cls, str(err), unit=unit, source=err.source, action=str(decision))
        if unit.unit_id is not None:
            self.ctx.journal.update_unit(unit.unit_id, reason=f"{cls}: {err}")
        command = _COMMANDS.get(decision.action)
        if command is not None:
            self.service.command(command, f"{cls}: {err}")

    def count_not_found(self, unit: UnitState) -> bool:
        """One more die not found in a row; True (after holding) when that makes too many.

        The hold sets the streak's earlier dies back to pending, so after Unhold every die of
        the streak is looked for again (none is written off on a suspect map or teach)."""
        self.not_found.append(unit)
        limit = self.ctx.config.mapping.max_consecutive_not_found
        if len(self.not_found) < limit:
            return False
        streak, self.not_found = self.not_found, []
        dies = ", ".join(u.die.die_id for u in streak)
        message = (f"{limit} dies in a row not found ({dies}): the wafer map or the die teach "
                   "is suspect; check them, then Unhold (these dies are looked for again)")
        self.faults.record(FaultClass.WAFER_MAP, message, unit=unit, action="hold")
        for earlier in streak[:-1]:
            if earlier.unit_id is not None:
                self.ctx.journal.update_unit(earlier.unit_id, result=UnitResult.PENDING,
                                             reason="looked for again after the not-found hold")
                self.reopened = True
        self.service.command(Command.HOLD, message)
        self.service.gate("locate_die")
        return True

    def retry_from(self, unit: UnitState, step: str) -> str | None:
        """Where to go on after a retried fault; the pick and place steps go through recovery."""
        if step in _RECOVER_STEPS:
            ctx = self.ctx
            outcome = recover_unit(ctx.journal, unit, self.recovery,
                                   ctx.settings.vacuum_sealed_kpa, ctx.say)
            if outcome.result is not None:
                self.finish_unit(unit, UnitResult(outcome.result), outcome.reason)
                return None
            if outcome.reason == "new_site":
                unit.site = self.sites.next_site()
            return outcome.start_at
        return RETRY_FROM.get(step, "move_to_die")

    def make_safe(self) -> list[str]:
        """Known state after a fault: axes stopped (the cycle halted them), Z at travel height
        (straight up). Returns what could not be done, one line each."""
        ctx = self.ctx
        try:
            if ctx.motion.position("z") < ctx.settings.z_travel - 0.05:
                ctx.motion.move({"z": ctx.settings.z_travel}, "recover", 10.0)
        except (DriverError, CycleInterrupted) as exc:
            log.warning("make safe: Z not raised: %s", exc)
            return [f"Z not raised ({type(exc).__name__}: {exc})"]
        return []

    def die_on_nozzle(self) -> bool:
        """Whether the vacuum holds a die: the sensor above the sealed level (with the valve
        on, or off when a sticking valve kept the die on the nozzle at release)."""
        io = self.ctx.station.io
        try:
            return float(io.vacuum_kpa()) >= self.ctx.settings.vacuum_sealed_kpa
        except DriverError:
            return True  # cannot tell: assume it is held (never write off a held die)

    def finish_unit(self, unit: UnitState, result: UnitResult, reason: str) -> None:
        ctx = self.ctx
        if unit.unit_id is None:
            return
        fields: dict[str, Any] = {"result": result, "reason": reason or None}
        if result is UnitResult.PLACED:
            fields["site_id"] = unit.site.site_id
        ctx.journal.update_unit(unit.unit_id, **fields)
        ctx.unit_extras[unit.die.die_id] = {"motion_times": dict(unit.motion_times),
                                            "cycle_step_times": dict(unit.step_times)}
        if ctx.current_unit is unit:
            ctx.current_unit = None
