"""A station session: what is set up once and serves job after job.

:class:`StationSession` connects the station (every unreachable part is reported, the state
stays Stopped), puts the flat fields of station.toml's ``[flat_field]`` on its cameras
(:func:`controller.flat_fields.install_flat_fields`; an unusable file refuses the start),
opens the station's one journal (it keys everything by job id, so it holds many jobs), and
on :meth:`StationSession.start_services` attaches the stop listener, the interlocks,
:class:`~controller.station.access.StationAccess`, the control API and HMI, the line
adapters and the progress line. :meth:`StationSession.close` makes the station safe (every
axis quick-stopped, Z to travel height when safe, the vacuum left as it is) before anything
closes. Jobs come and go on it through :class:`controller.job.supervisor.JobSupervisor`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from controller.config import StationConfig
from controller.cycle.motion import Motion
from controller.flat_fields import FlatFieldFileError, install_flat_fields
from controller.job.context import axis_profiles
from controller.job.recipe import Job
from controller.journal import Journal, JournalError
from controller.station.access import StationAccess
from controller.station.interlocks import Interlocks, Trip
from controller.station.motion_stop import MotionStopper, StopRecord
from controller.station.states import StateMachine
from drivers.errors import StationConnectError

if TYPE_CHECKING:
    from controller.api import ControlApi

__all__ = ["NO_DRIVERS", "JobStartError", "StationSession", "connect_station",
           "load_job_calibration", "open_job_journal"]

log = logging.getLogger(__name__)

NO_DRIVERS = ("drivers: station.toml has no [drivers] table (against a running simulator: "
              "chipcell run --ready READY.json)")


class JobStartError(RuntimeError):
    """The job could not start (station unreachable, no calibration, journal mismatch, ...)."""


def connect_station(config: StationConfig, say: Callable[[str], None]) -> Any:
    """Station.connect; on failure report every failed part and raise JobStartError."""
    from drivers.station import Station

    if config.drivers is None:
        raise JobStartError(NO_DRIVERS)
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


def job_status_in(journal: Journal, job_id: str) -> str | None:
    """The journal's status of ``job_id`` (None: not in it), leaving the current job as it
    was."""
    found = journal.find_job(job_id)
    return None if found is None else found.status


def open_job_journal(config: StationConfig, job: Job, resume: bool | None,
                     journal: Journal) -> None:
    """Start (or resume) ``job`` in ``journal``; JobStartError on a mismatch. ``resume``
    None: go on with a stopped or aborted job of the same id, start it otherwise."""
    status = job_status_in(journal, job.job_id)
    where = config.journal_path
    if status == "complete":
        raise JobStartError(f"job {job.job_id!r} is already complete in {where}")
    if resume is None:
        resume = status is not None
    if resume and status is None:
        raise JobStartError(f"--resume: journal {where} has no job {job.job_id!r}")
    if not resume and status is not None:
        raise JobStartError(f"journal {where} already holds job {job.job_id!r} ({status}); "
                            "use --resume")
    try:
        journal.start_job(job.job_id, job.digest, station_id=config.station_id,
                          die_count=job.die_count)
    except JournalError as exc:  # the recipe changed under a half-done job
        raise JobStartError(f"journal: {exc}") from exc
    if resume:
        journal.record_event("resume", data={"at": time.time()})


class StationSession:
    """One connected station with its journal and services; see the module doc.

    ``time_scale`` is the simulator's speed-up (1 on a machine). ``on_trip(trip)`` is set
    by the supervisor: an interlock trip is recorded as the current job's fault."""

    def __init__(self, config: StationConfig, *, machine: StateMachine | None = None,
                 say: Callable[[str], None] | None = None, time_scale: float = 1.0) -> None:
        if config.drivers is None:
            raise JobStartError(NO_DRIVERS)
        self.config = config
        self.say = say or (lambda msg: print(msg, flush=True))
        self.sm = machine or StateMachine()
        self.time_scale = float(time_scale)
        geo = config.geometry
        self.z_travel = max(geo.z_travel, geo.z_safe)
        self.station = connect_station(config, self.say)
        self._closers: list[Callable[[], None]] = [self.station.close]
        try:
            corrected = install_flat_fields(self.station, config)
        except FlatFieldFileError as exc:
            self.station.close()
            raise JobStartError(str(exc)) from exc
        if corrected:
            self.say(f"flat field divided out of camera {', '.join(corrected)}")
        self.motion = Motion(self.station.axes, axis_profiles(config.drivers))
        self.journal: Journal | None = None
        self.interlocks: Interlocks | None = None
        self.access: StationAccess | None = None
        self.api: ControlApi | None = None
        self.on_trip: Callable[[Trip], None] = lambda trip: self.say(trip.message)
        self.line: dict[str, Any] = {}  # line adapters the API reaches ("secs")
        self._closed = False

    def open_journal(self) -> Journal:
        """The station's journal (opened once); JobStartError when it cannot be used."""
        if self.journal is None:
            try:
                self.journal = Journal.open(self.config.journal_path)
            except JournalError as exc:
                raise JobStartError(f"journal: {exc}") from exc
            self._closers.append(self.journal.close)
        return self.journal

    def start_services(self, *, api: bool, progress: bool, jobs: Any = None) -> StationAccess:
        """Stop listener, interlocks, the station service, the API (``api``), the line
        adapters and the progress line (``progress``); ``jobs`` (the supervisor) lets the API
        and SECS/GEM select and start recipes and calibrate. Returns the station service."""
        config, journal = self.config, self.open_journal()
        stopper = MotionStopper(self.sm, self.station.axes, self.motion.cancel,
                                on_stop=lambda rec: _journal_stop(journal, rec))
        self._closers.append(stopper.close)
        interlocks = Interlocks(
            self.sm, self.station.io.status, supply_min_kpa=config.interlocks.supply_min_kpa,
            debounce_s=config.interlocks.debounce_s, on_trip=lambda trip: self.on_trip(trip))
        interlocks.start(config.interlocks.poll_s)
        self._closers.append(interlocks.close)
        self.interlocks = interlocks
        access = StationAccess(self.sm, journal, interlocks)
        self._closers.append(access.close)
        self.access = access
        if api:
            self._start_api(access, jobs)
        from controller.line.adapters import start_adapters

        try:
            self._closers.extend(start_adapters(config, access, self.say, jobs=jobs,
                                                 handles=self.line))
        except (ValueError, RuntimeError) as exc:  # a line adapter that cannot serve
            raise JobStartError(f"line adapters: {exc}") from exc
        if progress:
            from controller.progress import start_progress_thread

            self._closers.append(start_progress_thread(self.sm, journal))
        return access

    def _start_api(self, access: StationAccess, jobs: Any) -> None:
        from controller.api import ControlApi

        api, cyc = self.config.api, self.config.cycle
        server = ControlApi(
            access, host=api.host, port=api.port, token=api.token,
            operator_token=api.operator_token, engineer_token=api.engineer_token,
            recipe_folder=api.recipe_folder, time_scale=self.time_scale,
            place_tolerance=(cyc.place_tolerance_mm, cyc.place_tolerance_deg),
            body_limit=api.body_limit_bytes, read_timeout_s=api.read_timeout_s,
            camera_fps=api.camera_fps, jobs=jobs, line=self.line)
        try:
            server.start()
        except OSError as exc:
            self.say(f"warning: control API not started ({api.host}:{api.port}: "
                     f"{exc}); the station runs without it")
            return
        self._closers.append(server.close)
        self.api = server
        self.say(f"control API on {server.url}")
        self.say(f"HMI on {server.url}/ (open it in a browser)")

    def close(self) -> None:
        """Make the station safe, then close every service and connection (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            for line in self.station.make_safe(z_up_to=self.z_travel):
                log.info("make safe: %s", line)
        finally:
            for close in reversed(self._closers):
                try:
                    close()
                except Exception as exc:  # closing the rest matters more
                    log.warning("closing: %s", exc)

    def __enter__(self) -> StationSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _journal_stop(journal: Journal, record: StopRecord) -> None:
    t = record.transition
    try:
        journal.record_event("motion_stop", t.target.value, {
            "cause": str(t.cause), "reason": t.reason, "seconds": record.seconds,
            "failures": list(record.failures)})
    except JournalError as exc:  # no job loaded: nothing to journal it under
        log.info("motion stop not journaled: %s", exc)
