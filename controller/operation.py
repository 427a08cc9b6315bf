"""The station operation loop: run a job (wafer map + substrate layout + die model) on a station.

:func:`run_job` connects the station (every unreachable part is reported; the state stays
Stopped), loads the calibration (refusing a missing / stale / foreign file unless told
``nominal=True``), opens the journal, and then serves the PackML state machine:

- Resetting: enable and home (Z first; axes already homed are only enabled), Z to travel height.
- Starting: drift check (beyond tolerance: Hold with a message to recalibrate), settle an
  interrupted unit from the journal (:mod:`controller.resume`), teach the die model and map the
  wafer from its reference dies (both kept in the journal folder for a resume).
- Execute: dies in the recipe's pick order, each through :class:`controller.cycle.Cycle`, onto
  the next free site; a full strip is indexed (IO INDEX / INDEX_DONE), a finished wafer is
  reported (``wafer_request`` event). Faults go through the fault policy (retry N, skip the
  unit, Hold, Stop, Abort), each recorded with its source. Hold / Stop / Abort take effect at the
  next step boundary; the interlocks (door, e-stop, supply) command them on their own.
- Completing -> Complete: the job is closed in the journal.
- Aborting: quick stop (the vacuum stays as it is: a carried die is not dropped); Clearing:
  alarms reset; after Reset and Start the job goes on from the journal as after a crash.

With ``auto_start`` (the default) the loop issues Reset and Start itself once, at the start;
after an Abort or Stop it waits for the operator (control API, or ``machine.command``) for
``operator_timeout_s``. Times: step timeouts are wall seconds; the blow-off pulse and the
post-release timings are machine seconds, divided by ``time_scale`` (the simulator's speed-up).
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from controller.config import StationConfig
from controller.cycle import (
    DROPPED,
    MISSING,
    NO_VACUUM,
    PICK_FAILED,
    PLACED,
    Cycle,
    CycleContext,
    CycleError,
    CycleSettings,
    DieTarget,
    Pose,
    SiteTarget,
    UnitState,
)
from controller.die_vision import DieModel, DieSighting, TeachError, square_pose, wrap180
from controller.fault_policy import FaultPolicy
from controller.journal import Journal, JournalError, StepStatus, UnitResult
from controller.motion import AxisProfile, Motion
from controller.recipe import Job, SiteRef
from controller.resume import recover_unit
from controller.states import Command, CommandRefused, State, StateMachine
from controller.unit_journal import JournalObserver, unit_from_record
from controller.wafer_mapping import WaferMapping, WaferMappingError, choose_references, fit_mapping

log = logging.getLogger(__name__)

EXIT_OK, EXIT_STOPPED, EXIT_ABORTED, EXIT_START_FAILED = 0, 1, 3, 2
#: drift check at job start: the machine fiducial may be this far (mm) from its calibrated
#: position before the station holds with "recalibrate" (issue 7)
DRIFT_TOLERANCE_MM = 0.010


class JobStartError(RuntimeError):
    """The job could not start (station unreachable, no calibration, journal mismatch, ...)."""


class JobInterruptedError(Exception):
    """The state left Execute for Stopping / Aborting (raised at a step boundary)."""

    def __init__(self, state: State) -> None:
        super().__init__(f"interrupted: {state.value}")
        self.state = state


@dataclass
class JobResult:
    """What a job run ended with; ``exit_code`` 0 = complete."""

    status: str
    exit_code: int
    message: str
    elapsed_s: float = 0.0
    units: list[dict[str, Any]] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)


# fault class of a pick that never sealed -> final unit result after the retries
_SKIP_RESULT = {NO_VACUUM: PICK_FAILED, "vacuum_lost": DROPPED, "die_not_found": MISSING}
# where a unit starts again after a retried fault in a step (the physical pick and place
# steps are never replayed blindly: they go through recovery, which asks the hardware)
_RETRY_FROM = {
    "move_to_die": "move_to_die", "locate_die": "locate_die", "move_to_pick": "move_to_die",
    "pick": "move_to_die", "measure_on_nozzle": "measure_on_nozzle",
    "move_to_site": "move_to_site", "locate_site": "locate_site",
    "move_to_place": "move_to_site", "place": "move_to_site", "verify": "verify",
}


class _Runner:
    """One job on one station; see the module doc."""

    def __init__(self, config: StationConfig, job: Job, station: Any, calibration: Any,
                 journal: Journal, machine: StateMachine, *, time_scale: float,
                 observers: Sequence[Any], auto_start: bool, operator_timeout_s: float,
                 say: Callable[[str], None], measure_on_nozzle: bool | None) -> None:
        self.config, self.job, self.station, self.cal = config, job, station, calibration
        self.journal, self.sm = journal, machine
        self.time_scale = time_scale
        self.auto_start = auto_start
        self.operator_timeout_s = operator_timeout_s
        self.say = say
        self.policy: FaultPolicy = config.faults
        geo = config.geometry
        cyc = config.cycle
        self.observer = JournalObserver(journal, list(observers))
        profiles = {n: AxisProfile(float(getattr(a, "max_velocity", 0) or d.velocity),
                                   float(getattr(a, "max_accel", 0) or d.accel))
                    for n, a, d in ((n, station.axes[n], p) for n, p in _profiles().items())}
        self.motion = Motion(station.axes, profiles)
        want_nozzle = cyc.measure_on_nozzle if measure_on_nozzle is None else measure_on_nozzle
        self.settings = CycleSettings(
            z_travel=max(geo.z_travel, geo.z_safe),
            z_pick=geo.z_pick,
            z_place=geo.z_place,
            vacuum_sealed_kpa=cyc.vacuum_sealed_kpa,
            blow_s=cyc.blow_off_s / time_scale,
            poll_s=0.002 / time_scale,
            pixel_mm=geo.top_pixel_mm,
            bottom_die_px=job.die.size_mm[0] / geo.bottom_pixel_mm,
            timeouts={k: v for k, v in cyc.timeouts.items() if k != "default"},
            default_timeout=float(cyc.timeouts.get("default", 5.0)),
        )
        self.measure_on_nozzle = bool(want_nozzle)
        self.die_model: DieModel | None = None
        self.mapping: WaferMapping | None = None
        self.cycle: Cycle | None = None
        self.started_wall: float | None = None
        self.execute_s = 0.0
        self.unit_extras: dict[str, dict[str, Any]] = {}
        self.placed = 0
        self.strip = job.substrate.first_strip
        self.current_unit: UnitState | None = None
        self.notes: list[str] = []
        self.workdir = Path(journal.path).parent
        self.drift_message = ""
        self._auto_done = False
        self._resume_from: str | None = None
        self.interlocks: Any = None
        self._noted_interlocks: frozenset[Any] = frozenset()

    # ---- state service -----------------------------------------------------------------
    def serve(self) -> JobResult:
        """Run the state machine until Complete, or a Stop/Abort/Hold nobody clears in time."""
        try:
            return self._serve()
        except _OperatorTimeoutError as exc:
            self.journal.finish_job("stopped", {"reason": str(exc)})
            return self.result("held", EXIT_STOPPED, str(exc))

    def _serve(self) -> JobResult:
        sm = self.sm
        waited_since: float | None = None
        while True:
            state = sm.state
            if state is State.COMPLETE:
                placed, wanted = self.placed_count(), self.job.die_count
                if placed < wanted:
                    return self.result(
                        "incomplete", EXIT_STOPPED,
                        f"placed {placed} of {wanted}: wafer {self.job.wafer.wafer_id} or the "
                        "substrate ran out (see the wafer_request / substrate_full event)")
                return self.result("complete", EXIT_OK, f"{placed} placed")
            if state in (State.STOPPED, State.IDLE, State.ABORTED):
                if self.auto_start and not self._auto_done:
                    self._auto(state)
                    continue
                if waited_since is None:
                    waited_since = time.monotonic()
                    self.say(f"{state.value}: waiting for the operator "
                             f"(up to {self.operator_timeout_s:g} s)")
                if time.monotonic() - waited_since > self.operator_timeout_s:
                    status = "aborted" if state is State.ABORTED else "stopped"
                    code = EXIT_ABORTED if state is State.ABORTED else EXIT_STOPPED
                    self.journal.finish_job(status)
                    return self.result(status, code, f"{state.value}; no operator command")
                self._wait_change(state, 0.2)
                continue
            waited_since = None
            if state is State.RESETTING:
                self._act(state, self.do_reset)
            elif state is State.STARTING:
                self._act(state, self.do_start)
            elif state in (State.EXECUTE, State.UNHOLDING, State.HOLDING, State.HELD,
                           State.SUSPENDING, State.SUSPENDED, State.UNSUSPENDING):
                self.do_execute()
            elif state is State.COMPLETING:
                self._act(state, self.do_complete)
            elif state is State.STOPPING:
                self._act(state, self.do_stop)
            elif state is State.ABORTING:
                self._act(state, self.do_abort)
            elif state is State.CLEARING:
                self._act(state, self.do_clear)
            else:
                self._wait_change(state, 0.2)

    def _auto(self, state: State) -> None:
        try:
            if state is State.STOPPED:
                self.sm.command(Command.RESET, "auto start")
            elif state is State.IDLE:
                self._auto_done = True
                self.sm.command(Command.START, "auto start")
            else:
                self._auto_done = True
        except CommandRefused as exc:
            self.say(f"auto start refused: {exc}")
            self._auto_done = True

    def _wait_change(self, state: State, timeout: float) -> None:
        others = [s for s in State if s is not state]
        with contextlib.suppress(TimeoutError):
            self.sm.wait_for(others, timeout)

    def _act(self, state: State, work: Callable[[], None]) -> None:
        """Do the work of an acting state, then state-complete it (unless it changed)."""
        try:
            work()
        except JobInterruptedError:
            return
        except Exception as exc:
            if state in (State.ABORTING, State.CLEARING, State.STOPPING):
                self.say(f"{state.value}: {type(exc).__name__}: {exc}")
            else:
                self.fault("driver" if _is_driver_error(exc) else "sequence",
                           f"{state.value}: {type(exc).__name__}: {exc}", action="abort")
                self._command(Command.ABORT, f"{state.value} failed")
                return
        with contextlib.suppress(CommandRefused):
            self.sm.complete_transition(expected=state)

    def _command(self, cmd: Command, reason: str) -> None:
        try:
            self.sm.command(cmd, reason)
        except CommandRefused as exc:
            log.info("command %s refused: %s", cmd, exc)

    # ---- acting states -----------------------------------------------------------------
    def do_reset(self) -> None:
        axes = self.station.axes
        for name in ("z", "theta", "x", "y"):
            axes[name].enable()
        if not axes["z"].status.homed:
            axes["z"].home()
        else:
            self.motion.move({"z": self.settings.z_travel}, "reset", 10.0)
        for name in ("theta", "x", "y"):
            if not axes[name].status.homed:
                axes[name].home()
        io = self.station.io
        io.set_light("top", 200)
        io.set_light("bottom", 200)
        io.set_blow(False)

    def do_start(self) -> None:
        if not self.drift_message:
            from controller.calibration import check_drift

            if not getattr(self.cal, "nominal", False):
                drift = check_drift(self.station, self.cal, DRIFT_TOLERANCE_MM)
                self.journal.record_event("drift_check", data={"ok": drift.ok,
                                                               "error_mm": drift.error_mm})
                self.say(drift.message)
                if not drift.ok:
                    self.drift_message = drift.message
        self.ensure_models()
        self.index_if_pending()
        self.recover_interrupted()

    def do_complete(self) -> None:
        if self.cycle is not None:
            self.cycle.finish()
        self.journal.finish_job("complete")

    def do_stop(self) -> None:
        for axis in self.station.axes.values():
            try:
                axis.stop()
            except Exception as exc:  # keep stopping the others
                self.say(f"stop {axis.name}: {exc}")

    def do_abort(self) -> None:
        for axis in self.station.axes.values():
            try:
                axis.quick_stop()
            except Exception as exc:  # keep stopping the others
                self.say(f"quick stop {axis.name}: {exc}")

    def do_clear(self) -> None:
        for axis in self.station.axes.values():
            axis.reset_alarm()

    # ---- Starting: models, wafer map, recovery ------------------------------------------
    def ensure_models(self) -> None:
        if self.die_model is None:
            self.die_model, self.mapping = self.teach_and_map()
        self.cycle = Cycle(self.context(), gate=self.gate)

    def context(self) -> CycleContext:
        from vision import locate_cross

        measure = None
        bottom_axis = None
        if self.measure_on_nozzle and "bottom" in self.station.cameras:
            from vision import measure_component

            measure = measure_component
            w, h = self.config.geometry.bottom_image_size
            bottom_axis = self.cal.bottom_point((w - 1) / 2.0, (h - 1) / 2.0)
        assert_model = self.die_model
        if assert_model is None:
            raise JobStartError("no die model")
        return CycleContext(
            motion=self.motion, io=self.station.io, top=self.station.cameras["top"],
            calibration=self.cal, die_model=assert_model, settings=self.settings,
            locate_cross=locate_cross, clock=time.monotonic, sleep=time.sleep,
            bottom=self.station.cameras.get("bottom"), measure_component=measure,
            bottom_axis=bottom_axis, observer=self.observer,
        )

    def look(self, x: float, y: float, what: str) -> np.ndarray:
        hx, hy = self.cal.head_for_camera_at(x, y)
        self.motion.move({"x": hx, "y": hy}, what, self.settings.timeout("move_to_die"))
        frame = self.station.cameras["top"].grab(timeout=self.settings.grab_timeout)
        return np.asarray(frame.image)

    def teach_and_map(self) -> tuple[DieModel, WaferMapping]:
        wafer, spec = self.job.wafer, self.job.die
        size_px = spec.size_mm[0] / self.config.geometry.top_pixel_mm
        template_path = self.workdir / f"{self.job.job_id}-die-template.png"
        mapping_event = self.journal.events("wafer_mapped")
        model: DieModel | None = None
        if spec.template is not None:
            image = cv2.imread(str(spec.template), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise JobStartError(f"die.template: cannot read {spec.template}")
            model = DieModel(image, size_px)
        elif template_path.exists() and mapping_event:
            image = cv2.imread(str(template_path), cv2.IMREAD_GRAYSCALE)
            if image is not None:
                model = DieModel(image, size_px)
        if model is not None and mapping_event:
            bias = mapping_event[-1].data.get("die_bias")
            if bias is not None and spec.template is None:
                model.bias = (float(bias[0]), float(bias[1]), float(bias[2]))
            return model, WaferMapping.from_dict(mapping_event[-1].data)
        refs = choose_references(list(wafer.reference_dies), wafer.rows, wafer.cols)
        teach_cells = ([spec.teach] if spec.teach else []) + [c for c in refs if c != spec.teach]
        step = self.journal.begin_step(None, "wafer_mapping", {"references": refs})
        frames: dict[tuple[int, int], np.ndarray] = {}
        for cell in teach_cells:
            frames[cell] = self.look(*wafer.position(*cell), "wafer_mapping")
            if model is not None:
                break
            try:
                candidate = DieModel.teach(frames[cell], size_px)
            except TeachError as exc:
                self.say(f"teach at die {wafer.die_id(*cell)}: {exc}")
                continue
            model = candidate
            self.say(f"die model taught from {wafer.die_id(*cell)}")
            break
        if model is None:
            self.journal.end_step(step, StepStatus.FAILED, {"error": "no die to teach from"})
            raise JobStartError("wafer mapping: no die outline found at any reference die")
        found: dict[tuple[int, int], tuple[float, float]] = {}
        bias_samples: list[tuple[DieSighting, tuple[float, float, float]]] = []
        inked = 0
        h, w = self.config.geometry.top_image_size[1], self.config.geometry.top_image_size[0]
        for cell in refs:
            if len(found) >= len(wafer.reference_dies):
                break
            image = frames.get(cell)
            if image is None:
                image = self.look(*wafer.position(*cell), "wafer_mapping")
            hx, hy = self.motion.position("x"), self.motion.position("y")
            seen = model.locate(image, ((w - 1) / 2.0, (h - 1) / 2.0),
                                0.4 / self.config.geometry.top_pixel_mm)
            if seen is None:
                continue
            inked += seen.inked
            found[cell] = self.cal.top_point(seen.u, seen.v, hx, hy)
            if not seen.inked:
                with contextlib.suppress(TeachError):
                    bias_samples.append((seen, square_pose(image, size_px, (seen.u, seen.v))))
        model.set_bias(bias_samples)
        try:
            mapping = fit_mapping(found, wafer.position)
        except WaferMappingError as exc:
            self.journal.end_step(step, StepStatus.FAILED, {"error": str(exc)})
            raise JobStartError(str(exc)) from exc
        if inked > len(found) // 2:
            self.say("warning: most reference dies look inked against the taught model")
        self.workdir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(template_path), model.template)
        self.journal.end_step(step, StepStatus.DONE, mapping.to_dict())
        self.journal.record_event("wafer_mapped", wafer.wafer_id,
                                  {**mapping.to_dict(), "die_bias": list(model.bias)})
        self.say(f"wafer mapped from {mapping.references} reference dies, "
                 f"residual {mapping.residual_mm * 1000:.1f} um")
        return model, mapping

    def index_if_pending(self) -> None:
        indexed = self.journal.events("strip_indexed")
        self.strip = self.job.substrate.first_strip + len(indexed)
        for s in self.journal.pending_steps():
            if s.step == "index":
                self.say("resume: a strip index was under way; asking the IO board")
                self.finish_index(s.step_id)

    def recover_interrupted(self) -> None:
        self.current_unit = None
        self.observer.open_step = None
        rec = self.journal.current_unit()
        if rec is None or self.mapping is None:
            for s in self.journal.pending_steps():
                if s.unit_id is None and s.step != "index":
                    self.journal.end_step(s.step_id, StepStatus.ABANDONED, {"resume": "restart"})
            return
        site = self.site_target_for(rec.site_id) if rec.site_id else None
        pending_release = [s for s in self.journal.steps(rec.unit_id)
                           if s.step == "place" and s.site_id]
        if site is None and pending_release:
            site = self.site_target_for(pending_release[-1].site_id or "")
        unit = unit_from_record(rec, site or self.placeholder_site(), self.mapping.position)
        outcome = recover_unit(self.journal, unit, _RecoveryHw(self),
                               self.settings.vacuum_sealed_kpa, self.say)
        self.journal.record_event("resume", rec.die_id, {"notes": outcome.notes})
        if outcome.result is not None:
            self.finish_unit(unit, outcome.result, outcome.reason)
            if outcome.result == PLACED and unit.post_place is not None:
                dx, dy, da = unit.post_place
                self.journal.update_unit(rec.unit_id, post_dx_mm=dx / 1000, post_dy_mm=dy / 1000,
                                         post_dtheta_deg=da)
            return
        if site is None or outcome.reason == "new_site":
            unit.site = self.next_site()
        self.current_unit = unit
        self._resume_from = outcome.start_at

    # ---- sites ---------------------------------------------------------------------------
    def site_target(self, ref: SiteRef) -> SiteTarget:
        return SiteTarget(ref.site_id, ref.strip, ref.index, ref.x_mm, ref.y_mm)

    def site_target_for(self, site_id: str) -> SiteTarget | None:
        for strip in self.job.substrate.strip_numbers():
            for ref in self.job.substrate.sites(strip):
                if ref.site_id == site_id:
                    return self.site_target(ref)
        return None

    def placeholder_site(self) -> SiteTarget:
        return SiteTarget("", self.strip, -1, *self.job.substrate.origin_mm)

    def next_site(self) -> SiteTarget:
        """The next free site, indexing a new strip when the one in place is full."""
        sub = self.job.substrate
        last = sub.first_strip + sub.strips - 1
        while True:
            used = self.journal.sites_used()
            if self.current_unit is not None and self.current_unit.site.site_id:
                used.add(self.current_unit.site.site_id)
            for ref in sub.sites(self.strip):
                if ref.site_id not in used:
                    return self.site_target(ref)
            if self.strip >= last:
                raise _NoSiteError(f"every site of strips {sub.first_strip}..{last} is used")
            self.index_strip()

    def index_strip(self) -> None:
        self.gate("index")
        step = self.journal.begin_step(None, "index", {"from_strip": self.strip})
        self.station.io.start_index()
        self.finish_index(step)

    def finish_index(self, step: int) -> None:
        io = self.station.io
        deadline = time.monotonic() + max(10.0, 5.0 / self.time_scale)
        while not io.index_done():
            if time.monotonic() > deadline:
                self.journal.end_step(step, StepStatus.FAILED, {"error": "INDEX_DONE not seen"})
                raise CycleError("index", "substrate index not done in time", "index",
                                 {"strip": self.strip})
            time.sleep(0.005)
        self.journal.end_step(step, StepStatus.DONE, {})
        self.strip += 1
        self.journal.record_event("strip_indexed", str(self.strip), {"strip": self.strip})
        self.say(f"strip {self.strip} in place")

    # ---- Execute -------------------------------------------------------------------------
    def gate(self, step: str) -> None:
        """Step boundary: go on in Execute; complete Holding/Unholding; raise on Stop/Abort."""
        sm = self.sm
        held_since: float | None = None
        while True:
            state = sm.state
            if state is State.EXECUTE:
                return
            if state in (State.HOLDING, State.SUSPENDING):
                if self.cycle is not None:
                    self.cycle.finish()
                self._complete(state)
            elif state in (State.UNHOLDING, State.UNSUSPENDING):
                self._complete(state)
            elif state in (State.HELD, State.SUSPENDED):
                if held_since is None:
                    held_since = time.monotonic()
                elif time.monotonic() - held_since > self.operator_timeout_s:
                    raise _OperatorTimeoutError(
                        f"{state.value} for {self.operator_timeout_s:g} s with no operator command"
                    )
                self._wait_change(state, 0.2)
            else:
                raise JobInterruptedError(state)

    def _complete(self, state: State) -> None:
        with contextlib.suppress(CommandRefused):
            self.sm.complete_transition(expected=state)

    def do_execute(self) -> None:
        if self.started_wall is None:
            self.started_wall = time.monotonic()
        t0 = time.monotonic()
        try:
            self.gate("start")
            if self.drift_message:
                msg, self.drift_message = self.drift_message, ""
                self.fault("calibration_drift", msg, action="hold")
                self._command(Command.HOLD, msg)
                self.gate("drift")
            if self.cycle is None:
                self.ensure_models()
            self.execute_units()
            if self.cycle is not None:
                self.cycle.finish()
            self._complete(State.EXECUTE)
        except JobInterruptedError:
            pass
        finally:
            self.execute_s += time.monotonic() - t0

    def execute_units(self) -> None:
        job, wafer = self.job, self.job.wafer
        if self.mapping is None:
            raise JobStartError("no wafer map")
        if self.current_unit is not None:
            unit, start = self.current_unit, self._resume_from
            self._resume_from = None
            self.run_unit(unit, start)
        for row, col in wafer.pick_order():
            if self.placed_count() >= job.die_count:
                return
            die_id = wafer.die_id(row, col)
            rec = self.journal.unit_for_die(die_id)
            if rec is not None and rec.result is not UnitResult.PENDING:
                continue
            x, y = self.mapping.position(row, col)
            target = DieTarget(die_id, row, col, x, y)
            common = {"wafer_id": wafer.wafer_id, "wafer_row": row, "wafer_col": col,
                      "expected_x_mm": x, "expected_y_mm": y}
            if (row, col) in wafer.bad or (row, col) in wafer.skip:
                result = "skipped_bad" if (row, col) in wafer.bad else "skipped"
                self.journal.record_unit(die_id, result=result, reason="recipe", **common)
                continue
            self.gate("unit")
            try:
                site = self.next_site()
            except _NoSiteError as exc:
                self.journal.record_event("substrate_full", data={"message": str(exc)})
                self.say(str(exc))
                return
            unit_id = self.journal.record_unit(die_id, result="pending", **common)
            unit = UnitState(target, site, unit_id=unit_id)
            self.current_unit = unit
            self.run_unit(unit, None)
        if self.placed_count() < job.die_count:
            self.journal.record_event("wafer_request", wafer.wafer_id,
                                      {"placed": self.placed_count(), "wanted": job.die_count})
            self.say(f"wafer {wafer.wafer_id} done with {self.placed_count()} of "
                     f"{job.die_count} placed: load a new wafer (wafer_request)")

    def placed_count(self) -> int:
        return self.journal.counters().placed

    def run_unit(self, unit: UnitState, start_at: str | None) -> None:
        """One unit through the cycle under the fault policy, until it has a final result."""
        cycle = self.cycle
        if cycle is None:
            raise JobStartError("cycle not ready")
        attempts: dict[str, int] = {}
        while True:
            try:
                cycle.run_unit(unit, start_at)
            except CycleError as err:
                self.observer.step_failed(unit, str(err))
                self.journal_incidents(unit)
                start_at = self.handle_fault(unit, err, attempts)
                if start_at is None:
                    return
                continue
            except JobInterruptedError:
                raise
            except Exception as exc:
                self.observer.step_failed(unit, str(exc))
                raise
            self.journal_incidents(unit)
            self.finish_unit(unit, unit.outcome or "failed", "")
            return

    def journal_incidents(self, unit: UnitState) -> None:
        """Record the faults the steps absorbed themselves (retried within the step)."""
        cycle = self.cycle
        if cycle is None:
            return
        found, cycle.cx.incidents = cycle.cx.incidents, []
        for fault_class, message, source in found:
            self.fault(fault_class, message, unit=unit, source=source,
                       action="retried in the step")

    def handle_fault(self, unit: UnitState, err: CycleError, attempts: dict[str, int]
                     ) -> str | None:
        """Apply the policy; returns the step to go on from, or None when the unit is done."""
        self.note_interlocks()
        if err.fault_class in ("communication", "driver", "step_timeout", "drive_alarm"):
            err = self.alarm_behind(err)
        cls = err.fault_class
        attempts[cls] = attempts.get(cls, 0) + 1
        decision = self.policy.decide(cls, attempts[cls])
        if err.outcome is not None and decision.retry:
            decision = self.policy.decide(cls, 10**6)
        self.fault(cls, str(err), unit=unit, source=err.source, action=str(decision))
        if err.outcome is not None:  # the fault decided the unit (e.g. dropped)
            self.finish_unit(unit, err.outcome, str(err))
            return None
        if decision.retry:
            return self.retry_from(unit, err)
        action = decision.action
        if action == "skip_unit":
            self.make_nozzle_safe(unit)
            self.finish_unit(unit, _SKIP_RESULT.get(cls, "failed"), str(err))
            return None
        command = {"hold": Command.HOLD, "stop": Command.STOP, "abort": Command.ABORT}[action]
        self._command(command, f"{cls}: {err}")
        self.gate(err.step)  # Held until Unhold; raises on Stop / Abort
        return self.retry_from(unit, err)

    def note_interlocks(self) -> None:
        """A fault while an interlock is active: record the interlock as its source too."""
        if self.interlocks is None:
            return
        try:
            self.interlocks.poll()  # a fresh look: the e-stop may be why a drive refused
        except Exception as exc:  # the poller thread reports unreadable inputs itself
            log.debug("interlock poll: %s", exc)
        active = self.interlocks.active
        if active and active != self._noted_interlocks:
            self.fault("interlock", "; ".join(self.interlocks.describe()),
                       source={"part": "io"}, action="(interlock active)")
        self._noted_interlocks = active

    def alarm_behind(self, err: CycleError) -> CycleError:
        """A refused command or a timeout may hide a drive alarm: ask every drive."""
        for name, axis in self.station.axes.items():
            try:
                status = axis.status
            except Exception as exc:  # the drive does not answer: keep the original fault
                log.debug("alarm check on %s failed: %s", name, exc)
                continue
            if status.alarm_code:
                return CycleError(
                    "drive_alarm",
                    f"drive {name} in alarm {status.alarm_code:#x} {status.alarm_text} ({err})",
                    err.step, {**err.source, "axis": name}, err.outcome,
                )
        return err

    def retry_from(self, unit: UnitState, err: CycleError) -> str | None:
        """Where to go on after a retried fault; the pick and place steps go through recovery."""
        if err.step in ("pick", "place", "move_to_place"):
            outcome = recover_unit(self.journal, unit, _RecoveryHw(self),
                                   self.settings.vacuum_sealed_kpa, self.say)
            if outcome.result is not None:
                self.finish_unit(unit, outcome.result, outcome.reason)
                return None
            if outcome.reason == "new_site":
                unit.site = self.next_site()
            return outcome.start_at
        return _RETRY_FROM.get(err.step, "move_to_die")

    def make_nozzle_safe(self, unit: UnitState) -> None:
        """Before giving up on a unit: Z up and, if a die is still held, keep it (Hold)."""
        z = self.motion.position("z")
        if z < self.settings.z_travel - 0.05:
            self.motion.move({"z": self.settings.z_travel}, "recover", 10.0)

    def finish_unit(self, unit: UnitState, result: str, reason: str) -> None:
        if unit.unit_id is None:
            return
        fields: dict[str, Any] = {"result": result, "reason": reason or None}
        if result == PLACED:
            fields["site_id"] = unit.site.site_id
        self.journal.update_unit(unit.unit_id, **fields)
        self.unit_extras[unit.die.die_id] = {"motion_times": dict(unit.motion_times),
                                             "cycle_step_times": dict(unit.step_times)}
        if self.current_unit is unit:
            self.current_unit = None

    def fault(self, fault_class: str, message: str, *, unit: UnitState | None = None,
              source: dict[str, Any] | None = None, action: str = "") -> None:
        src = dict(source or {})
        self.journal.record_fault(
            fault_class, message,
            unit_id=unit.unit_id if unit else None,
            axis=src.get("axis") or src.get("part"),
            die_id=src.get("die") or (unit.die.die_id if unit else None),
            site_id=src.get("site") or (unit.site.site_id if unit else None),
            action=action, data={k: str(v) for k, v in src.items()},
        )
        self.say(f"fault {fault_class}: {message} -> {action}")

    # ---- result --------------------------------------------------------------------------
    def result(self, status: str, code: int, message: str) -> JobResult:
        units = []
        for rec in self.journal.units():
            d = rec.to_dict()
            extra = self.unit_extras.get(rec.die_id, {})
            d["motion_times"] = extra.get("motion_times", {})
            if extra.get("cycle_step_times"):
                d["step_times"] = extra["cycle_step_times"]
            for key, src in (("post_dx_um", "post_dx_mm"), ("post_dy_um", "post_dy_mm")):
                d[key] = None if d.get(src) is None else d[src] * 1000.0
            d["post_dtheta_deg"] = d.get("post_dtheta_deg")
            units.append(d)
        faults = [f.to_dict() for f in self.journal.faults()]
        events = [{"kind": e.kind, "ref": e.ref, "time": e.time, "data": e.data}
                  for e in self.journal.events()]
        meta = {"job": self.job.job_id, "station": self.config.station_id,
                "calibration": "nominal" if getattr(self.cal, "nominal", False) else "file",
                "measure_on_nozzle": self.measure_on_nozzle, "time_scale": self.time_scale,
                "notes": self.notes}
        return JobResult(status, code, message, self.execute_s, units, faults, events, meta)


class _OperatorTimeoutError(Exception):
    """Held (or Suspended) longer than the operator timeout."""


class _NoSiteError(Exception):
    """No free site is left on the strips of the job."""


class _RecoveryHw:
    """The station as :mod:`controller.resume` asks it."""

    def __init__(self, runner: _Runner) -> None:
        self.r = runner

    def raise_z(self) -> None:
        r = self.r
        if r.motion.position("z") < r.settings.z_travel - 0.02:
            r.motion.move({"z": r.settings.z_travel}, "recover", 10.0)

    def vacuum_valve(self) -> bool:
        return bool(self.r.station.io.status().vacuum)

    def vacuum_kpa(self) -> float:
        return float(self.r.station.io.vacuum_kpa())

    def set_vacuum(self, on: bool) -> None:
        self.r.station.io.set_vacuum(on)

    def look_for_die(self, x: float, y: float) -> Pose | None:
        r = self.r
        if r.die_model is None:
            return None
        image = r.look(x, y, "recover")
        hx, hy = r.motion.position("x"), r.motion.position("y")
        h, w = image.shape[:2]
        seen = r.die_model.locate(image, ((w - 1) / 2.0, (h - 1) / 2.0),
                                  r.settings.search_radius_mm / r.settings.pixel_mm)
        if seen is None:
            return None
        px, py = r.cal.top_point(seen.u, seen.v, hx, hy)
        return Pose(px, py, wrap180(r.cal.top_angle(seen.angle)))


def _profiles() -> dict[str, AxisProfile]:
    from controller.motion import DEFAULT_PROFILES

    return DEFAULT_PROFILES


def _is_driver_error(exc: BaseException) -> bool:
    return any(c.__name__ == "DriverError" for c in type(exc).__mro__)


def _load_calibration(config: StationConfig, nominal: bool) -> Any:
    from controller.calibration_model import load_calibration, nominal_calibration

    if nominal:
        return nominal_calibration(config.geometry, config.station_id)
    return load_calibration(config.calibration.path, config.station_id,
                            config.calibration.max_age_s)


def connect_station(config: StationConfig, say: Callable[[str], None]) -> Any:
    """Station.connect; on failure report every failed part and raise JobStartError."""
    from drivers.errors import StationConnectError
    from drivers.station import Station

    if config.drivers is None:
        raise JobStartError("drivers: station.toml has no [drivers] table")
    try:
        return Station.connect(config.drivers)
    except StationConnectError as exc:
        lines = [f"  {part}: {type(err).__name__}: {err}" for part, err in exc.failures.items()]
        msg = "station not connected; unreachable parts:\n" + "\n".join(lines)
        say(msg)
        raise JobStartError(msg) from exc


def run_job(
    config: StationConfig,
    job: Job,
    resume: bool = False,
    *,
    nominal: bool = False,
    time_scale: float = 1.0,
    machine: StateMachine | None = None,
    observers: Sequence[Any] = (),
    auto_start: bool = True,
    operator_timeout_s: float = 600.0,
    api: bool = True,
    progress: bool = True,
    say: Callable[[str], None] | None = None,
    measure_on_nozzle: bool | None = None,
    on_ready: Callable[[StateMachine], None] | None = None,
) -> JobResult:
    """Run ``job`` on the station of ``config``; see the module doc.

    ``resume``: go on with the journaled job of the same id (refused if the journal has none);
    without it a journal that already holds this job unfinished is refused. ``machine``: the
    state machine to use (tests and the demo command it); ``on_ready(machine)`` is called once
    the station is connected. Returns a :class:`JobResult`; a start failure (unreachable parts,
    calibration, journal) is a :class:`JobStartError` with the reason, the state left Stopped.
    """
    from controller.interlocks import Interlocks

    speak = say or (lambda msg: print(msg, flush=True))
    sm = machine or StateMachine()
    station = connect_station(config, speak)
    closers: list[Callable[[], None]] = [station.close]
    try:
        try:
            cal = _load_calibration(config, nominal)
        except ValueError as exc:
            raise JobStartError(f"calibration: {exc} (run chipcell calibrate, or pass "
                                "--nominal for an uncalibrated baseline run)") from exc
        journal = Journal.open(config.journal_path)
        closers.append(journal.close)
        existing = None
        try:
            journal.resume_job(job.job_id)
            existing = journal.job
        except JournalError:  # no such job in this journal; a damaged journal propagates
            existing = None
        if resume and existing is None:
            raise JobStartError(f"--resume: journal {config.journal_path} has no job "
                                f"{job.job_id!r}")
        if not resume and existing is not None and existing.status != "complete":
            raise JobStartError(f"journal {config.journal_path} already holds job "
                                f"{job.job_id!r} ({existing.status}); use --resume")
        if existing is not None and existing.status == "complete":
            raise JobStartError(f"job {job.job_id!r} is already complete in "
                                f"{config.journal_path}")
        journal.start_job(job.job_id, job.digest, station_id=config.station_id,
                          die_count=job.die_count)
        if resume:
            journal.record_event("resume", data={"at": time.time()})
        runner = _Runner(config, job, station, cal, journal, sm, time_scale=time_scale,
                         observers=observers, auto_start=auto_start,
                         operator_timeout_s=operator_timeout_s, say=speak,
                         measure_on_nozzle=measure_on_nozzle)
        interlocks = Interlocks(
            sm, station.io.status, supply_min_kpa=config.interlocks.supply_min_kpa,
            debounce_s=config.interlocks.debounce_s,
            on_trip=lambda trip: runner.fault("interlock", trip.message,
                                              action=trip.command.value),
        )
        runner.interlocks = interlocks
        interlocks.start(config.interlocks.poll_s)
        closers.append(interlocks.close)
        if api:
            from controller.api import ControlApi

            server = ControlApi(sm, host=config.api.host, port=config.api.port,
                                token=config.api.token, journal=journal, interlocks=interlocks)
            try:
                host, port = server.start()
                closers.append(server.close)
                speak(f"control API on http://{host}:{port}")
            except OSError as exc:
                speak(f"warning: control API not started ({config.api.host}:{config.api.port}: "
                      f"{exc}); the job runs without it")
        if progress:
            closers.append(_start_progress(sm, journal))
        if on_ready is not None:
            on_ready(sm)
        return runner.serve()
    finally:
        for close in reversed(closers):
            try:
                close()
            except Exception as exc:  # closing the rest matters more
                log.warning("closing: %s", exc)


def _start_progress(sm: StateMachine, journal: Journal) -> Callable[[], None]:
    """A thread refreshing the progress line from the journal; returns its closer."""
    from controller.progress import Progress, ProgressSnapshot

    display = Progress()
    stop = threading.Event()

    def run() -> None:
        while not stop.wait(0.25):
            try:
                c = journal.counters()
                faults = journal.faults(limit=1)
                unit = journal.current_unit()
                # done / total: good dies placed of the job's die count (skipped dies are
                # counted in "skipped", they do not count towards the job)
                display.update(ProgressSnapshot(
                    state=sm.state.value, done=c.placed, total=c.planned, uph=journal.uph(),
                    placed=c.placed, skipped=c.skipped_total, failed=c.failed_total,
                    last_fault=(f"{faults[-1].fault_class} {faults[-1].die_id or ''}"
                                if faults else ""),
                    unit=unit.die_id if unit else ""))
            except Exception as exc:  # the display must never stop the job
                log.debug("progress: %s", exc)

    thread = threading.Thread(target=run, name="chipcell-progress", daemon=True)
    thread.start()

    def close() -> None:
        stop.set()
        thread.join(2.0)
        display.close()

    return close


def dump_result(result: JobResult, path: Path) -> None:
    """Write a JobResult as JSON (for subprocess runs)."""
    path.write_text(json.dumps(result.__dict__, indent=2, default=str))


__all__ = ["JobInterruptedError", "JobResult", "JobStartError", "connect_station", "run_job"]
