"""LI-GHT's score: the fraction of the template's level-0 edge points matched in the image
(``vision.match_score``), on broken, partly contrast-reversed, shifted and unrelated frames.
Development seeds only."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from benchmarks import vision_corpus as vc
from benchmarks import vision_scenes as own_die
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import library as lib
from benchmarks.corpus import scenes as cs
from benchmarks.corpus import texture as tx
from vision import match_score

SHAPE = (400, 400)


@pytest.fixture(scope="module")
def plain() -> vision.LIGHT:
    return vision.LIGHT.from_template(own_die.template(own_die.die_layers()))


def _die(x: float, y: float, a: float, under: list[vc.Layer] | None = None,
         seed: int = 0, noise: float = 2.0) -> np.ndarray:
    layers = (under or []) + lib.place(own_die.die_layers(), x, y, a)
    return cs.render("own", SHAPE, layers, own_die.BACKGROUND, cs.Condition(0.8, noise),
                     np.random.default_rng(seed))


def test_broken_die_is_found_and_scores_its_visible_fraction(plain: vision.LIGHT) -> None:
    # 30-45 % of the die broken off (the corpus "missing" suite). Seeds 12-14 were missed
    # before: the least-median photometric start chose gain 0 (half the edge band is
    # background) and the alignment slid 2-6 px; while the pixels next to rejected ones
    # still counted, some fits stopped 0.05-0.1 px off
    seeds = DEV_SEEDS[10:16]
    for seed, (img, truth) in zip(seeds, vc.light_frames("own", "missing", seeds, SHAPE),
                                  strict=True):
        hits = plain.find(img, min_score=0.5)
        det, fp, pos, ang = vc._score_hits(truth, hits)
        assert det == 1 and fp == 0, seed
        assert pos[0] <= 0.03 and ang[0] <= 0.02, (seed, pos, ang)
        visible = vc.visible_fraction(plain.coverage_model.rel, seed)
        assert 0.54 <= visible <= 0.7
        assert abs(hits[0].score - visible) <= 0.03, (seed, hits[0].score, visible)


def test_contrast_reversed_outline_is_unmatched_not_subtracted(plain: vision.LIGHT) -> None:
    # the die lies partly over a bright surface: there its outline has the opposite gradient.
    # Those points are unmatched (the mean-cosine similarity counted them -1 and scored
    # about 1 - 2 f = 0.63, below a min_score of 0.7)
    rel = plain.coverage_model.rel
    outline = np.maximum(np.abs(rel.real), np.abs(rel.imag)) >= 88.0
    reversed_ = float(np.mean(outline & (rel.real > 25.0)))
    assert 0.15 < reversed_ < 0.25
    for k, (x, y, a) in enumerate([(201.3, 196.8, 31.0), (198.2, 203.5, -127.0)]):
        bright = [(lib.place_shape(lib.rect(200, 400, 125.0, 0.0), x, y, a), 250.0)]
        hits = plain.find(_die(x, y, a, bright, seed=k), min_score=0.7)
        assert len(hits) == 1 and np.hypot(hits[0].x - x, hits[0].y - y) < 0.05
        assert abs(hits[0].score - (1.0 - reversed_)) <= 0.03


def test_score_is_one_at_the_pose_and_falls_off_it(plain: vision.LIGHT) -> None:
    x, y, a = 200.4, 199.7, 17.0
    img = _die(x, y, a)
    cm = plain.coverage_model
    at = match_score.coverage(cm, img, np.array([[x, y, a]]))[0]
    off = match_score.coverage(cm, img, np.array([[x + 2.0, y, a], [x, y, a + 3.0]]))
    assert at >= 0.99
    assert np.all(off < 0.75)  # 2 px, or 3 deg (up to 4.7 px at the corners), is no match
    # score_distance does what it says: 2.5 px tolerates the 2 px shift
    wide = match_score.coverage(cm, img, np.array([[x + 2.0, y, a]]), max_distance=2.5)[0]
    assert wide >= 0.95


def test_polarity(plain: vision.LIGHT) -> None:
    x, y, a = 199.6, 200.2, -64.0
    inverted = (255 - _die(x, y, a).astype(np.int16)).astype(np.uint8)
    cm = plain.coverage_model
    pose = np.array([[x, y, a]])
    assert match_score.coverage(cm, inverted, pose)[0] <= 0.05
    assert match_score.coverage(cm, inverted, pose, ignore_polarity=True)[0] >= 0.99


def test_unrelated_and_empty_frames_score_low(plain: vision.LIGHT) -> None:
    empty = cs.render("own", SHAPE, [], own_die.BACKGROUND, cs.Condition(0.8, 5.0),
                      np.random.default_rng(3))
    assert all(h.score <= 0.1 for h in plain.find(empty, min_score=0.0, max_matches=3))
    for name in ("camera", "moon"):
        photo = np.ascontiguousarray(tx.photo(name)[:SHAPE[0], :SHAPE[1]])
        hits = plain.find(photo, min_score=0.0, max_matches=3)
        assert all(h.score <= 0.15 for h in hits), (name, [h.score for h in hits])


def test_model_points_sit_on_the_template_edges(plain: vision.LIGHT) -> None:
    # the die's left and right outline edges are at x = -90 and +90 about the origin
    rel = plain.coverage_model.rel
    side = (np.abs(np.abs(rel.real) - 90.0) < 1.5) & (np.abs(rel.imag) < 60.0)
    assert np.count_nonzero(side) > 150
    assert float(np.mean(np.abs(np.abs(rel.real[side]) - 90.0))) < 0.1


@pytest.mark.parametrize("bad", [{"score_distance": 0.0}, {"score_distance": 5.0},
                                 {"score_angle": 120.0}, {"score_angle": "wide"}])
def test_bad_score_tolerances_are_refused(bad: dict[str, object]) -> None:
    with pytest.raises(vision.VisionInputError, match=next(iter(bad))):
        vision.LIGHT.from_template(own_die.template(own_die.die_layers()), **bad)
