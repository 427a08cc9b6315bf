"""benchmarks.placement_split on a hand-made truth file and journal with known parts."""

from __future__ import annotations

import json
import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest

from benchmarks.placement_split import main, split, split_theta


def _row(tmp_path: Path) -> Path:
    row = tmp_path / "realistic"
    row.mkdir()
    # two units; site S1 truly at (10, 20), S2 at (14, 20); slips (+4, +3) um and (+4, +3) um
    sites = [
        {"id": "S3", "x": 18.0, "y": 20.0, "die_pose": {"x": 18.0, "y": 20.0}},
        {"id": "S1", "x": 10.0, "y": 20.0, "die_pose": {"x": 10.0 + 0.0015, "y": 20.0 - 0.001}},
        {"id": "S2", "x": 14.0, "y": 20.0, "die_pose": {"x": 14.0 - 0.0005, "y": 20.0}},
    ]
    draws = {"D1": {"dx": 0.004, "dy": 0.003}, "D2": {"dx": 0.004, "dy": 0.003},
             "D4": {"dx": 0.0, "dy": 0.0}}
    (row / "truth.json").write_text(json.dumps(
        {"sites": sites, "imperfections": {"place": {"draws": draws}}}))
    with closing(sqlite3.connect(row / "journal.sqlite")) as db:
        db.execute("CREATE TABLE units (unit_id INTEGER, die_id TEXT, site_id TEXT, "
                   "target_x_mm REAL, target_y_mm REAL, post_dx_mm REAL, post_dy_mm REAL, "
                   "result TEXT, finished REAL)")
        db.execute("CREATE TABLE events (event_id INTEGER, kind TEXT, time REAL, data TEXT)")
        # unit 1: no correction yet, target 1 um off in x; verify reads +1.6 / -1.0 um
        db.execute("INSERT INTO units VALUES (1, 'D1', 'S1', 10.001, 20.0, 0.0016, -0.001, "
                   "'placed', 1.0)")
        # unit 2: corrected by -(1.6, -1.0) um (alpha irrelevant: the first estimate is the
        # first offset), target = site + 2 um of site error + that correction
        db.execute("INSERT INTO units VALUES (2, 'D2', 'S2', 14.0 + 0.002 - 0.0016, "
                   "20.0 + 0.001, -0.0005, 0.0, 'placed', 2.0)")
        db.execute("INSERT INTO units VALUES (3, 'D3', 'S3', 0, 0, 0, 0, 'skipped_bad', 2.5)")
        # after unit 2 a drift update moves every landing +1 um in x (top +1.2, bottom +0.2)
        update = {"applied": True, "top_mm": [0.0012, 0.0], "previous_top_mm": [0.0, 0.0],
                  "bottom_mm": [0.0002, 0.0], "previous_bottom_mm": [0.0, 0.0]}
        db.execute("INSERT INTO events VALUES (1, 'drift_update', 2.7, ?)",
                   (json.dumps(update),))
        # unit 4 (D4 at S3): its correction is the estimate (1.6, -1.0), moved +1 in x, then
        # unit 2's raw (-0.5 + 1.6, 0 - 1.0) = (1.1, -1.0) taken in at weight 1/2
        db.execute("INSERT INTO units VALUES (4, 'D4', 'S3', 18.0, 20.0, 0.0, 0.0, 'placed', "
                   "3.0)")
        db.commit()
    return row


def test_the_parts_of_two_units(tmp_path: Path) -> None:
    parts = split(_row(tmp_path), 0.2)
    moved = np.array([1.6 + 1.0, -1.0])
    estimate = moved + 0.5 * (np.array([1.1, -1.0]) - moved)  # the 2nd offset: weight 1/2
    assert parts["correction"][2] == pytest.approx(-estimate)
    parts = {k: v[:2] for k, v in parts.items()}
    assert parts["total"] == pytest.approx(np.array([[1.5, -1.0], [-0.5, 0.0]]), abs=1e-9)
    assert parts["slip"] == pytest.approx(np.array([[4.0, 3.0], [4.0, 3.0]]), abs=1e-9)
    assert parts["correction"] == pytest.approx(np.array([[0.0, 0.0], [-1.6, 1.0]]), abs=1e-9)
    assert parts["site"] == pytest.approx(np.array([[1.0, 0.0], [2.0, 0.0]]), abs=1e-9)
    # landed - slip - target
    assert parts["before release"] == pytest.approx(np.array([[1.5 - 4.0 - 1.0, -1.0 - 3.0],
                                                      [-0.5 - 4.0 - 0.4, 0.0 - 3.0 - 1.0]]))
    assert parts["verify − truth"] == pytest.approx(np.array([[0.1, 0.0], [0.0, 0.0]]), abs=1e-9)
    # the parts add up to the total
    total = parts["site"] + parts["correction"] + parts["before release"] + parts["slip"]
    assert total == pytest.approx(parts["total"])


def test_a_folder_without_a_run_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                           ) -> None:
    assert main([str(tmp_path)]) == 2
    assert "no truth.json" in capsys.readouterr().err


def test_the_theta_parts_come_from_the_journal_as_commanded(tmp_path: Path) -> None:
    row = tmp_path / "realistic"
    row.mkdir()
    # site S1 truly at 0.30 deg, located at 0.31; the die measured 0.50 deg on the nozzle; the
    # feedback added -0.02: commanded = 0.31 - 0.02 - 0.50 = -0.21. It landed at 0.295 with a
    # slip of +0.004 drawn, so before release it was at 0.291: 0.001 past commanded + measured
    sites = [{"id": "S1", "x": 0.0, "y": 0.0, "angle": 0.30,
              "die_pose": {"x": 0.0, "y": 0.0, "angle": 0.295}}]
    draws = {"D1": {"dx": 0.0, "dy": 0.0, "dtheta": 0.004}}
    (row / "truth.json").write_text(json.dumps(
        {"sites": sites, "imperfections": {"place": {"draws": draws}}}))
    with closing(sqlite3.connect(row / "journal.sqlite")) as db:
        db.execute("CREATE TABLE units (unit_id INTEGER, die_id TEXT, site_id TEXT, "
                   "target_theta_deg REAL, nozzle_dtheta_deg REAL, post_dtheta_deg REAL, "
                   "result TEXT)")
        db.execute("CREATE TABLE steps (step_id INTEGER, unit_id INTEGER, step TEXT, "
                   "status TEXT, data TEXT)")
        db.execute("INSERT INTO units VALUES (1, 'D1', 'S1', 0.31, 0.50, -0.012, 'placed')")
        for step_id, status in ((1, "failed"), (2, "done")):  # a retried place
            db.execute("INSERT INTO steps VALUES (?, 1, 'place', ?, ?)",
                       (step_id, status, json.dumps({"place_target": [1.0, 2.0, -0.21]})))
        db.commit()
    parts = {k: float(v[0]) for k, v in split_theta(row).items()}
    assert parts["site"] == pytest.approx(0.01)
    assert parts["correction"] == pytest.approx(-0.02)
    assert parts["nozzle and theta"] == pytest.approx(0.001)
    assert parts["slip"] == pytest.approx(0.004)
    assert parts["total"] == pytest.approx(-0.005)
    assert parts["verify − truth"] == pytest.approx(-0.007)
    assert sum(parts[k] for k in ("site", "correction", "nozzle and theta", "slip")) == \
        pytest.approx(parts["total"])
