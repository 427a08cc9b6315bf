"""Run a job on a station: connect, load the calibration, open the journal, serve, make safe.

:func:`run_job` is a station session (:class:`controller.job.session.StationSession`) that
runs one job and ends: it connects the station (every unreachable part is reported; the state
stays Stopped), loads the calibration (refusing a missing / stale / foreign file unless told
``nominal=True``), starts the job in the journal, attaches the stop listener
(:mod:`controller.station.motion_stop`), the interlocks, the control API, the line adapters
and the progress line, and serves the PackML state machine
(:class:`controller.job.runner.JobRunner`). :func:`serve_station` is the long-running
station: the same session, serving job after job (:class:`controller.job.supervisor
.JobSupervisor`) until SIGTERM or Ctrl-C.

On every way out (the job ended, an exception, SIGTERM, Ctrl-C) the station is made safe
before its connections close: every axis quick-stopped, Z raised to travel height when that is
safe, the vacuum left as it is (a held die stays held); see ``drivers.station.Station.make_safe``.

``time_scale`` is the simulator's speed-up (machine time runs that many times faster than
wall time); only a simulator's ready file sets it (``chipcell demo``, ``chipcell run --ready``);
on a real machine it is 1.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from controller.config import StationConfig
from controller.job.recipe import Job
from controller.job.result import JobResult
from controller.job.session import (
    NO_DRIVERS,
    JobStartError,
    StationSession,
    connect_station,
    load_job_calibration,
)
from controller.job.supervisor import JobSupervisor
from controller.station.states import StateMachine

__all__ = ["JobStartError", "connect_station", "load_job_calibration", "run_job",
           "serve_station"]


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
    if config.drivers is None:
        raise JobStartError(NO_DRIVERS)
    session = StationSession(config, machine=machine, say=say, time_scale=time_scale)
    with _exit_on_signals():
        try:
            load_job_calibration(config, nominal)  # refused before anything else starts
            supervisor = JobSupervisor(session, nominal=nominal,
                                       measure_on_nozzle=measure_on_nozzle,
                                       observers=observers,
                                       operator_timeout_s=operator_timeout_s,
                                       selectable=False)
            try:
                return supervisor.run_one(
                    job, resume, auto_start=auto_start,
                    before_serving=lambda: session.start_services(
                        api=api, progress=progress, jobs=supervisor),
                    on_ready=None if on_ready is None else (lambda: on_ready(session.sm)))
            finally:
                supervisor.close()
        finally:
            session.close()


def serve_station(
    config: StationConfig,
    *,
    first: Job | None = None,
    start: bool = False,
    nominal: bool = False,
    time_scale: float = 1.0,
    machine: StateMachine | None = None,
    observers: Sequence[Any] = (),
    api: bool = True,
    progress: bool = True,
    say: Callable[[str], None] | None = None,
    on_ready: Callable[[JobSupervisor], None] | None = None,
    on_result: Callable[[Job, JobResult], None] | None = None,
    operator_timeout_s: float = math.inf,
) -> None:
    """Serve the station of ``config`` job after job until SIGTERM, Ctrl-C or an exception
    (the station made safe on the way out). ``first``: a job loaded at once (run with
    ``start``); others are selected through the API / HMI or SECS/GEM PP-SELECT.
    ``on_ready(supervisor)`` is called once everything serves; ``on_result(job, result)``
    after every job."""
    if config.drivers is None:
        raise JobStartError(NO_DRIVERS)
    session = StationSession(config, machine=machine, say=say, time_scale=time_scale)
    with _exit_on_signals():
        try:
            supervisor = JobSupervisor(session, nominal=nominal, observers=observers,
                                       operator_timeout_s=operator_timeout_s,
                                       on_result=on_result)
            try:
                session.start_services(api=api, progress=progress, jobs=supervisor)
                if on_ready is not None:
                    on_ready(supervisor)
                supervisor.serve_forever(first, start=start)
            finally:
                supervisor.close()
        finally:
            session.close()
