"""The die template's bias against the dies' outlines (``DieModel.add_bias_samples``).

LI-GHT's angle is relative to the template, whose zero is one teach die's outline angle; the
bias against the outlines of more dies takes that one reading's error off. One outline angle
is 3-6 mdeg sigma on the realistic simulator, so the wafer mapping's 3-4 reference dies left
the bias a few mdeg off (seed 33: every die read 5.5-6.4 mdeg low, and the post-place verify
with it); the cycle adds each located die's outline, up to ``max_bias_samples``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from controller.die_vision import DieModel, DieSighting
from sim.raster import coverage

SIDE_PX = 120.0


def _square(angle_deg: float, centre: tuple[float, float],
            shape: tuple[int, int] = (240, 240)) -> np.ndarray:
    h = SIDE_PX / 2.0
    a = math.radians(angle_deg)
    turn = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]]) @ turn.T + np.asarray(centre)
    img = (50.0 + 150.0 * coverage(shape, corners)).astype(np.float32)
    return np.clip(np.round(cv2.GaussianBlur(img, (0, 0), 1.0)), 0, 255).astype(np.uint8)


def _model() -> DieModel:
    return DieModel.teach(_square(0.0, (119.5, 119.5)), SIDE_PX)


def test_the_bias_is_the_mean_over_every_die_sampled() -> None:
    model = _model()
    rng = np.random.default_rng(3)
    true_bias = 0.006  # deg: what the teach die's outline left in the template
    samples = []
    for _ in range(40):
        angle = float(rng.uniform(-1.5, 1.5))
        outline = angle + float(rng.normal(0.0, 0.005))  # one outline: 5 mdeg sigma
        seen = DieSighting(100.0, 100.0, angle + true_bias, 0.9, False)
        samples.append((seen, (100.0, 100.0, outline)))
    model.add_bias_samples(samples[:3])  # what the wafer mapping's reference dies give
    three = model.bias[2]
    for sample in samples[3:]:  # then the cycle, one located die at a time
        model.add_bias_samples([sample])
    assert not model.wants_bias_samples()
    assert model.bias_sample_count == model.max_bias_samples
    expected = np.mean([s.angle - o[2] for s, o in samples[:model.max_bias_samples]])
    assert model.bias[2] == pytest.approx(expected, abs=1e-12)
    assert abs(model.bias[2] - true_bias) < 0.0025, (three, model.bias[2])


def test_the_raw_pose_is_used_so_a_biased_sighting_adds_no_offset_twice() -> None:
    model = _model()
    model.bias = (0.0, 0.0, 0.004)
    seen = DieSighting(100.0, 100.0, 0.5 - 0.004, 0.9, False, raw=(100.0, 100.0, 0.5))
    model.add_bias_samples([(seen, (100.0, 100.0, 0.49))])
    assert abs(model.bias[2] - 0.01) < 1e-12


def test_refine_bias_measures_the_outline_in_the_frame() -> None:
    model = _model()
    image = _square(0.8, (121.3, 118.6))
    seen = DieSighting(121.3, 118.6, 0.8, 0.9, False, raw=(121.3, 118.6, 0.8 + 0.01))
    model.refine_bias(image, seen)
    assert abs(model.bias[2] - 0.01) < 0.002
    blank = np.full((240, 240), 50, np.uint8)  # no outline there: nothing changes
    before = model.bias
    model.refine_bias(blank, seen)
    assert model.bias == before and model.bias_sample_count == 1


def test_each_located_die_is_offered_to_the_template_bias_during_the_next_move() -> None:
    from controller.cycle import Cycle
    from tests.unit.controller.cycle_fakes import (
        FakeDieModel,
        make_context,
        standard_world,
        unit_for,
    )

    class Sampling(FakeDieModel):
        max_bias_samples = 4

        def __init__(self, world: object) -> None:
            super().__init__(world)  # type: ignore[arg-type]
            self.offered: list[tuple[tuple[int, ...], DieSighting]] = []
            self._bias_samples = []

        def refine_bias(self, image: np.ndarray, seen: DieSighting) -> None:
            self.offered.append((image.shape, seen))

    world = standard_world()
    cx = make_context(world)
    model = Sampling(world)
    cx.die_model = model
    die, site = world.dies["W1-R00C00"].pose, world.crosses["S1-00"]
    unit = unit_for("W1-R00C00", "S1-00", (die.x, die.y), (site.x, site.y))
    cycle = Cycle(cx)
    cycle.run_unit(unit)
    cycle.finish()
    assert len(model.offered) == 1
    shape, seen = model.offered[0]
    assert len(shape) == 2 and seen.score > 0
    # a model that has its samples is not offered more
    model.max_bias_samples = 0
    unit2 = unit_for("W1-R00C02", "S1-01", (world.dies["W1-R00C02"].pose.x,
                                             world.dies["W1-R00C02"].pose.y),
                     (world.crosses["S1-01"].x, world.crosses["S1-01"].y))
    cycle.run_unit(unit2)
    cycle.finish()
    assert len(model.offered) == 1
