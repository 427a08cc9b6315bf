"""A short end-to-end run (20 units, 10x) checks issue 7's placement targets against the
sim's truth: <= 5 um at 3 sigma in x and in y, <= 0.05 deg in theta. With 20 units the
sample 3 sigma is uncertain by about +-16 %, so the check allows 30 % on top of each target;
`python -m benchmarks.e2e` does the full measurement over 100+ units."""

from __future__ import annotations

import statistics
from pathlib import Path

from controller.job.run import run_job
from tests.integration.job_support import (
    TIME_SCALE,
    calibration_for,
    check_accounting,
    job_with,
    journal_units,
    station_config,
)
from tests.support.simproc import SimProcess

SEED = 2
UNITS = 20
MARGIN = 1.3
TARGET_UM = 5.0
TARGET_DEG = 0.05


def _wrap180(angle: float) -> float:
    return (angle + 180.0) % 360.0 - 180.0


def _spread(values: list[float]) -> float:
    """|mean| + 3 sigma: the 3-sigma bound of a possibly biased error."""
    return abs(statistics.fmean(values)) + 3.0 * statistics.stdev(values)


def test_twenty_units_meet_the_placement_targets_against_truth(tmp_path: Path) -> None:
    calibration_for(SEED, tmp_path)
    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE, truth=True) as sim:
        config = station_config(tmp_path, sim.ready)
        result = run_job(config, job_with(UNITS), time_scale=float(TIME_SCALE),
                         say=lambda line: None, operator_timeout_s=5.0, api=False,
                         progress=False)
        truth = sim.truth()
    assert result.status == "complete", result.message
    assert check_accounting(journal_units(config.journal_path), truth) == []
    sites = {s["id"]: s for s in truth["sites"]}
    placed = [d for d in truth["dies"] if d["state"] == "placed"]
    assert len(placed) == UNITS
    dx = [(d["x"] - sites[d["site"]]["x"]) * 1e3 for d in placed]
    dy = [(d["y"] - sites[d["site"]]["y"]) * 1e3 for d in placed]
    dtheta = [_wrap180(d["angle"] - sites[d["site"]]["angle"]) for d in placed]
    assert _spread(dx) <= TARGET_UM * MARGIN, f"x: |mean| + 3 sigma = {_spread(dx):.2f} um"
    assert _spread(dy) <= TARGET_UM * MARGIN, f"y: |mean| + 3 sigma = {_spread(dy):.2f} um"
    assert _spread(dtheta) <= TARGET_DEG * MARGIN, (
        f"theta: |mean| + 3 sigma = {_spread(dtheta):.4f} deg")
