"""No good die is written off: ``chipcell demo --seed N --dies 12 --time-scale 10`` (its own
simulator, calibration and job, as a subprocess), every unit of the journal judged against the
simulator's truth file by :func:`benchmarks.seed_sweep.judge_run`:

- a die the truth calls good (not bad, not missing) and still on the wafer never ends as
  ``missing``, nor with any other non-placed result without a fault recorded for it;
- ``missing`` only for dies the truth calls missing, ``skipped_bad`` only for bad ones; every
  placed die on its own site, as the truth has it;
- a run that does not complete exits non-zero and says why on its last line.

Three seeds must complete with 12 placed: 11 (in the default suite; R01C00 is missing: the
map once used four dies of row 0, came out 3.8 deg off with a 394.8 um residual, and wrote 49
good dies off as missing), 20 (the
teach die R00C00 is inked: a model taught from it let R00C00 and R00C05 be placed) and 1 (two
dies missing), the last two in the slow run. The slow sweep runs seeds 1-30,
where a run that cannot complete may instead stop or hold with a reason
(``python -m benchmarks.seed_sweep --seeds 1-30`` prints the same as a table)."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.seed_sweep import SeedRun, judge_run, run_demo

DIES = 12
TIME_SCALE = 10.0
TIMEOUT_S = 300.0  # wall, per demo run (about 25-50 s here)
#: must complete with 12 placed; 11 in the default run, 20 and 1 in the slow one (time budget)
FAST_SEEDS = (11, pytest.param(20, marks=pytest.mark.slow),
              pytest.param(1, marks=pytest.mark.slow))


def _demo(seed: int, tmp_path: Path) -> SeedRun:
    folder = tmp_path / f"seed{seed}"
    code, output = run_demo(seed, folder, DIES, TIME_SCALE, TIMEOUT_S)
    run = judge_run(seed, folder, code, output)
    assert run.problems == [], "\n".join([*run.problems, "--- demo output:", output[-3000:]])
    return run


@pytest.mark.parametrize("seed", FAST_SEEDS)
def test_no_good_die_is_written_off_and_the_job_completes(seed: int, tmp_path: Path) -> None:
    run = _demo(seed, tmp_path)
    assert (run.status, run.exit_code) == ("complete", 0), run.last_line
    assert run.placed == DIES
    assert run.lost == [] and run.missing_truth_agrees
    assert run.map_residual_um is not None and run.reference_residuals_um, run.map_error


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(1, 31))
def test_seed_sweep_loses_no_good_die(seed: int, tmp_path: Path) -> None:
    run = _demo(seed, tmp_path)
    assert run.lost == [] and run.missing_truth_agrees
    if run.status == "complete":
        assert run.exit_code == 0 and run.placed == DIES, run.last_line
    else:  # held, stopped or refused: a non-zero exit code and a last line saying why
        assert run.exit_code != 0 and run.last_line, run.last_line
