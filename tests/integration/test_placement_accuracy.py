"""A short end-to-end run (20 units, 10x, sim seed 2) judged against the sim's truth: the
placement error must stay at the level calibrated runs reach, not merely inside issue 7's
targets (<= 5 um at 3 sigma in x and y, <= 0.05 deg in theta), which a run on nominal geometry
also meets.

Measured here (``|mean| + 3 sigma`` over the 20 placed dies, truth file): calibrated x 0.12 um,
y 0.16 um, theta 0.031 deg; nominal (``run_job(..., nominal=True)``, no calibration) x 3.2 um,
y 3.6 um, theta 0.086 deg. The limits, 1.0 um in x and in y and 0.05 deg in theta, leave the
calibrated run a margin of 6x (1.6x in theta, where the sample 3 sigma of 20 units is uncertain
by about +-16 %) and fail the nominal run on every axis. The slow test runs the nominal job and
checks that these limits do catch it. `python -m benchmarks.e2e` does the full measurement over
100+ units."""

from __future__ import annotations

import statistics
from pathlib import Path

import pytest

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
LIMIT_UM = 1.0  # |mean| + 3 sigma in x and in y (calibrated: 0.12 / 0.16 um)
LIMIT_DEG = 0.05  # |mean| + 3 sigma in theta (calibrated: 0.031 deg)


def _wrap180(angle: float) -> float:
    return (angle + 180.0) % 360.0 - 180.0


def _spread(values: list[float]) -> float:
    """|mean| + 3 sigma: the 3-sigma bound of a possibly biased error."""
    return abs(statistics.fmean(values)) + 3.0 * statistics.stdev(values)


def placement_spreads(tmp_path: Path, nominal: bool) -> dict[str, float]:
    """Run the 20-unit job (calibrated, or on nominal geometry); |mean| + 3 sigma of the placed
    dies against their crosses from the truth: {"x": um, "y": um, "theta": deg}."""
    calibration_for(SEED, tmp_path)
    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE, truth=True) as sim:
        config = station_config(tmp_path, sim.ready)
        result = run_job(config, job_with(UNITS), nominal=nominal, time_scale=float(TIME_SCALE),
                         say=lambda line: None, operator_timeout_s=5.0, api=False,
                         progress=False)
        truth = sim.truth()
    assert result.status == "complete", result.message
    assert check_accounting(journal_units(config.journal_path), truth) == []
    sites = {s["id"]: s for s in truth["sites"]}
    placed = [d for d in truth["dies"] if d["state"] == "placed"]
    assert len(placed) == UNITS
    return {
        "x": _spread([(d["x"] - sites[d["site"]]["x"]) * 1e3 for d in placed]),
        "y": _spread([(d["y"] - sites[d["site"]]["y"]) * 1e3 for d in placed]),
        "theta": _spread([_wrap180(d["angle"] - sites[d["site"]]["angle"]) for d in placed]),
    }


def beyond_limits(spreads: dict[str, float]) -> list[str]:
    """The axes whose spread exceeds its limit, each with its figure."""
    limits = {"x": LIMIT_UM, "y": LIMIT_UM, "theta": LIMIT_DEG}
    units = {"x": "um", "y": "um", "theta": "deg"}
    return [f"{axis}: |mean| + 3 sigma = {spreads[axis]:.4g} {units[axis]} > {limits[axis]:g}"
            for axis in ("x", "y", "theta") if spreads[axis] > limits[axis]]


def test_twenty_calibrated_units_place_at_the_calibrated_accuracy(tmp_path: Path) -> None:
    assert beyond_limits(placement_spreads(tmp_path, nominal=False)) == []


@pytest.mark.slow
def test_the_accuracy_limits_fail_a_run_on_nominal_geometry(tmp_path: Path) -> None:
    """The negative check: without calibration the same job is outside the limits in x and
    y (so the calibrated test guards the calibration, not only the targets)."""
    failed = beyond_limits(placement_spreads(tmp_path, nominal=True))
    assert {f.split(":")[0] for f in failed} >= {"x", "y"}, failed
