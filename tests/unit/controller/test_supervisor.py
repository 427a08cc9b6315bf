"""The job supervisor's state rules (controller/job/supervisor.py), on a real state machine and
journal with no station behind them (nothing here moves: every case is refused, or served by
the station-level routines of a session whose axes are recorded):

- Reset and Start are refused (guard) while no job is loaded, naming why;
- select and calibrate are refused outside Stopped / Idle / Complete / Aborted, and select on
  a session that runs one job; start without a loaded job, or in Aborted, is refused;
- a recipe whose job id the journal holds complete is refused at select, with the reason;
- with no job loaded, Abort and Clear are served (every axis quick-stopped, then alarms
  reset) and the state reaches Aborted and Stopped.
"""

from __future__ import annotations

import threading
import types
from pathlib import Path
from typing import Any

import pytest

from controller.config import StationConfig, load_default_station_config
from controller.cycle.motion import Motion
from controller.job.recipe import load_default_job
from controller.job.session import JobStartError, open_job_journal
from controller.job.supervisor import JobRefused, JobSupervisor, _Pending
from controller.journal import Journal
from controller.station.states import State, StateMachine


class Axis:
    def __init__(self, name: str, calls: list[str]) -> None:
        self.name = name
        self.calls = calls

    def quick_stop(self) -> None:
        self.calls.append(f"quick_stop {self.name}")

    def reset_alarm(self) -> None:
        self.calls.append(f"reset_alarm {self.name}")


class Session:
    """What the supervisor uses of a StationSession, without a station."""

    def __init__(self, config: StationConfig, machine: StateMachine) -> None:
        self.config = config
        self.sm = machine
        self.calls: list[str] = []
        self.station = types.SimpleNamespace(
            axes={n: Axis(n, self.calls) for n in ("x", "y", "z", "theta")})
        self.motion = Motion(self.station.axes, {})
        self.z_travel = 10.0
        self.time_scale = 1.0
        self.said: list[str] = []
        self.api = None
        self.interlocks = None
        self.journal: Journal | None = None
        self.on_trip: Any = None

    def say(self, line: str) -> None:
        self.said.append(line)

    def open_journal(self) -> Journal:
        if self.journal is None:
            self.journal = Journal.open(self.config.journal_path)
        return self.journal


@pytest.fixture()
def parts(tmp_path: Path) -> Any:
    machine = StateMachine()
    session = Session(load_default_station_config(tmp_path), machine)
    supervisor = JobSupervisor(session, nominal=True)  # type: ignore[arg-type]
    yield machine, session, supervisor
    supervisor.close()
    if session.journal is not None:
        session.journal.close()


def test_reset_and_start_need_a_loaded_job(parts: Any) -> None:
    machine, _session, supervisor = parts
    with pytest.raises(ValueError, match="Reset refused in state Stopped: no recipe selected"):
        machine.command("Reset")
    with pytest.raises(JobRefused, match="no recipe selected"):
        supervisor.start("api")
    assert machine.state is State.STOPPED
    assert supervisor.describe()["loaded"] is None


def test_select_and_calibrate_only_in_the_select_states(parts: Any) -> None:
    machine, _session, supervisor = parts
    job = load_default_job(2)
    assert supervisor.describe()["can_select"]
    machine._state = State.EXECUTE  # as if a job ran (no station here to run one)
    with pytest.raises(JobRefused, match="select refused in state Execute: allowed only in "
                                         "Stopped, Idle, Complete, Aborted"):
        supervisor.select(job, "a.toml", "api")
    with pytest.raises(JobRefused, match="calibrate refused in state Execute"):
        supervisor.calibrate("api")
    info = supervisor.describe()
    assert not info["can_select"] and "Execute" in info["why_not"]
    machine._state = State.ABORTED
    with pytest.raises(JobRefused, match="no recipe selected"):
        supervisor.start("api")


def test_a_job_id_the_journal_holds_complete_is_refused(parts: Any) -> None:
    _machine, session, supervisor = parts
    job = load_default_job(2)
    journal = session.open_journal()
    open_job_journal(session.config, job, None, journal)
    journal.finish_job("complete")
    with pytest.raises(JobRefused, match="already complete in the journal"):
        supervisor.select(job, "demo.toml", "secs PP-SELECT demo")
    with pytest.raises(JobStartError, match="already complete"):
        open_job_journal(session.config, job, None, journal)


def test_a_session_that_runs_one_job_refuses_other_recipes(tmp_path: Path) -> None:
    machine = StateMachine()
    session = Session(load_default_station_config(tmp_path), machine)
    supervisor = JobSupervisor(session, nominal=True, selectable=False)  # type: ignore[arg-type]
    try:
        with pytest.raises(JobRefused, match="this session runs one job"):
            supervisor.select(load_default_job(2), "a.toml", "api")
        supervisor._load(_Pending(load_default_job(3), "", "run", None), auto_start=False)
        assert supervisor.select(load_default_job(3), "demo.toml", "secs") == "demo-24"
        with pytest.raises(JobRefused, match="this session runs one job"):
            supervisor.select(load_default_job(2), "a.toml", "api")  # another die count
    finally:
        supervisor.close()


def test_with_no_job_abort_and_clear_are_served(parts: Any) -> None:
    machine, session, supervisor = parts
    thread = threading.Thread(target=supervisor.serve_forever, name="supervisor")
    thread.start()
    try:
        machine.command("Abort", "test")
        assert machine.wait_for(State.ABORTED, 5.0) is State.ABORTED
        machine.command("Clear", "test")
        assert machine.wait_for(State.STOPPED, 5.0) is State.STOPPED
    finally:
        supervisor.close()
        thread.join(5.0)
    assert not thread.is_alive()
    assert sorted(session.calls) == sorted(
        [f"quick_stop {n}" for n in ("x", "y", "z", "theta")]
        + [f"reset_alarm {n}" for n in ("x", "y", "z", "theta")])
