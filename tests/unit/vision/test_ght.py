"""Conventional GHT baseline: same API as LIGHT, tested on small images."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

import vision
from tests.unit.vision import light_scenes as ls

LAYERS = ls.die_layers(60.0)  # a 60 px die: the 3-D accumulator stays small


@pytest.fixture(scope="module")
def model() -> vision.GHT:
    return vision.GHT.from_template(ls.template(LAYERS, canvas=76))


def _scene(x: float, y: float, a: float, seed: int = 0) -> np.ndarray:
    return ls.scene((150, 150), [(x, y, a)], LAYERS, blur=0.8, noise=1.0,
                    rng=np.random.default_rng(seed))


@pytest.mark.parametrize("angle", [-150.0, -20.0, 0.0, 77.0, 179.0])
def test_finds_pose_over_the_full_circle(model: vision.GHT, angle: float) -> None:
    x, y = 74.3, 76.8
    hits = model.find(_scene(x, y, angle))
    assert len(hits) == 1
    assert np.hypot(hits[0].x - x, hits[0].y - y) < 0.05
    assert ls.angle_error(hits[0].angle, angle) < 0.1
    assert 0.8 < hits[0].score <= 1.0


def test_accumulator_is_three_dimensional_over_the_angle_range(model: vision.GHT) -> None:
    assert len(model.angles(None)) == 360
    assert len(model.angles((10.0, 30.0))) == 21  # 10..30 in 1 degree steps
    hit = model.find(_scene(75.0, 75.0, 25.0), angle_range=(10.0, 40.0))[0]
    assert ls.angle_error(hit.angle, 25.0) < 0.1
    assert model.find(_scene(75.0, 75.0, 25.0), angle_range=(45.0, 75.0)) == []


def test_agrees_with_light(model: vision.GHT) -> None:
    img = _scene(73.6, 77.1, -61.0)
    light = vision.LIGHT.from_template(ls.template(LAYERS, canvas=76))
    g, li = model.find(img)[0], light.find(img)[0]
    assert np.hypot(g.x - li.x, g.y - li.y) < 0.02
    assert ls.angle_error(g.angle, li.angle) < 0.02


def test_pickles(model: vision.GHT) -> None:
    img = _scene(75.5, 74.2, 140.0)
    assert pickle.loads(pickle.dumps(model)).find(img) == model.find(img)


def test_blank_frame_and_bad_input(model: vision.GHT) -> None:
    assert model.find(np.zeros((150, 150), np.uint8)) == []
    with pytest.raises(vision.VisionInputError):
        model.find(np.zeros((150, 150, 3), np.uint8))
    with pytest.raises(vision.VisionInputError):
        model.find(np.zeros((50, 50), np.uint8))
    with pytest.raises(vision.VisionInputError):
        vision.GHT.from_template(np.full((40, 40), 7, np.uint8))
    with pytest.raises(vision.VisionInputError):
        vision.GHT.from_template(ls.template(LAYERS, canvas=76), angle_step=0.0)
