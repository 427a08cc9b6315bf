"""LI-GHT on corpus frames from the second renderer: clean, occluded, damaged, textured dies,
and the bound on voting edge points that keeps its time independent of the scene."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from benchmarks import vision_corpus as vc
from benchmarks import vision_scenes as own_die
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import library as lib
from benchmarks.corpus import scenes as cs
from vision import _pyramid

SHAPE = (400, 400)


@pytest.fixture(scope="module")
def plain() -> vision.LIGHT:
    return vision.LIGHT.from_template(own_die.template(own_die.die_layers()))


@pytest.mark.parametrize("suite", ["clean", "occluded", "damaged", "textured"])
def test_suite_found_and_accurate(plain: vision.LIGHT, suite: str) -> None:
    model = plain
    if suite == "textured":
        tpl = cs.render("second", (220, 220),
                        lib.place(vc.die_design("textured"), 109.5, 109.5, 0.0),
                        own_die.BACKGROUND, cs.Condition(0.8, 0.0), np.random.default_rng(0))
        model = vision.LIGHT.from_template(tpl)
    frames = vc.light_frames("second", suite, DEV_SEEDS[:2], shape=SHAPE)
    pos, ang = [], []
    for img, truth in frames:
        hits = model.find(img, max_matches=1)
        det, fp, p, a = vc._score_hits(truth, hits)
        assert det == 1 and fp == 0, suite
        pos += p
        ang += a
    assert np.mean(pos) <= 0.01 and np.mean(ang) <= 0.01, (pos, ang)


def test_voting_points_bounded_on_a_textured_background(plain: vision.LIGHT) -> None:
    # low-contrast 8 px blocks all over the frame: weaker than the die's edges, stronger than
    # the noise; they must not vote (contrast floor relative to the template's edges)
    rng = np.random.default_rng(1)
    layers = [(lib.rect(8, 8, i + 5, j + 5), float(40 + rng.choice([-1, 1]) * rng.uniform(12, 22)))
              for i in range(0, 400, 10) for j in range(0, 400, 10) if rng.random() < 0.5]
    layers += lib.place(vc.die_design("plain"), 200.3, 199.6, 33.0)
    img = cs.render("second", SHAPE, layers, own_die.BACKGROUND, cs.Condition(0.8, 0.5), rng)
    top = _pyramid.build(img, plain.level)[plain.level].astype(np.float32)
    voting = len(plain._image_edges(top)[0])
    assert voting <= 1.6 * len(plain.levels[plain.level].points)
    hit = plain.find(img)[0]
    assert np.hypot(hit.x - 200.3, hit.y - 199.6) < 0.01
