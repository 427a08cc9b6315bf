"""What keeps LI-GHT's time independent of the scene and its cost per die falling, checked by
counting (edge extractions, voting passes, alignment passes, voting points, table entries,
how far the coarse pose is off), plus one CPU-time check with a generous bound."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import pytest
from threadpoolctl import threadpool_limits

import vision
from benchmarks import vision_corpus as vc
from benchmarks import vision_scenes as own_die
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import library as lib
from benchmarks.corpus import scenes as cs
from vision import _align, _locator, _pyramid, light_tables


@pytest.fixture(scope="module")
def plain() -> vision.LIGHT:
    return vision.LIGHT.from_template(own_die.template(own_die.die_layers()))


def _spy(monkeypatch: pytest.MonkeyPatch, owner: Any, name: str) -> list[Any]:
    """Record the arguments of every call of ``owner.name`` (the real function still runs)."""
    calls: list[Any] = []
    real: Callable[..., Any] = getattr(owner, name)

    def spy(*args: Any, **kwargs: Any) -> Any:
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, spy)
    return calls


def test_beta_table_spreads_each_entry_one_bin_either_side(plain: vision.LIGHT) -> None:
    # beta_tol 3 deg = one 3 deg bin: an entry goes into its own bin and one on each side
    # (2 pi / 120 divided into 3 deg is 1.0000000000000002: rounded up, that made five)
    per_entry = np.bincount(plain.r_table.order, minlength=len(plain.r_w))
    assert per_entry.max() == 3 and per_entry.min() >= 1
    table = light_tables.BinnedTable.build(np.array([0.3, 2.0]), 120, np.deg2rad(3.0))
    assert len(table.order) == 6


def test_grid_search_extracts_edges_votes_and_aligns_once(
    plain: vision.LIGHT, monkeypatch: pytest.MonkeyPatch
) -> None:
    img, truth = vc.light_frames("own", "grid", DEV_SEEDS[:1])[0]
    extractions = _spy(monkeypatch, _locator.edges, "edge_points")
    votes = _spy(monkeypatch, vision.LIGHT, "_vote")
    alignments = _spy(monkeypatch, _align, "align")
    hits = plain.find(img, max_matches=len(truth) + 1)
    found, false_pos, _, _ = vc._score_hits(truth, hits)
    assert found == len(truth) == 8 and false_pos == 0
    assert len(extractions) == 1 and len(votes) == 1
    # one alignment pass per refined pyramid level (levels 1 and 0), all dies in it
    assert plain.level == 2 and len(alignments) == 2
    assert all(len(call[2]) >= len(truth) for call in alignments)


def test_voting_points_bounded_on_textured_dies(plain: vision.LIGHT) -> None:
    # fine die texture weaker than the die's outline must not vote (contrast floor relative
    # to the template's own edges); without the floor these frames give 1.5-1.8 times the
    # template's points
    tpl = cs.render("second", (220, 220), lib.place(vc.die_design("textured"), 109.5, 109.5, 0.0),
                    own_die.BACKGROUND, cs.Condition(0.8, 0.0), np.random.default_rng(0))
    model = vision.LIGHT.from_template(tpl)
    n_template = len(model.levels[model.level].points)
    for img, truth in vc.light_frames("own", "textured", DEV_SEEDS[:3]):
        top = _pyramid.build(img, model.level)[model.level].astype(np.float32)
        assert len(model._image_edges(top)[0]) <= 1.3 * n_template
        assert vc._score_hits(truth, model.find(img))[0] == 1


def test_coarse_pose_of_an_occluded_die_is_within_a_pixel(
    plain: vision.LIGHT, monkeypatch: pytest.MonkeyPatch
) -> None:
    # eq. (9) refits about the best grid cell when its quadric fit falls back: a single fit
    # left occluded dies 2-3 px off, and level 0 then fell into a false minimum
    starts = _spy(monkeypatch, _locator.poses, "refine_poses")
    worst = 0.0
    for img, truth in vc.light_frames("own", "occluded", DEV_SEEDS[:15]):
        starts.clear()
        hits = plain.find(img)
        assert vc._score_hits(truth, hits)[0] == 1
        first = np.asarray(starts[0][2])[0]
        worst = max(worst, float(np.hypot(first[0] - truth[0][0], first[1] - truth[0][1])))
    assert worst <= 1.0


def _cpu_per_die(model: vision.LIGHT, *suites: list[tuple[np.ndarray, list[Any]]]
                 ) -> list[float]:
    """Per suite of frames, the median over its frames of the least CPU time of three finds
    (ms), divided by the dies. The suites' frames take turns, so that a change in the
    machine's load falls on all of them alike; one OpenCV and one BLAS thread, so that CPU
    time is work (a pool's spinning workers count as CPU too, more of it on a loaded
    machine)."""
    best = [np.full(len(frames), np.inf) for frames in suites]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with threadpool_limits(limits=1):
            for _ in range(3):
                for i in range(max(len(frames) for frames in suites)):
                    for least, frames in zip(best, suites, strict=True):
                        if i < len(frames):
                            img, truth = frames[i]
                            c0 = time.process_time()
                            model.find(img, max_matches=len(truth) + 1)
                            spent = 1e3 * (time.process_time() - c0) / len(truth)
                            least[i] = min(least[i], spent)
    finally:
        cv2.setNumThreads(threads)
    return [float(np.median(least)) for least in best]


def test_cost_per_die_falls_with_eight_dies(plain: vision.LIGHT) -> None:
    rng = np.random.default_rng(5)
    layers = own_die.die_layers()
    cells = [(150.0 + 250 * i, 150.0 + 250 * j) for j in range(3) for i in range(3)]

    def frames(k: int) -> list[tuple[np.ndarray, list[Any]]]:
        out = []
        for _ in range(3):
            pick = rng.permutation(9)[:k]
            poses = [(cells[c][0] + rng.uniform(-4, 4), cells[c][1] + rng.uniform(-4, 4),
                      float(rng.uniform(-180, 180))) for c in pick]
            out.append((own_die.scene((800, 800), poses, layers, rng, noise=2.0), poses))
        return out

    one, eight = frames(1), frames(8)
    plain.find(one[0][0])
    per_eight, per_one = _cpu_per_die(plain, eight, one)
    assert per_eight <= 0.85 * per_one, (per_eight, per_one)
