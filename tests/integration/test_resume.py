"""Crash and resume: ``chipcell run`` is killed with SIGKILL at different points of the cycle
(a die on the nozzle among them); ``chipcell run --resume`` then completes the job, with no
site placed twice and every die accounted for the same way in the journal and the truth."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.integration.job_support import (
    TIME_SCALE,
    check_accounting,
    chipcell_run,
    journal_rows,
    journal_units,
    placement_errors,
    write_run_files,
)
from tests.support.simproc import SimProcess

SEED = 1
DIES = 3
#: (step, unit number in the job, delay s): where the controller is killed: ``delay`` wall
#: seconds after the journal has that step begun (at 10x, 0.03 s is 0.3 s of machine time:
#: the pick or release under way)
POINTS = [
    ("move_to_die", 2, 0.0), ("locate_die", 2, 0.0), ("move_to_pick", 2, 0.0),
    ("pick", 2, 0.0), ("pick", 2, 0.03), ("move_to_site", 2, 0.0), ("locate_site", 2, 0.01),
    ("move_to_place", 2, 0.0), ("place", 2, 0.04), ("verify", 2, 0.0),
]
#: in the default run: the die held on the nozzle mid-pick, carried to the site, and the
#: release under way; the rest in the slow run (time budget)
DEFAULT = {("pick", 0.03), ("move_to_site", 0.0), ("place", 0.04)}


def _wait_for_step(journal: Path, proc: subprocess.Popen[bytes], step: str, nth: int,
                   timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rows = journal_rows(journal, "SELECT DISTINCT unit_id FROM steps WHERE step=? "
                                     "AND unit_id IS NOT NULL", (step,))
        if len(rows) >= nth:
            return
        if proc.poll() is not None:
            raise AssertionError(f"chipcell run exited ({proc.returncode}) before {step} #{nth}")
        time.sleep(0.002)
    raise AssertionError(f"step {step} #{nth} not reached within {timeout} s")


def _finish(proc: subprocess.Popen[bytes], timeout: float = 60.0) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out.decode(errors="replace")


def kill_and_resume(tmp_path: Path, step: str, nth: int, delay: float) -> None:
    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE, truth=True) as sim:
        station, job = write_run_files(tmp_path, sim.ready, DIES, SEED)
        journal = tmp_path / "journal.sqlite"
        first = chipcell_run(station, job)
        try:
            _wait_for_step(journal, first, step, nth)
            time.sleep(delay)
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
    assert sum(u["result"] == "placed" for u in units) == DIES
    assert not journal_rows(journal, "SELECT * FROM steps WHERE status='begun'")
    errors = placement_errors(truth)
    assert len(errors) == DIES and max(e[1] for e in errors) <= 20.0, errors


@pytest.mark.timeout(240)
@pytest.mark.parametrize(
    ("step", "nth", "delay"),
    [pytest.param(s, n, d, marks=() if (s, d) in DEFAULT else pytest.mark.slow,
                  id=f"{s}-{n}-{int(d * 1000)}ms")
     for s, n, d in POINTS],
)
def test_killed_controller_resumes_without_double_placement(tmp_path: Path, step: str,
                                                              nth: int, delay: float) -> None:
    kill_and_resume(tmp_path, step, nth, delay)


def test_resume_without_a_journal_is_refused_with_no_motion(tmp_path: Path) -> None:
    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE) as sim:
        station, job = write_run_files(tmp_path, sim.ready, DIES, SEED)
        before = sim.control({"cmd": "status"})["axes"]
        code, out = _finish(chipcell_run(station, job, "--resume"), timeout=60)
        after = sim.control({"cmd": "status"})["axes"]
    assert code != 0 and "resume" in out and "no job" in out, out[-2000:]
    assert {a: v["drive_position"] for a, v in before.items()} == \
        {a: v["drive_position"] for a, v in after.items()}


#: seeds of the random kill moments (fixed, written down: never tuned on)
RANDOM_KILL_SEEDS = (101, 202)
THREE_STRIPS = 25  # dies: more than two strips of 12 sites


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("rng_seed", RANDOM_KILL_SEEDS)
def test_random_kills_over_a_three_strip_job(tmp_path: Path, rng_seed: int) -> None:
    """SIGKILL at random moments (4 kills, 0.5..6 s after each start) over a job that indexes
    two strips; every resume goes on, and at the end every die is accounted for once in the
    journal and the truth (no site placed twice), and nothing is left begun."""
    import random

    rng = random.Random(rng_seed)
    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE, truth=True) as sim:
        station, job = write_run_files(tmp_path, sim.ready, THREE_STRIPS, SEED)
        journal = tmp_path / "journal.sqlite"
        kills = 0
        for attempt in range(4):
            proc = chipcell_run(station, job, *(["--resume"] if attempt else []))
            time.sleep(rng.uniform(0.5, 6.0))
            if proc.poll() is not None:
                code, out = _finish(proc)
                break
            os.kill(proc.pid, signal.SIGKILL)
            code, out = _finish(proc)
            assert code == -signal.SIGKILL, out[-3000:]
            kills += 1
        else:
            code, out = _finish(chipcell_run(station, job, "--resume"), timeout=300)
        assert code == 0, f"after {kills} kills the job did not complete ({code}):\n{out[-4000:]}"
        truth = sim.truth()
    units = journal_units(journal)
    assert check_accounting(units, truth) == [], out[-3000:]
    assert sum(u["result"] == "placed" for u in units) == THREE_STRIPS
    assert not journal_rows(journal, "SELECT * FROM steps WHERE status='begun'")
    assert truth["strip"]["current"] >= 3, truth["strip"]
