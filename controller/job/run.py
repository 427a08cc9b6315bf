"""Run a job on a station: connect, load the calibration, open the journal, serve, make safe.

:func:`run_job` connects the station (every unreachable part is reported; the state stays
Stopped), loads the calibration (refusing a missing / stale / foreign file unless told
``nominal=True``), opens the journal, attaches the stop listener
(:mod:`controller.station.motion_stop`), the interlocks, the control API and the progress line,
and serves the PackML state machine (:class:`controller.job.runner.JobRunner`).

On every way out (the job ended, an exception, SIGTERM, Ctrl-C) the station is made safe
before its connections close: every axis quick-stopped, Z raised to travel height when that is
safe, the vacuum left as it is (a held die stays held); see ``drivers.station.Station.make_safe``.

``time_scale`` is the simulator's speed-up (machine time runs that many times faster than
wall time); only a simulator's ready file sets it (``chipcell demo``, ``chipcell run --ready``);
on a real machine it is 1.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from controller.config import StationConfig
from controller.cycle.motion import Motion
from controller.job.context import JobContext, axis_profiles, cycle_settings
from controller.job.recipe import Job
from controller.job.result import JobResult
from controller.job.runner import JobRunner
from controller.job.unit_journal import JournalObserver
from controller.journal import Journal, JournalError
from controller.station.access import StationAccess
from controller.station.interlocks import Interlocks
from controller.station.motion_stop import MotionStopper, StopRecord
from controller.station.states import StateMachine
from controller.vocabulary import FaultClass
from drivers.errors import StationConnectError

__all__ = ["JobStartError", "connect_station", "run_job"]

log = logging.getLogger(__name__)


_NO_DRIVERS = ("drivers: station.toml has no [drivers] table (against a running simulator: "
               "chipcell run --ready READY.json)")


class JobStartError(RuntimeError):
    """The job could not start (station unreachable, no calibration, journal mismatch, ...)."""


def connect_station(config: StationConfig, say: Callable[[str], None]) -> Any:
    """Station.connect; on failure report every failed part and raise JobStartError."""
    from drivers.station import Station

    if config.drivers is None:
        raise JobStartError(_NO_DRIVERS)
    try:
        return Station.connect(config.drivers)
    except StationConnectError as exc:
        lines = [f"  {part}: {type(err).__name__}: {err}" for part, err in exc.failures.items()]
        msg = "station not connected; unreachable parts:\n" + "\n".join(lines)
        say(msg)
        raise JobStartError(msg) from exc


def load_job_calibration(config: StationConfig, nominal: bool) -> Any:
    """The station's calibration file, or its nominal placeholder; JobStartError if unusable."""
    from controller.calibration_model import load_calibration, nominal_calibration

    if nominal:
        return nominal_calibration(config.geometry, config.station_id)
    try:
        return load_calibration(config.calibration.path, config.station_id,
                                config.calibration.max_age_s)
    except ValueError as exc:
        raise JobStartError(f"calibration: {exc} (run chipcell calibrate, or pass "
                            "--nominal for an uncalibrated baseline run)") from exc


def open_job_journal(config: StationConfig, job: Job, resume: bool) -> Journal:
    """The journal with ``job`` started (or resumed); JobStartError on a mismatch."""
    journal = Journal.open(config.journal_path)
    try:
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
    except BaseException:
        journal.close()
        raise
    return journal


