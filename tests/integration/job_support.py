"""Helpers for the job integration tests: a calibration per sim seed (made once per test
session, then reused), a station config for a running sim, jobs in-process (also with faults
injected at chosen steps) or as a ``chipcell run`` subprocess, and checks of the journal
against the sim's truth file."""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import json
import math
import os
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from controller.calibration import CalibrationPlan, run_calibration
from controller.calibration_model import StationCalibration, save_calibration
from controller.config import StationConfig, parse_station_config, read_toml
from controller.demo.ready import sim_drivers, sim_mapping, sim_time_scale
from controller.job.recipe import Job, parse_job
from drivers.station import Station
from tests.support import waits
from tests.support.simproc import SimProcess

if TYPE_CHECKING:
    from controller.demo.fault_profiles import Trigger
    from controller.job.result import JobResult
    from controller.station.states import State

REPO = Path(__file__).resolve().parents[2]
DEFAULT_STATION = REPO / "controller" / "defaults" / "station.toml"
DEFAULT_JOB = REPO / "controller" / "defaults" / "job.toml"
TIME_SCALE = "10"

_CAL_DIR = Path(tempfile.mkdtemp(prefix="c2-cal-"))
atexit.register(shutil.rmtree, _CAL_DIR, True)


def station_data(ready: Mapping[str, Any] | None) -> dict[str, Any]:
    """The packaged station.toml as data, with [drivers] for the sim of ``ready``."""
    data = read_toml(DEFAULT_STATION)
    if ready is not None:
        data["drivers"] = sim_mapping(ready)
    return data


def station_config(folder: Path, ready: Mapping[str, Any]) -> StationConfig:
    """Station config for a running sim; calibration and journal files under ``folder``."""
    config = parse_station_config(station_data(None), folder)
    return dataclasses.replace(config, drivers=sim_drivers(ready))


def job_with(dies: int, **changes: Any) -> Job:
    """The packaged job with ``dies`` dies (and strips to hold them) and other changes
    ({"section.key": value})."""
    data = job_data(dies, **changes)
    return parse_job(data, DEFAULT_JOB.parent)


def job_data(dies: int, **changes: Any) -> dict[str, Any]:
    data = read_toml(DEFAULT_JOB)
    data["job"]["die_count"] = dies
    sub = data["substrate"]
    sub["strips"] = max(1, math.ceil(dies / (sub["rows"] * sub["cols"])))
    for dotted, value in changes.items():
        section, key = dotted.split(".")
        data[section][key] = value
    return data


def calibrate(ready: Mapping[str, Any], folder: Path,
              plan: CalibrationPlan | None = None) -> StationCalibration:
    """Home and calibrate the simulator of ``ready`` (station.toml in ``folder``)."""
    config = station_config(folder, ready)
    assert config.drivers is not None
    station = Station.connect(config.drivers)
    try:
        for name in ("z", "theta", "x", "y"):
            station.axes[name].enable()
            station.axes[name].home()
        return run_calibration(station, config.geometry, lambda line: None, plan=plan,
                               station_id=config.station_id,
                               time_scale=sim_time_scale(dict(ready)))
    finally:
        station.close()


def calibrate_to(ready: Mapping[str, Any], path: Path) -> None:
    """Home and calibrate the simulator of ``ready`` and save the calibration at ``path``."""
    save_calibration(calibrate(ready, path.parent), path)


def calibration_for(seed: int, folder: Path) -> Path:
    """Copy a calibration for sim seed ``seed`` (made once per session) into ``folder``."""
    cached = _CAL_DIR / f"seed{seed}.json"
    if not cached.exists():
        with SimProcess("--seed", str(seed), "--time-scale", TIME_SCALE) as sim:
            calibrate_to(sim.ready, cached)
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / "calibration.json"
    shutil.copy(cached, target)
    return target


