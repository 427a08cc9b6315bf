"""Recipe (job.toml): the packaged default, geometry helpers, and errors naming the key."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest

from controller.job.recipe import (
    RecipeError,
    default_job_path,
    load_default_job,
    load_job,
    parse_job,
)


def default_data() -> dict[str, Any]:
    return tomllib.loads(default_job_path().read_text("utf-8"))


def test_default_job_matches_the_machine() -> None:
    job = load_default_job()
    assert job.job_id == "demo-24" and job.die_count == 24
    w, s = job.wafer, job.substrate
    assert (w.rows, w.cols, w.pitch_mm) == (8, 8, 1.2)
    assert w.position(0, 0) == (60.0, 140.0)
    assert w.position(3, 7) == pytest.approx((60.0 + 7 * 1.2, 140.0 - 3 * 1.2))
    assert w.die_id(3, 7) == "W1-R03C07"
    assert s.sites_per_strip == 12 and s.site_total == 24
    sites = s.sites(1)
    assert sites[5].site_id == "S1-05" and (sites[5].row, sites[5].col) == (0, 5)
    assert (sites[6].x_mm, sites[6].y_mm) == pytest.approx((200.0, 116.0))
    assert s.strip_numbers() == [1, 2]
    assert job.die.size_mm == (0.9, 0.9) and job.die.teach == (0, 0)
    assert len(job.digest) == 64


def test_pick_order_serpentine_covers_every_die_once() -> None:
    order = load_default_job().wafer.pick_order()
    assert len(order) == 64 and len(set(order)) == 64
    assert order[7] == (0, 7) and order[8] == (1, 7)


def test_more_dies_adds_strips_and_the_digest_changes() -> None:
    job = load_default_job(30)
    assert job.substrate.strips == 3 and job.die_count == 30
    assert job.digest != load_default_job().digest
    assert load_default_job().digest == load_default_job().digest


def test_load_job_from_file_with_template(tmp_path: Path) -> None:
    text = (
        default_job_path()
        .read_text("utf-8")
        .replace("teach = { row = 0, col = 0 }", 'template = "die.png"')
    )
    path = tmp_path / "job.toml"
    path.write_text(text)
    job = load_job(path)
    assert job.die.template == tmp_path / "die.png" and job.die.teach is None
    assert job.source == path


def _set(data: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, last = dotted.split(".")
    node = data
    for p in parents:
        node = node[p]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value


_DELETE = object()


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("job.id", _DELETE, "job.id: missing"),
        ("job.die_count", _DELETE, "job.die_count: missing"),
        ("job.die_count", 0, "job.die_count: must be >= 1"),
        ("job.die_count", 25, "job.die_count: 25 dies need more sites"),
        ("job.die_count", "24", "job.die_count: must be an integer"),
        ("job.colour", "red", "job.colour: unknown key"),
        ("wafer.rows", 0, "wafer.rows: must be >= 1"),
        ("wafer.rows", _DELETE, "wafer.rows: missing"),
        ("wafer.pitch_mm", -1.2, "wafer.pitch_mm: must be > 0"),
        ("wafer.origin_mm", [60.0], "wafer.origin_mm: must be a pair"),
        ("wafer.origin_mm", [60.0, "x"], "wafer.origin_mm[1]: must be a number"),
        ("wafer.row_direction", "down", "wafer.row_direction: must be one of"),
        ("wafer.col_direction", "+y", "wafer.col_direction: must be perpendicular"),
        (
            "wafer.reference_dies",
            [[0, 0], [9, 0]],
            "wafer.reference_dies[1]: die [9, 0] is outside",
        ),
        ("wafer.reference_dies", [[0, 0]], "wafer.reference_dies: need at least 2"),
        ("wafer.bad", [[1]], "wafer.bad[0]: must be [row, col]"),
        ("wafer.order", "random", "wafer.order: must be one of rows, serpentine"),
        ("substrate.cols", 0, "substrate.cols: must be >= 1"),
        ("substrate.strips", 0, "substrate.strips: must be >= 1"),
        ("substrate", _DELETE, "substrate: missing"),
        ("die.size_mm", [0.9, 0.0], "die.size_mm[1]: must be in (0, 50]"),
        ("die.size_mm", [1.5, 1.5], "die.size_mm: die (1.5 mm) must be smaller"),
        ("die.teach", {"row": 8, "col": 0}, "die.teach.row: must be <= 7"),
        ("die.teach", {"row": 0}, "die.teach.col: missing"),
        ("die.template", "die.png", "die.template: give either"),
    ],
)
def test_bad_key_is_named(key: str, value: Any, message: str) -> None:
    data = copy.deepcopy(default_data())
    _set(data, key, value)
    with pytest.raises(RecipeError) as info:
        parse_job(data, Path("."))
    assert str(info.value).startswith(message), str(info.value)


def test_die_count_beyond_pickable_dies() -> None:
    data = default_data()
    data["wafer"]["bad"] = [[r, c] for r in range(8) for c in range(8) if r < 6]
    data["wafer"]["reference_dies"] = [[6, 0], [7, 7]]
    with pytest.raises(RecipeError, match=r"job\.die_count: 24 exceeds the 16 dies"):
        parse_job(data, Path("."))


def test_unreadable_and_invalid_files(tmp_path: Path) -> None:
    with pytest.raises(RecipeError, match="no such file"):
        load_job(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[job\nid = 1")
    with pytest.raises(RecipeError, match="not valid TOML"):
        load_job(bad)
