"""A full job against ``chipcell-sim`` (subprocess, 10x): placement against the sim's truth,
and every die accounted for the same way in the journal and in the truth file."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.job.run import run_job
from controller.report import build_report
from tests.integration.job_support import (
    TIME_SCALE,
    calibration_for,
    check_accounting,
    job_with,
    journal_units,
    placement_errors,
    station_config,
)
from tests.support.simproc import SimProcess

SEED = 3  # its first rows hold inked dies: the job must skip them


@pytest.mark.slow  # 22 s; test_placement_accuracy runs 20 units in the default run
def test_a_12_die_job_places_every_die_on_its_cross_and_accounts_for_all(tmp_path: Path) -> None:
    calibration_for(SEED, tmp_path)
    job = job_with(12)
    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE, truth=True) as sim:
        config = station_config(tmp_path, sim.ready)
        result = run_job(config, job, time_scale=float(TIME_SCALE), say=lambda line: None,
                         operator_timeout_s=5.0, api=False, progress=False)
        truth = sim.truth()
    assert result.status == "complete", result.message
    units = journal_units(config.journal_path)
    assert sum(u["result"] == "placed" for u in units) == 12
    assert check_accounting(units, truth) == []
    # inked dies: every one the job came to was skipped as bad, and no good die was
    bad = {d["id"] for d in truth["dies"] if d["bad"]}
    reached = {u["die_id"] for u in units}
    assert bad & reached, "seed 3 should put inked dies in the job's way"
    assert {u["die_id"] for u in units if u["result"] == "skipped_bad"} == bad & reached
    errors = placement_errors(truth)
    assert len(errors) == 12
    worst = max(errors, key=lambda e: e[1])
    assert worst[1] <= 20.0, f"{worst[0]} placed {worst[1]:.1f} um from its cross"
    worst_angle = max(errors, key=lambda e: e[2])
    assert worst_angle[2] <= 0.2, f"{worst_angle[0]} off by {worst_angle[2]:.3f} deg"
    # the controller's own post-place measurement agrees with the truth within a few um
    report = build_report(result.units, result.faults, elapsed_s=result.elapsed_s)
    assert report["post_place"]["x_um"]["n"] == 12
    assert report["post_place"]["x_um"]["max_abs"] < 5.0
    assert set(report["steps"]) >= {"move_to_die", "locate_die", "pick", "place", "verify"}


def test_a_job_of_two_strips_indexes_the_substrate(tmp_path: Path) -> None:
    """14 dies: the first strip fills, INDEX brings the second, and the job completes."""
    calibration_for(SEED, tmp_path)
    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE, truth=True) as sim:
        config = station_config(tmp_path, sim.ready)
        result = run_job(config, job_with(14), time_scale=float(TIME_SCALE),
                         say=lambda line: None, operator_timeout_s=5.0, api=False,
                         progress=False)
        truth = sim.truth()
    assert result.status == "complete", result.message
    units = journal_units(config.journal_path)
    assert check_accounting(units, truth) == []
    assert [e["kind"] for e in result.events].count("strip_indexed") == 1
    assert any(str(u["site_id"]).startswith("S2-") for u in units if u["result"] == "placed")


def test_chipcell_demo_runs_a_short_job_and_writes_its_report(tmp_path: Path) -> None:
    """`chipcell demo` end to end: own sim subprocess, calibration, job, report files."""
    import json
    import subprocess
    import sys

    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "controller.cli", "demo", "--dies", "3", "--time-scale", "10",
         "--out", str(out), "--no-progress"],
        cwd=Path(__file__).resolve().parents[2], capture_output=True, timeout=180,
    )
    text = proc.stdout.decode() + proc.stderr.decode()
    assert proc.returncode == 0, text[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert report["counts"]["placed"] == 3
    assert report["truth"]["n"] == 3
    assert report["truth"]["dx_um"]["max_abs"] < 20.0
    assert (out / "post_place.png").read_bytes()[:4] == b"\x89PNG"
    assert "UPH" in (out / "report.md").read_text()
    assert "job complete" in text