def toml_text(data: Mapping[str, Any]) -> str:
    """A small TOML writer for nested tables of str/int/float/bool/lists (enough here)."""
    lines: list[str] = []

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, Mapping):
            return "{" + ", ".join(f"{json.dumps(k)} = {value(x)}" for k, x in v.items()) + "}"
        raise TypeError(f"cannot write {type(v).__name__} as TOML")

    def table(prefix: str, d: Mapping[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, Mapping)}
        tables = {k: v for k, v in d.items() if isinstance(v, Mapping)}
        if prefix:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{json.dumps(k)} = {value(v)}")
        for k, v in tables.items():
            table(f"{prefix}.{json.dumps(k)}" if prefix else json.dumps(k), v)

    table("", data)
    return "\n".join(lines) + "\n"


def write_run_files(folder: Path, ready: Mapping[str, Any], dies: int, seed: int
                    ) -> tuple[Path, Path]:
    """station.toml (with [drivers] for the sim) and job.toml for ``chipcell run``."""
    folder.mkdir(parents=True, exist_ok=True)
    calibration_for(seed, folder)
    station = folder / "station.toml"
    data = station_data(ready)
    data["api"]["port"] = 0  # ephemeral: tests may run side by side
    station.write_text(toml_text(data))
    job = folder / "job.toml"
    job.write_text(toml_text(job_data(dies)))
    return station, job


def chipcell_run(station: Path, job: Path, *extra: str) -> subprocess.Popen[bytes]:
    """Start ``chipcell run`` (as ``python -m controller.cli``) in a subprocess."""
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return subprocess.Popen(
        [sys.executable, "-m", "controller.cli", "run", "--config", str(station),
         "--job", str(job), *extra],
        cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        env=env,
    )


def journal_rows(path: Path, sql: str, args: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
    """Read the journal (read-only) while another process may be writing it."""
    if not path.exists():
        return []
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5.0)
    conn.row_factory = sqlite3.Row
    try:
        return list(conn.execute(sql, args))
    except sqlite3.OperationalError:
        return []
    finally:
        conn.close()


_TRUTH_STATE = {"placed": "placed", "dropped": "dropped"}


def check_accounting(units: Sequence[Mapping[str, Any]], truth: Mapping[str, Any]) -> list[str]:
    """Every die the same in journal and truth; every placed die on its own site.

    Returns a list of problems (empty when all is well).
    """
    problems: list[str] = []
    dies = {d["id"]: d for d in truth["dies"]}
    seen: set[str] = set()
    sites_used: dict[str, str] = {}
    for u in units:
        die = dies.get(u["die_id"])
        if die is None:
            problems.append(f"{u['die_id']}: in the journal, not in the truth")
            continue
        seen.add(u["die_id"])
        want = _TRUTH_STATE.get(str(u["result"]), "on_wafer")
        if u["result"] == "pending":
            problems.append(f"{u['die_id']}: still pending in the journal")
        if die["state"] != want:
            problems.append(f"{u['die_id']}: journal {u['result']}, truth {die['state']}")
        if u["result"] == "placed":
            if die.get("site") != u.get("site_id"):
                problems.append(f"{u['die_id']}: journal site {u.get('site_id')}, truth site "
                                f"{die.get('site')}")
            site = str(u.get("site_id"))
            if site in sites_used:
                problems.append(f"site {site} placed twice ({sites_used[site]}, {u['die_id']})")
            sites_used[site] = u["die_id"]
    for die_id, die in dies.items():
        if die["state"] != "on_wafer" and die_id not in seen:
            problems.append(f"{die_id}: {die['state']} in the truth, not in the journal")
        if die["state"] == "placed" and not die.get("site"):
            problems.append(f"{die_id}: placed off any free site (a site used twice?)")
    return problems


