"""The job report: counts, per-step percentiles, UPH, offsets, and the files it writes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from controller.report import build_report, render_markdown, write_report


def _units() -> list[dict[str, object]]:
    units: list[dict[str, object]] = []
    for i in range(10):
        units.append({
            "die_id": f"W1-R00C{i:02d}", "site_id": f"S1-{i:02d}", "result": "placed",
            "step_times": {"pick": 0.01 * (i + 1), "place": 0.02},
            "motion_times": {"pick": 0.05, "place": 0.1},
            "post_dx_um": float(i - 4.5), "post_dy_um": 1.0, "post_dtheta_deg": 0.01,
        })
    units.append({"die_id": "W1-R01C00", "result": "skipped_bad", "step_times": {}})
    units.append({"die_id": "W1-R01C01", "result": "dropped", "step_times": {"pick": 9.0}})
    return units


def test_counts_percentiles_uph_and_ratio() -> None:
    faults = [{"fault_class": "vacuum_lost", "message": "lost", "die_id": "W1-R01C01",
               "action": "skip_unit"}]
    r = build_report(_units(), faults, elapsed_s=36.0, time_scale=10.0)
    assert r["counts"]["placed"] == 10 and r["counts"]["skipped_bad"] == 1
    assert r["counts"]["dropped"] == 1 and r["counts"]["finished"] == 12
    assert r["yield"]["placed_of_picked"] == pytest.approx(10 / 11)
    # only placed units enter the breakdown: the dropped unit's 9 s pick is not there
    assert r["steps"]["pick"]["p50_s"] == pytest.approx(0.055)
    assert r["steps"]["pick"]["p95_s"] == pytest.approx(0.0955)
    assert r["time"]["uph_wall"] == pytest.approx(1000.0)
    assert r["time"]["uph_machine"] == pytest.approx(100.0)
    # cycle p50 = (0.055 + 0.02) s wall = 0.75 s machine; motion-limited 0.15 s
    assert r["time"]["actual_over_motion_limited"] == pytest.approx(0.75 / 0.15)
    assert r["post_place"]["x_um"]["mean"] == pytest.approx(0.0)
    assert r["post_place"]["y_um"]["three_sigma"] == pytest.approx(0.0)
    assert r["faults"]["by_class"] == {"vacuum_lost": 1}


def test_files_are_written(tmp_path: Path) -> None:
    r = build_report(_units(), [], elapsed_s=10.0, meta={"seed": 3})
    paths = write_report(r, tmp_path / "out")
    assert json.loads(paths["json"].read_text())["counts"]["placed"] == 10
    text = paths["markdown"].read_text()
    assert "| pick | 10 |" in text and "seed: 3" in text
    assert paths["plot"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert render_markdown(r) == text
