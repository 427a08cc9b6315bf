"""locate_cross and CrossModel on the corpus's marks at noise sigma 5 (both renderers).

Plus marks thin (3 px) and thick (10 px), bright and dark, with and without a frame, among
pad edges and text-like clutter; a damaged arm; shapes that are not a cross. Dev seeds only.
"""

from __future__ import annotations

import numpy as np
import pytest

import vision
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import library as lib
from benchmarks.corpus import scenes as cs

COND = cs.Condition(blur=1.0, noise=5.0)
PLUS = [lib.mark("plus", b, s, f) for b in (True, False) for s in (3.0, 10.0)
        for f in (False, True)]


def _angle_err(a: float, b: float) -> float:
    return abs((a - b + 45.0) % 90.0 - 45.0)


@pytest.mark.parametrize("renderer", cs.RENDERERS)
def test_every_plus_design_found_accurately(renderer: cs.Renderer) -> None:
    pos, ang = [], []
    for k, design in enumerate(PLUS):
        for sc in cs.mark_scenes(renderer, design, DEV_SEEDS[k:k + 1], COND):
            m = vision.locate_cross(sc.image)
            assert m is not None, design.name
            pos.append(float(np.hypot(m.x - sc.truth["x"], m.y - sc.truth["y"])))
            ang.append(_angle_err(m.angle, sc.truth["angle"]))
    assert np.mean(pos) <= 0.02 and max(pos) <= 0.04, pos
    assert np.mean(ang) <= 0.02 and max(ang) <= 0.05, ang


def _damaged(seed: int) -> tuple[np.ndarray, float, float]:
    d = lib.mark("plus", True, 10.0, True)
    rng = np.random.default_rng(seed)
    x, y, a = 150 + rng.uniform(-5, 5), 150 + rng.uniform(-5, 5), float(rng.uniform(-40, 40))
    layers = lib.place(d.layers, x, y, a)
    layers.append((lib.place_shape(lib.rect(9, 14, 24, 0), x, y, a), d.background))  # a gap
    return cs.render("second", (300, 300), layers, d.background, COND, rng), x, y


def test_cross_with_a_damaged_arm_is_found() -> None:
    for seed in DEV_SEEDS[:3]:
        img, x, y = _damaged(seed)
        m = vision.locate_cross(img)
        assert m is not None
        assert np.hypot(m.x - x, m.y - y) < 0.03


def test_shapes_that_are_not_a_cross_give_none() -> None:
    rng = np.random.default_rng(5)
    for layers in ([(lib.rect(70, 10, 100, 100), 200.0)],  # a lone bar
                   [(lib.rect(36, 10, 118, 100), 200.0), (lib.rect(10, 36, 100, 118), 200.0)],
                   [(lib.rect(60, 60, 100, 100), 200.0)]):  # an L, a square
        img = cs.render("second", (200, 200), layers, 40.0, COND, rng)
        assert vision.locate_cross(img) is None
    assert vision.locate_cross(np.full((100, 100), 90, np.uint8)) is None


def test_polarity_option_and_taught_model() -> None:
    bright = cs.mark_scenes("second", lib.mark("plus", True, 10.0, False), DEV_SEEDS[:1],
                            COND)[0]
    dark = cs.mark_scenes("second", lib.mark("plus", False, 10.0, False), DEV_SEEDS[1:2],
                          COND)[0]
    assert vision.locate_cross(bright.image, polarity="dark") is None
    assert vision.locate_cross(bright.image, polarity="bright") is not None
    model = vision.CrossModel.from_template(dark.image)
    assert model.polarity == "dark"
    assert model.find(bright.image) is None
    m = model.find(dark.image)
    assert m is not None and np.hypot(m.x - dark.truth["x"], m.y - dark.truth["y"]) < 0.03
    thin = cs.mark_scenes("second", lib.mark("plus", False, 3.0, False), DEV_SEEDS[2:3], COND)
    assert model.find(thin[0].image) is None  # a 3 px stroke is not the taught 10 px one
    with pytest.raises(vision.VisionInputError, match="polarity"):
        vision.locate_cross(bright.image, polarity="white")  # type: ignore[arg-type]
    with pytest.raises(vision.VisionInputError, match="no cross"):
        vision.CrossModel.from_template(np.full((80, 80), 50, np.uint8))