def placement_errors(truth: Mapping[str, Any]) -> list[tuple[str, float, float]]:
    """(die id, position error um, angle error deg) of every placed die against its site."""
    sites = {s["id"]: s for s in truth["sites"]}
    out = []
    for die in truth["dies"]:
        if die["state"] != "placed" or not die.get("site"):
            continue
        site = sites[die["site"]]
        err = math.hypot(die["x"] - site["x"], die["y"] - site["y"]) * 1000.0
        da = (die["angle"] - site["angle"] + 45.0) % 90.0 - 45.0
        out.append((die["id"], err, abs(da)))
    return out


def journal_units(path: Path) -> list[dict[str, Any]]:
    return [dict(r) for r in journal_rows(path, "SELECT * FROM units ORDER BY unit_id")]


@dataclasses.dataclass(frozen=True)
class FaultRun:
    """A job run with faults injected: its result, the journal's units, the sim's truth, the
    PackML states it went through, and what the injector fired (step, n, die)."""

    result: JobResult
    units: list[dict[str, Any]]
    truth: dict[str, Any]
    states: list[State]
    fired: list[tuple[Any, ...]]


def run_with_faults(folder: Path, triggers: Sequence[Trigger], dies: int = 4,
                    seed: int = 1) -> FaultRun:
    """Run a ``dies``-die job on a fresh sim (``seed``, 10x) with ``triggers`` fired through
    the sim's control endpoint; asserts the injector raised nothing and fired, and that the
    journal and the truth agree on every die (:func:`check_accounting`)."""
    from controller.demo.fault_profiles import FaultInjector, SimControl
    from controller.job.run import run_job
    from controller.station.states import StateMachine, Transition

    calibration_for(seed, folder)
    machine = StateMachine()
    states: list[State] = []

    def remember(t: Transition) -> None:
        states.append(t.target)

    machine.on_change(remember)
    with SimProcess("--seed", str(seed), "--time-scale", TIME_SCALE, truth=True) as sim:
        ep = sim.ready["control"]
        control = SimControl(ep["host"], int(ep["port"]))
        injector = FaultInjector(list(triggers), control.send, machine)
        try:
            config = station_config(folder, sim.ready)
            result = run_job(config, job_with(dies), time_scale=float(TIME_SCALE),
                             machine=machine, observers=[injector], say=lambda line: None,
                             operator_timeout_s=10.0, api=False, progress=False)
        finally:
            injector.close()
            control.close()
        truth = sim.truth()
    assert injector.errors == []
    assert injector.fired, "the fault was never injected"
    units = journal_units(config.journal_path)
    problems = check_accounting(units, truth)
    assert problems == [], "\n".join(problems + [str(f) for f in result.faults])
    return FaultRun(result, units, truth, states, list(injector.fired))


@contextlib.contextmanager
def served_station(config: StationConfig, say: list[str], **options: Any) -> Iterator[Any]:
    """``serve_station(config, **options)`` on a thread at :data:`TIME_SCALE`, printing into
    ``say``; yields its supervisor once it serves (60 s). On exit the station is aborted and
    closed and the thread joined (60 s); what the thread raised is raised here."""
    from controller.job.run import serve_station

    ready: dict[str, Any] = {}
    failed: list[BaseException] = []

    def serve() -> None:
        try:
            serve_station(config, time_scale=float(TIME_SCALE), progress=False,
                          say=say.append, on_ready=lambda sup: ready.update(sup=sup), **options)
        except BaseException as exc:  # raised in the test's thread below
            failed.append(exc)

    thread = threading.Thread(target=serve, name="station")
    thread.start()
    try:
        waits.until("the station serves", lambda: ready or failed, timeout=60, said=say)
        if failed:
            raise failed[0]
        yield ready["sup"]
    finally:
        if "sup" in ready:
            with contextlib.suppress(ValueError):
                ready["sup"].sm.command("Abort", "test over")
            ready["sup"].close()
        thread.join(60)
    assert not thread.is_alive(), "the station did not end"
    if failed:
        raise failed[0]