@contextlib.contextmanager
def _exit_on_signals() -> Iterator[None]:
    """In the main thread: SIGTERM (and SIGHUP) end the run like Ctrl-C, through the
    ``finally`` that makes the station safe."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: Any) -> None:
        raise SystemExit(128 + signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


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
    speak = say or (lambda msg: print(msg, flush=True))
    sm = machine or StateMachine()
    drivers = config.drivers
    if drivers is None:
        raise JobStartError(_NO_DRIVERS)
    station = connect_station(config, speak)
    closers: list[Callable[[], None]] = [station.close]
    settings = cycle_settings(config, job, time_scale)
    with _exit_on_signals():
        try:
            cal = load_job_calibration(config, nominal)
            journal = open_job_journal(config, job, resume)
            closers.append(journal.close)
            want_nozzle = (config.cycle.measure_on_nozzle if measure_on_nozzle is None
                           else measure_on_nozzle)
            ctx = JobContext(
                config=config, job=job, station=station, cal=cal, journal=journal, sm=sm,
                motion=Motion(station.axes, axis_profiles(drivers)), settings=settings,
                observer=JournalObserver(journal, list(observers)), say=speak,
                measure_on_nozzle=bool(want_nozzle), time_scale=time_scale)
            stopper = MotionStopper(sm, station.axes, ctx.motion.cancel,
                                    on_stop=lambda rec: _journal_stop(journal, rec))
            closers.append(stopper.close)
            runner = JobRunner(ctx, auto_start=auto_start,
                               operator_timeout_s=operator_timeout_s)
            interlocks = Interlocks(
                sm, station.io.status, supply_min_kpa=config.interlocks.supply_min_kpa,
                debounce_s=config.interlocks.debounce_s,
                on_trip=lambda trip: runner.faults.record(
                    FaultClass.INTERLOCK, trip.message, source={"part": "io"},
                    action=trip.command.value),
            )
            runner.faults.interlocks = interlocks
            interlocks.start(config.interlocks.poll_s)
            closers.append(interlocks.close)
            access = StationAccess(sm, journal, interlocks)
            closers.append(access.close)
            if api:
                closers.extend(_start_api(config, access, ctx, speak))
            from controller.line.adapters import start_adapters

            try:
                closers.extend(start_adapters(config, access, speak))
            except (ValueError, RuntimeError) as exc:  # a line adapter that cannot serve
                raise JobStartError(f"line adapters: {exc}") from exc
            if progress:
                from controller.progress import start_progress_thread

                closers.append(start_progress_thread(sm, journal))
            if on_ready is not None:
                on_ready(sm)
            return runner.serve()
        finally:
            for line in station.make_safe(z_up_to=settings.z_travel):
                log.info("make safe: %s", line)
            for close in reversed(closers):
                try:
                    close()
                except Exception as exc:  # closing the rest matters more
                    log.warning("closing: %s", exc)


def _journal_stop(journal: Journal, record: StopRecord) -> None:
    t = record.transition
    journal.record_event("motion_stop", t.target.value, {
        "cause": str(t.cause), "reason": t.reason, "seconds": record.seconds,
        "failures": list(record.failures)})


def _start_api(config: StationConfig, access: StationAccess, ctx: JobContext,
               speak: Callable[[str], None]) -> list[Callable[[], None]]:
    """Serve the control API and HMI on ``access``, with camera views fed by the cycle."""
    from controller.api import CameraFeed, ControlApi

    geo, api = config.geometry, config.api
    side = ctx.job.die.size_mm[0]
    try:
        w, h = geo.bottom_image_size
        bottom_axis: tuple[float, float] | None = ctx.cal.bottom_point((w - 1) / 2.0,
                                                                       (h - 1) / 2.0)
    except (AttributeError, ValueError) as exc:  # a calibration without a bottom camera
        log.info("camera views without the bottom camera's axis: %s", exc)
        bottom_axis = None
    feed = CameraFeed(ctx.cal, (side / geo.top_pixel_mm, side / geo.bottom_pixel_mm),
                      bottom_axis)
    server = ControlApi(
        access, host=api.host, port=api.port, token=api.token,
        operator_token=api.operator_token, engineer_token=api.engineer_token,
        job=ctx.job, calibration=ctx.cal, camera=feed, recipe_folder=api.recipe_folder,
        time_scale=ctx.time_scale,
        place_tolerance=(config.cycle.place_tolerance_mm, config.cycle.place_tolerance_deg),
        body_limit=api.body_limit_bytes, read_timeout_s=api.read_timeout_s,
        camera_fps=api.camera_fps)
    try:
        server.start()
    except OSError as exc:
        speak(f"warning: control API not started ({api.host}:{api.port}: "
              f"{exc}); the job runs without it")
        return []
    ctx.observer.also.append(feed)
    speak(f"control API on {server.url}")
    speak(f"HMI on {server.url}/ (open it in a browser)")
    return [server.close]
