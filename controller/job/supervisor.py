"""Jobs one after another on a :class:`~controller.job.session.StationSession`.

:class:`JobSupervisor` holds the loaded job (the selected recipe) and serves its
:class:`~controller.job.runner.JobRunner`; when the job ends it stays up for the next one.
The rules, on the PackML model (:mod:`controller.station.states`), the same for every
interface (HMI / API, SECS/GEM; a refusal is a :class:`JobRefused` naming the reason):

- **select** a recipe only in Stopped, Idle, Complete or Aborted (:data:`SELECT_STATES`)
  and not while a calibration runs. The job loaded before ends there (journaled stopped or
  aborted; a completed job is closed already). The new one is checked first (the calibration
  file, the journal: a job id the journal holds complete is refused, a stopped one goes on
  where it stopped), then loaded: its journal job started and a ``job_loaded`` event
  recorded, so the line adapters name it.
- **Reset and Start need a loaded job**, and are refused while a calibration runs (a guard on
  the state machine).
- **start** runs the loaded job: Idle -> Start; Stopped or Complete -> Reset, then Start once
  Idle; Aborted is refused (Clear first).
- **calibrate** only in :data:`SELECT_STATES`: homes the axes not yet homed, runs
  :func:`controller.calibration.run_calibration`, saves it to ``[calibration] path``; the
  loaded job is loaded again with it (a half-done job goes on from its journal).
- With no job loaded, Stopping, Aborting and Clearing are still served (station-level
  routines of :class:`~controller.job.acting.ActingRoutines`).

Threads: :meth:`JobSupervisor.serve_forever` (or :meth:`run_one`) runs in the caller's thread
and serves the state machine; :meth:`select`, :meth:`start` and :meth:`calibrate` come from
the API and SECS threads; a calibration runs in its own thread.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from controller.flat_fields import calibration_mismatch, flat_field_ids
from controller.job.acting import ActingRoutines
from controller.job.context import JobContext, cycle_settings
from controller.job.recipe import Job
from controller.job.result import JobResult
from controller.job.runner import JobReplacedError, JobRunner
from controller.job.session import (
    JobStartError,
    StationSession,
    load_job_calibration,
    open_job_journal,
)
from controller.job.unit_journal import JournalObserver
from controller.journal import JournalError
from controller.station.service import StateService
from controller.station.states import (
    STATE_COMPLETE,
    Command,
    CommandRefused,
    State,
    Transition,
)
from controller.vocabulary import FaultClass

__all__ = ["SELECT_STATES", "JobRefused", "JobSupervisor"]

log = logging.getLogger(__name__)

#: states in which a recipe may be selected and the station calibrated
SELECT_STATES = frozenset({State.STOPPED, State.IDLE, State.COMPLETE, State.ABORTED})
_WAITS = frozenset({State.STOPPED, State.IDLE, State.ABORTED})
_IDLE_ACTING = frozenset({State.STOPPING, State.ABORTING, State.CLEARING})
_NAMES = ", ".join(s.value for s in State if s in SELECT_STATES)


class JobRefused(CommandRefused):
    """A select, start or calibration the state rules do not allow now (the reason says
    why); ``command`` is ``"Select"``, ``"Start"`` or ``"Calibrate"``."""


@dataclasses.dataclass(frozen=True)
class _Pending:
    job: Job
    recipe: str
    source: str
    resume: bool | None


class _SupervisedService(StateService):
    """The state service of a supervised job: its wait in Stopped, Idle or Aborted ends
    (:class:`JobReplacedError`) when another job is waiting to be loaded."""

    def __init__(self, *args: Any, replacement: Callable[[], str | None], **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.replacement = replacement

    def wait_change(self, state: State, timeout: float) -> None:
        if state in _WAITS:
            why = self.replacement()
            if why:
                raise JobReplacedError(state, why)
            timeout = min(timeout, 0.05)
        super().wait_change(state, timeout)


class JobSupervisor:
    """Loads and serves jobs on ``session``; see the module doc.

    ``nominal``: jobs run on nominal geometry (no calibration file); ``observers`` are given
    every job's cycle; ``operator_timeout_s``: how long a job waits for the operator in a wait
    state before it ends (inf: for ever); ``selectable``: whether recipes may be selected
    (False for a session that runs one job, :func:`controller.job.run.run_job`)."""

    def __init__(self, session: StationSession, *, nominal: bool = False,
                 measure_on_nozzle: bool | None = None, observers: Sequence[Any] = (),
                 operator_timeout_s: float = math.inf, selectable: bool = True,
                 on_result: Callable[[Job, JobResult], None] | None = None) -> None:
        self.session = session
        self.config = session.config
        self.sm = session.sm
        self.nominal = nominal
        self.measure_on_nozzle = (self.config.cycle.measure_on_nozzle
                                  if measure_on_nozzle is None else measure_on_nozzle)
        self.observers = list(observers)
        self.operator_timeout_s = operator_timeout_s
        self.selectable = selectable
        self.on_result = on_result
        self.results: list[tuple[str, JobResult]] = []
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._runner: JobRunner | None = None
        self._recipe = ""
        self._pending: _Pending | None = None
        self._load_error = ""
        self._start_after_reset = False
        self._calibration: dict[str, Any] = {"running": False}
        self._cal_thread: threading.Thread | None = None
        self._closing = threading.Event()
        self._acting = ActingRoutines(session.station, session.motion, self.config.cycle,
                                      session.z_travel, session.say)
        self._removers = [self.sm.add_guard(self._guard), self.sm.on_change(self._on_change)]

    # ---- reading -----------------------------------------------------------------------
    @property
    def runner(self) -> JobRunner | None:
        """The loaded job's runner (None: no job loaded)."""
        return self._runner

    def describe(self) -> dict[str, Any]:
        """The loaded job, the last result, the calibration run and what is allowed now."""
        with self._lock:
            runner, state = self._runner, self.sm.state
            loaded = None if runner is None else {
                "job_id": runner.ctx.job.job_id, "recipe": self._recipe,
                "die_count": runner.ctx.job.die_count}
            last = None
            if self.results:
                job_id, res = self.results[-1]
                last = {"job_id": job_id, "status": res.status, "message": res.message}
            why = self._why_not(state, "Select")
            return {"selectable": self.selectable, "loaded": loaded,
                    "start_pending": self._start_after_reset, "last_result": last,
                    "load_error": self._load_error or None,
                    "can_select": why is None, "why_not": why,
                    "select_states": sorted(s.value for s in SELECT_STATES),
                    "calibration_run": dict(self._calibration)}

    # ---- commands (API / SECS threads) ---------------------------------------------------
    def select(self, job: Job, recipe: str, source: str, timeout: float = 30.0) -> str:
        """Make ``job`` (from recipe file ``recipe``) the loaded job; returns its id once
        loaded. :class:`JobRefused` with the reason when not allowed or not loadable. On a
        session that runs one job only that job's own recipe is accepted (nothing changes)."""
        with self._lock:
            runner = self._runner
            if not self.selectable and runner is not None and \
                    runner.ctx.job.digest == job.digest and self.sm.state in SELECT_STATES:
                return job.job_id  # the loaded job's own recipe: selected already
            why = self._why_not(self.sm.state, "Select")
            if why is not None:
                raise JobRefused(self.sm.state, "Select", why)
            try:
                load_job_calibration(self.config, self.nominal)
                journal = self.session.open_journal()
                from controller.job.session import job_status_in

                if job_status_in(journal, job.job_id) == "complete":
                    raise JobStartError(f"job {job.job_id!r} is already complete in the "
                                        "journal (a job id runs once: give the recipe a new "
                                        "[job] id)")
            except JobStartError as exc:
                raise JobRefused(self.sm.state, "Select", f"{recipe}: {exc}") from exc
            self._pending = _Pending(job, recipe, source, None)
            self._load_error = ""
            self._wake.notify_all()
            end = time.monotonic() + timeout
            while self._pending is not None and time.monotonic() < end:
                self._wake.wait(0.05)
            if self._pending is not None:
                raise JobRefused(self.sm.state, "Select",
                                 f"{recipe}: not loaded within {timeout:g} s (the station "
                                 f"is {self.sm.state.value})")
            if self._load_error:
                raise JobRefused(self.sm.state, "Select", self._load_error)
            return job.job_id

    def start(self, source: str) -> State:
        """Run the loaded job (see the module doc); the state it led to."""
        with self._lock:
            state = self.sm.state
            if self._runner is None:
                raise JobRefused(state, "Start", "no recipe selected: select one first")
            try:
                if state is State.IDLE:
                    return self.sm.command(Command.START, source)
                if state in (State.STOPPED, State.COMPLETE):
                    self._start_after_reset = True  # before: Resetting may end at once
                    return self.sm.command(Command.RESET, source)
            except CommandRefused as exc:
                self._start_after_reset = False
                raise JobRefused(state, "Start", str(exc)) from exc
            if state is State.ABORTED:
                raise JobRefused(state, "Start", "start refused in state Aborted: Clear "
                                 "first (then Start resets and starts)")
            raise JobRefused(state, "Start", f"start refused in state {state.value}: the "
                             "job runs already (Stop it first to start another)")

    def calibrate(self, source: str) -> None:
        """Start a calibration run in its own thread (see the module doc)."""
        with self._lock:
            why = self._why_not(self.sm.state, "Calibrate")
            if why is not None:
                raise JobRefused(self.sm.state, "Calibrate", why)
            if self.nominal:
                raise JobRefused(self.sm.state, "Calibrate", "calibration refused: this "
                                 "session runs on nominal geometry (--nominal)")
            self._calibration = {"running": True, "source": source, "started": time.time(),
                                 "finished": None, "ok": None, "message": "", "lines": []}
            thread = threading.Thread(target=self._calibrate, name="chipcell-calibration",
                                      daemon=True)
            self._cal_thread = thread
            thread.start()

    def _why_not(self, state: State, what: str) -> str | None:
        if what == "Select" and not self.selectable:
            return ("this session runs one job (chipcell run / demo); recipes are selected "
                    "on a long-running station: chipcell serve")
        if self._calibration.get("running"):
            return f"{what.lower()} refused: a calibration is running"
        if state not in SELECT_STATES:
            return f"{what.lower()} refused in state {state.value}: allowed only in {_NAMES}"
        return None

    # ---- the state machine's hooks -------------------------------------------------------
    def _guard(self, state: State, command: Command) -> str | None:
        if command not in (Command.RESET, Command.START):
            return None
        if self._calibration.get("running"):
            return "a calibration is running"
        if self._runner is None:
            return "no recipe selected: select one first (HMI Job page, SECS PP-SELECT)"
        return None

    def _on_change(self, t: Transition) -> None:
        if not self._start_after_reset or t.target is State.RESETTING:
            return
        self._start_after_reset = False
        if t.target is State.IDLE:
            try:
                self.sm.command(Command.START, "start requested")
            except CommandRefused as exc:
                self.session.say(f"start after reset refused: {exc}")

    # ---- serving (the caller's thread) ---------------------------------------------------
    def run_one(self, job: Job, resume: bool, *, auto_start: bool,
                before_serving: Callable[[], Any] | None = None,
                on_ready: Callable[[], None] | None = None) -> JobResult:
        """Load ``job`` (``resume``: strictly go on with its journaled run; JobStartError
        when it cannot start), call ``before_serving`` (start the services) and
        ``on_ready``, serve the job to its end and return its result."""
        self._load(_Pending(job, "", "run", resume), auto_start=auto_start)
        runner = self._runner
        assert runner is not None
        if before_serving is not None:
            before_serving()
            runner.faults.interlocks = self.session.interlocks
            self._show(runner.ctx)
        if on_ready is not None:
            on_ready()
        return self._serve(runner)

    def serve_forever(self, first: Job | None = None, *, start: bool = False) -> None:
        """Serve until :meth:`close` (or an exception: SIGTERM, Ctrl-C). ``first``: a job to
        load at once (and run, with ``start``)."""
        if first is not None:
            self._load(_Pending(first, "", "serve", None), auto_start=start)
        while not self._closing.is_set():
            self._take_pending()
            runner = self._runner
            if runner is not None and self.sm.state is not State.COMPLETE:
                self._serve(runner)
            else:
                self._serve_idle()

    def close(self) -> None:
        """End :meth:`serve_forever` at its next turn, wait for a calibration, drop the
        guards (idempotent)."""
        self._closing.set()
        with self._lock:
            self._wake.notify_all()
        if self._cal_thread is not None:
            self._cal_thread.join(120.0)
        for remove in self._removers:
            remove()
        self._removers = []

    def _serve(self, runner: JobRunner) -> JobResult:
        result = runner.serve()
        with self._lock:
            self.results.append((runner.ctx.job.job_id, result))
            if self._runner is runner:
                self._runner = None
            self.session.on_trip = lambda trip: self.session.say(trip.message)
        self.session.say(f"job {runner.ctx.job.job_id} {result.status}: {result.message}")
        if self.on_result is not None:
            self.on_result(runner.ctx.job, result)
        return result

    def _replacement(self) -> str | None:
        """Why a job waiting in a wait state ends there: another job, or the station closes."""
        if self._closing.is_set():
            return "the station closes"
        pending = self._pending
        if pending is None:
            return None
        return f"job replaced by {pending.job.job_id} ({pending.source})"

    def _take_pending(self) -> None:
        with self._lock:
            pending = self._pending
            if pending is None:
                return
            runner = self._runner
            if runner is not None:  # loaded but never served (e.g. selected in Complete)
                self._runner = None
                try:
                    runner.ctx.journal.finish_job("stopped", {"reason": "replaced before "
                                                  f"it ran, by {pending.job.job_id}"})
                except JournalError as exc:
                    log.warning("replaced job not closed: %s", exc)
            try:
                self._load(pending, auto_start=False)
            except (JobStartError, JournalError, ValueError) as exc:
                self._load_error = f"{pending.recipe or pending.job.job_id}: {exc}"
                self.session.say(f"job not loaded: {self._load_error}")
            finally:
                self._pending = None
                self._wake.notify_all()

    def _load(self, pending: _Pending, *, auto_start: bool) -> None:
        """Build the runner of ``pending.job``; JobStartError when it cannot start."""
        session, config, job = self.session, self.config, pending.job
        cal = load_job_calibration(config, self.nominal)
        mismatch = None if self.nominal else calibration_mismatch(
            cal, flat_field_ids(session.station))
        if mismatch:
            session.say(f"warning: {mismatch}")
        journal = session.open_journal()
        open_job_journal(config, job, pending.resume, journal)
        ctx = JobContext(
            config=config, job=job, station=session.station, cal=cal, journal=journal,
            sm=self.sm, motion=session.motion,
            settings=cycle_settings(config, job, session.time_scale),
            observer=JournalObserver(journal, list(self.observers)), say=session.say,
            measure_on_nozzle=bool(self.measure_on_nozzle), time_scale=session.time_scale)
        service = functools.partial(_SupervisedService, replacement=self._replacement)
        runner = JobRunner(ctx, auto_start=auto_start,
                           operator_timeout_s=self.operator_timeout_s, service_factory=service)
        runner.faults.interlocks = session.interlocks

        def on_trip(trip: Any) -> None:
            runner.faults.record(FaultClass.INTERLOCK, trip.message, source={"part": "io"},
                                 action=trip.command.value)

        with self._lock:
            session.on_trip = on_trip
            self._runner, self._recipe = runner, pending.recipe
        journal.record_event("job_loaded", job.job_id, {
            "recipe": pending.recipe, "source": pending.source, "die_count": job.die_count})
        self._show(ctx)

    def _show(self, ctx: JobContext) -> None:
        """Point the API's views (job, calibration, camera views) at ``ctx``'s job."""
        api = self.session.api
        if api is None:
            return
        from controller.api import CameraFeed

        geo, side = self.config.geometry, ctx.job.die.size_mm[0]
        try:
            w, h = geo.bottom_image_size
            bottom_axis: tuple[float, float] | None = ctx.cal.bottom_point((w - 1) / 2.0,
                                                                           (h - 1) / 2.0)
        except (AttributeError, ValueError) as exc:  # a calibration without a bottom camera
            log.info("camera views without the bottom camera's axis: %s", exc)
            bottom_axis = None
        feed = CameraFeed(ctx.cal, (side / geo.top_pixel_mm, side / geo.bottom_pixel_mm),
                          bottom_axis)
        ctx.observer.also.append(feed)
        api.show_job(ctx.job, ctx.cal, feed)

    def _serve_idle(self) -> None:
        """No job is served: the station-level acting states, else wait for a change."""
        state = self.sm.state
        if self._runner is None and state in _IDLE_ACTING:
            routine = {State.STOPPING: self._acting.stop, State.ABORTING: self._acting.abort,
                       State.CLEARING: self._acting.clear}[state]
            try:
                routine()
            except Exception as exc:  # these states finish whatever happens
                self.session.say(f"{state.value}: {type(exc).__name__}: {exc}")
            try:
                self.sm.complete_transition(expected=state)
            except CommandRefused as exc:
                log.info("%s not completed: %s", state.value, exc)
            return
        if self._runner is None and state in STATE_COMPLETE:  # nothing can do this work
            try:
                self.sm.command(Command.ABORT, f"{state.value} with no job loaded")
            except CommandRefused as exc:
                log.info("abort refused: %s", exc)
            return
        if self._pending is None and not self._closing.is_set():
            with contextlib.suppress(TimeoutError):
                self.sm.wait_for([s for s in State if s is not state], 0.05)

    # ---- calibration (its own thread) ----------------------------------------------------
    def _calibrate(self) -> None:
        from controller.calibration import run_calibration
        from controller.calibration_model import save_calibration

        lines: list[str] = self._calibration["lines"]

        def say(line: str) -> None:
            lines.append(line)
            self.session.say(f"calibration: {line}")

        config, station = self.config, self.session.station
        ok, message = False, ""
        try:
            t0 = time.monotonic()
            for name in ("z", "theta", "x", "y"):
                station.axes[name].enable()
                if not station.axes[name].status.homed:
                    station.axes[name].home(cancel=self.session.motion.cancel)
            cal = run_calibration(station, config.geometry, say, station_id=config.station_id,
                                  time_scale=self.session.time_scale)
            save_calibration(cal, config.calibration.path)
            ok = True
            message = (f"calibrated in {time.monotonic() - t0:.1f} s -> "
                       f"{config.calibration.path}")
        except Exception as exc:  # reported to the operator, nothing else to do
            message = f"calibration failed: {type(exc).__name__}: {exc}"
            log.info("%s", message, exc_info=True)
        self.session.say(message)
        with self._lock:
            self._calibration.update(running=False, finished=time.time(), ok=ok,
                                     message=message)
            runner = self._runner
            if ok and self.session.api is not None:
                # shown at once: the reloaded job below shows it again, but only once rebuilt,
                # and a client told "not running, ok" must already see the new file
                self.session.api.show_calibration(cal)
            if ok and runner is not None and self._pending is None:
                # the loaded job again, with the new calibration (going on from its journal)
                self._pending = _Pending(runner.ctx.job, self._recipe, "calibration", True)
            self._wake.notify_all()

