"""A shortened ``python -m benchmarks.e2e --long``: realistic, three wafers, supply waits.

The real run (500 units, 4 wafers, a 900 s supply wait every 50 units) takes 40-60 min of wall
time; this one keeps its shape: a job across three magazine wafers with two supply waits
(operator Hold, then Unhold, through the state machine) during which the machine's thermal
drift goes on, and checks that the drift check acted after them, that the covered machine time
includes the waits, and that the physics-limited cycle is counted from the configured drives.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import e2e

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1500)]


def test_a_short_long_run_crosses_wafers_waits_for_supply_and_checks_drift(
        tmp_path: Path) -> None:
    # 4 x 4 dies per wafer (the benchmark sizes them to the job's share): 40 good dies need 3
    code = e2e.main(["--profiles", "realistic", "--units", "40", "--wafers", "3",
                     "--idle-every", "15", "--idle-s", "450", "--time-scale", "10",
                     "--start-drift-mm", "0.03", "--acknowledge", "5",
                     "--fault", "communication=retry 5 then hold", "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "e2e.json").read_text())
    assert code == 0, summary["failed_runs"]
    run = summary["runs"][0]
    assert run["status"] == "complete" and run["placed"] == 40
    assert len(run["wafers_used"]) == 3
    waits = run["supply_waits"]
    assert waits["waits"] == 2 and waits["errors"] == []  # after 15 and 30 units
    assert waits["waited_machine_s"] >= 2 * 450 * 0.95
    # the covered machine time holds the waits on top of the Execute phase
    assert run["covered_machine_h"] * 3600 > waits["waited_machine_s"] + 40 * 2.0
    # 300 machine s between drift checks (station.toml): each wait makes one due by time
    assert run["drift_checks"]["reasons"].get("time", 0) >= 2
    assert run["drift_checks"]["all_applied"]
    tp = run["throughput"]
    assert tp["in_position_time_s"]["x"] == pytest.approx(0.010)
    parts = tp["physics_limited_parts_p50_s"]
    assert parts["profile"] > 1.0 and parts["window"] > 0.05  # >= 5 moves of 10 ms
    assert tp["cycle_p50_machine_s"] > tp["physics_limited_p50_s"]
