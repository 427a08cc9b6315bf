"""The controller's compensations against ``chipcell-sim --profile realistic`` over the real
protocols: a short job showing each one acting, and a two-wafer job killed and resumed across
the wafer change (issue 11).

The machine is calibrated on the realistic profile once per session (its backlash measured).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.calibration_model import load_calibration
from controller.job.recipe import parse_job
from controller.job.run import run_job
from tests.integration.job_support import (
    DEFAULT_JOB,
    calibrate_to,
    check_accounting,
    chipcell_run,
    job_data,
    journal_rows,
    journal_units,
    placement_errors,
    station_config,
    station_data,
    toml_text,
)
from tests.support.simproc import SimProcess

SEED = 3
TIME_SCALE = "8"
_CAL = Path(tempfile.mkdtemp(prefix="c2-cal-real-")) / "calibration.json"


def _sim(*extra: str) -> SimProcess:
    return SimProcess("--profile", "realistic", "--seed", str(SEED), "--time-scale",
                      TIME_SCALE, *extra, truth=True, start_timeout=60.0)


def _calibration(folder: Path, ready: dict[str, Any]) -> Path:
    """A realistic-profile calibration of the seed's machine (made once), copied to folder."""
    if not _CAL.exists():
        _CAL.parent.mkdir(parents=True, exist_ok=True)
        calibrate_to(ready, _CAL)
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(_CAL, folder / "calibration.json")
    return folder / "calibration.json"


@pytest.mark.timeout(600)
def test_a_realistic_job_shows_each_compensation_acting(tmp_path: Path) -> None:
    with _sim() as sim:
        _calibration(tmp_path, sim.ready)
        config = station_config(tmp_path, sim.ready)
        cal = load_calibration(config.calibration.path, config.station_id, None)
        # the realistic drives have 3 um of play in x and y: chipcell calibrate measured it
        play = cal.details["backlash"]
        assert 0.0015 <= play["x"] <= 0.0045 and 0.0015 <= play["y"] <= 0.0045, play
        config = dataclasses.replace(config, compensation=config.compensation.model_copy(
            update={"drift_every_units": 3}))
        job = parse_job(job_data(8), DEFAULT_JOB.parent)
        result = run_job(config, job, time_scale=float(TIME_SCALE), api=False, progress=False,
                         say=lambda line: None)
        truth = sim.truth()
    assert result.status == "complete", result.message
    placed = [u for u in result.units if u["result"] == "placed"]
    assert len(placed) == 8
    # settle-aware motion: the in-position waits beyond the profiles were measured per step
    settles = [v for u in placed for k, v in u["motion_times"].items()
               if k.startswith("settle:move_to")]
    assert settles and max(settles) > 0.0
    # drift checks: journaled, with the shifts measured on the warming machine
    events = journal_rows(config.journal_path, "SELECT data FROM events WHERE "
                          "kind='drift_update'")
    assert len(events) >= 3
    updates = [json.loads(e["data"]) for e in events]
    assert all(u["applied"] for u in updates)
    assert any(abs(v) > 0.0005 for u in updates for v in u["top_mm"])
    # the axes' thermal scale, measured by each check against the calibration's reference: the
    # truth's ppm/K times the IO board's temperature change since the reference. A check
    # scatters by four mark positions over 130 mm and two temperature readings: single checks
    # came out 0.1-2.7 ppm off when the test ran alone and up to 5.3 ppm with three copies
    # running at once, so their median gets 5 ppm and each 10. Against the calibration's own
    # fiducial instead of the reference every check read 9-12 ppm off here.
    reference = cal.details["drift_reference"]
    ppm_per_k = truth["imperfections"]["thermal"]["axis_ppm_per_k"]
    misses = [u["scale_ppm"][0] - ppm_per_k[0] * (u["temperature_c"] - reference["temperature_c"])
              for u in updates]
    assert max(abs(m) for m in misses) <= 10.0, (misses, updates, reference)
    assert abs(float(np.median(misses))) <= 5.0, (misses, updates, reference)
    assert all(u["scale_ppm"][1] == u["scale_ppm"][0] for u in updates)  # "xy": y taken as x
    # local alignment and feedback act on what the cameras see: the placed dies land on the
    # crosses (truth) well inside the verify tolerance, the machine's errors notwithstanding
    errors = placement_errors(truth)
    assert len(errors) == 8
    assert max(e[1] for e in errors) <= 10.0, errors
    assert max(e[2] for e in errors) <= 0.1, errors
    # soft landing: every die came down its last 0.2 mm at 10 mm/s (the truth's place draws
    # keep the peak speed of the last Z move; the whole descent peaks at 100 mm/s)
    draws = truth["imperfections"]["place"]["draws"]
    speeds = [draws[u["die_id"]]["z_speed"] for u in placed]
    assert max(speeds) <= 10.0 + 1e-6, speeds
    # the wafer's coarse offset (the magazine put it ~0.4 mm off) was found at the teach die
    mapped = journal_rows(config.journal_path, "SELECT data FROM events WHERE "
                          "kind='wafer_mapped'")
    coarse = json.loads(mapped[-1]["data"])["coarse_offset_mm"]
    assert max(abs(c) for c in coarse) > 0.05


