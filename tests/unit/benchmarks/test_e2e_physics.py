"""benchmarks.e2e's physics-limited cycle: profile + per-move in-position time + exposures."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from benchmarks.e2e import (
    EXPOSURE_S,
    BenchmarkConfigError,
    drive_in_position,
    physics_limited,
    unit_to_unit,
)

PROFILE = """
[axes.x]
in_position_time = 0.010
[axes.y]
in_position_time = 0.020
[axes.theta]
in_position_time = 0.005
"""


def test_in_position_times_from_the_profile_table_unset_is_zero() -> None:
    got = drive_in_position("p", PROFILE)
    assert got == {"x": 0.010, "y": 0.020, "z": 0.0, "theta": 0.005}


def test_a_bad_in_position_time_is_refused_naming_the_key() -> None:
    with pytest.raises(BenchmarkConfigError, match=r"axes\.y\.in_position_time"):
        drive_in_position("p", "[axes.y]\nin_position_time = -1\n")


def test_the_packaged_profiles_parse() -> None:
    assert drive_in_position("ideal")["x"] == 0.0
    assert drive_in_position("realistic")["x"] > 0.0


def test_each_move_adds_its_slowest_axis_window_and_frames_their_exposure() -> None:
    ip = drive_in_position("p", PROFILE)
    motion = {"move_to_die": 0.30, "moves:move_to_die:x+y": 2.0,
              "move_to_site": 0.40, "moves:move_to_site:theta+x": 1.0,
              "settle:move_to_die": 0.5, "cpu:move_to_die": 0.2,
              # once per wafer / every N units: not part of the cycle
              "wafer_mapping": 9.0, "moves:wafer_mapping:x+y": 4.0}
    got = physics_limited(motion, {"move_to_die", "locate_die", "verify"}, ip,
                          {"place": 0.05, "verify": 0.01})
    assert got["profile"] == pytest.approx(0.70)
    assert got["window"] == pytest.approx(2 * 0.020 + 0.010)
    assert got["exposure"] == pytest.approx(2 * EXPOSURE_S)
    assert got["dwell"] == pytest.approx(0.01)  # only the steps the unit ran
    assert got["total"] == pytest.approx(0.70 + 0.05 + 2 * EXPOSURE_S + 0.01)


def test_shaped_moves_count_at_the_limits_not_at_what_was_commanded() -> None:
    ip = drive_in_position("p", PROFILE)
    motion = {"move_to_pick": 0.10, "limit:move_to_pick": 0.03, "moves:move_to_pick:x": 1.0,
              "verify": 0.20, "moves:verify:x": 1.0,  # unshaped: no limit key
              "wafer_mapping": 9.0, "limit:wafer_mapping": 1.0}
    got = physics_limited(motion, {"move_to_pick", "verify"}, ip)
    assert got["commanded"] == pytest.approx(0.30)
    assert got["profile"] == pytest.approx(0.23)
    assert got["total"] == pytest.approx(0.23 + 2 * 0.010 + EXPOSURE_S)


def test_a_move_of_an_axis_without_a_time_is_refused() -> None:
    with pytest.raises(BenchmarkConfigError, match="axis w"):
        physics_limited({"moves:pick:w": 1.0}, set(), {"x": 0.0})


def test_unit_to_unit_cycles_only_between_two_placed_units(tmp_path: Path) -> None:
    db = tmp_path / "journal.sqlite"
    conn = sqlite3.connect(db)
    conn.execute("CREATE TABLE units (unit_id INTEGER, die_id TEXT, result TEXT)")
    conn.execute("CREATE TABLE steps (unit_id INTEGER, begun REAL)")
    units = [(1, "A", "placed"), (2, "B", "placed"), (3, "C", "missing"), (4, "D", "placed"),
             (5, "E", "placed")]
    conn.executemany("INSERT INTO units VALUES (?, ?, ?)", units)
    begun = {1: 100.0, 2: 102.5, 3: 105.0, 4: 105.5, 5: 108.1}
    for uid, t in begun.items():
        conn.executemany("INSERT INTO steps VALUES (?, ?)", [(uid, t + 0.4), (uid, t)])
    conn.commit()
    conn.close()
    got = unit_to_unit(db, 10.0)
    # B -> C (missing) and C -> D are not cycles of two placed units; E has no next
    assert got == pytest.approx({"A": 25.0, "D": 26.0})


def test_the_drift_check_summary_keeps_the_largest_scale_by_magnitude() -> None:
    from benchmarks.e2e import _drift_checks

    events = [{"kind": "drift_update", "data": {"reason": "first check", "top_mm": [0.003, 0.004],
                                                "scale_ppm": [4.0, 4.0], "applied": True}},
              {"kind": "drift_update", "data": {"reason": "25 units since the last check",
                                                "top_mm": [0.0, 0.001],
                                                "scale_ppm": [-9.5, -9.5], "applied": True}},
              {"kind": "wafer_loaded", "data": {}}]
    got = _drift_checks(events)
    assert got["n"] == 2 and got["all_applied"]
    assert got["max_top_um"] == pytest.approx(5.0)
    assert got["max_scale_ppm"] == pytest.approx(-9.5)
    off = _drift_checks([{"kind": "drift_update", "data": {"top_mm": [0.001, 0.0],
                                                           "applied": False}}])
    assert off["max_scale_ppm"] is None and not off["all_applied"]
