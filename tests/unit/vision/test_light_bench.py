"""Smoke test of the benchmark script (python -m benchmarks.vision_locators), without Guil."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import vision_locators as bench


@pytest.mark.slow
def test_bench_writes_table_json_and_fig7(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bench"
    assert bench.main(["--frames", "1", "--guil-frames", "0", "--fig7-frames", "1",
                       "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "LIGHT" in text and "GHT" in text and "Fig. 7" in text
    result = json.loads((out / "bench.json").read_text())
    rows = {(r["method"], r["scenario"]): r for r in result["rows"]}
    light = rows[("LIGHT", "near-clean s=1 b=0.8")]
    assert light["detection_rate"] == 1.0 and light["false_positives"] == 0
    assert light["pos_max_px"] < 0.05
    fig = json.loads((out / "fig7.json").read_text())
    assert len(fig["LIGHT_ms"]) == len(fig["GHT_ms"]) == len(fig["range_deg"])
    assert (out / "fig7.png").stat().st_size > 1000


def test_scoring_counts_detections_and_false_positives() -> None:
    row = bench.Row(method="m", scenario="s", frames=1)
    truth = [(100.0, 100.0, 10.0), (300.0, 100.0, -20.0)]
    hits = [(100.2, 99.9, 10.5), (500.0, 500.0, 0.0), (300.0, 100.0, 40.0)]
    bench._score_frame(row, truth, hits)
    assert row.dies == 2 and row.detected == 1 and row.false_positives == 2
    assert row.pos_err[0] == pytest.approx(0.2236, abs=1e-3)
    assert row.ang_err[0] == pytest.approx(0.5)