def _wait_event(journal: Path, proc: subprocess.Popen[bytes], kind: str,
                timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if journal_rows(journal, "SELECT 1 FROM events WHERE kind=?", (kind,)):
            return
        if proc.poll() is not None:
            out = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
            raise AssertionError(f"chipcell run exited ({proc.returncode}) before {kind}:\n"
                                 f"{out[-3000:]}")
        time.sleep(0.01)
    raise AssertionError(f"no {kind} event within {timeout} s")


def _finish(proc: subprocess.Popen[bytes], timeout: float = 400.0) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out.decode(errors="replace")


@pytest.mark.timeout(900)
def test_two_wafer_job_killed_at_the_wafer_change_resumes_on_the_next_wafer(
        tmp_path: Path) -> None:
    sim_toml = tmp_path / "sim.toml"
    sim_toml.write_text("[world.wafer]\nrows = 3\ncols = 3\n\n[world.magazine]\nwafers = 2\n")
    with _sim("--config", str(sim_toml)) as sim:
        _calibration(tmp_path, sim.ready)
        data = station_data(sim.ready)
        data["api"]["port"] = 0
        station = tmp_path / "station.toml"
        station.write_text(toml_text(data))
        job_toml = job_data(10, **{"wafer.rows": 3, "wafer.cols": 3, "wafer.magazine": 2,
                                   "wafer.reference_dies": [[0, 0], [0, 2], [2, 0], [2, 2]]})
        job = tmp_path / "job.toml"
        job.write_text(toml_text(job_toml))
        journal = tmp_path / "journal.sqlite"
        first = chipcell_run(station, job)
        try:
            _wait_event(journal, first, "wafer_request")
            os.kill(first.pid, signal.SIGKILL)
        finally:
            code, out = _finish(first)
        assert code == -signal.SIGKILL, f"first run was not killed ({code}):\n{out[-3000:]}"
        second = chipcell_run(station, job, "--resume")
        code, out = _finish(second)
        assert code == 0, f"resume failed ({code}):\n{out[-4000:]}"
        truth = sim.truth()
    units = journal_units(journal)
    assert check_accounting(units, truth) == [], out[-3000:]
    placed = [u for u in units if u["result"] == "placed"]
    assert len(placed) == 10
    wafers = {u["wafer_id"] for u in placed}
    assert wafers == {"W1", "W2"}, wafers
    assert all(u["die_id"].startswith(f"{u['wafer_id']}-") for u in units)
    loaded = journal_rows(journal, "SELECT ref FROM events WHERE kind='wafer_loaded'")
    assert [r["ref"] for r in loaded] == ["W2"]
    assert not journal_rows(journal, "SELECT * FROM steps WHERE status='begun'")
