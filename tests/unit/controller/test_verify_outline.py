"""The post-place verify reads the placed die's angle by LI-GHT less the template's zero as
the placed dies' outlines show it.

LI-GHT's angle is relative to the die template, whose zero is one teach die's outline angle
corrected by the wafer mapping's 3-4 reference dies; one outline's angle is 3-6 mdeg sigma on
the realistic simulator, so LI-GHT read every die a few mdeg off, a different amount per run
(seed 33: 5.5-10 mdeg low), and the verify fed that into every place. The outline carries no
template but scatters twice as much as LI-GHT die to die; the median of (LI-GHT - outline)
over the placed dies gives the zero without that scatter.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from controller.cycle import Cycle
from controller.die_vision import DieModel, DieSighting
from sim.raster import coverage
from tests.unit.controller.cycle_fakes import FakeDieModel, make_context, standard_world, unit_for

SIDE_PX = 120.0


def _square(angle_deg: float, centre: tuple[float, float],
            shape: tuple[int, int] = (240, 240)) -> np.ndarray:
    h = SIDE_PX / 2.0
    a = math.radians(angle_deg)
    turn = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]]) @ turn.T + np.asarray(centre)
    img = (50.0 + 150.0 * coverage(shape, corners)).astype(np.float32)
    return np.clip(np.round(cv2.GaussianBlur(img, (0, 0), 1.0)), 0, 255).astype(np.uint8)


def test_outline_angle_reads_the_die_and_falls_back_where_there_is_none() -> None:
    model = DieModel.teach(_square(0.0, (119.5, 119.5)), SIDE_PX)
    image = _square(0.8, (121.3, 118.6))
    off = DieSighting(121.3, 118.6, 0.8 + 0.01, 0.9, False)  # LI-GHT 10 mdeg off
    assert abs(model.outline_angle(image, off) - 0.8) < 0.002
    # folded next to LI-GHT's reading: the square repeats every 90 deg
    turned = DieSighting(121.3, 118.6, 90.81, 0.9, False)
    assert abs(model.outline_angle(image, turned) - 90.8) < 0.002
    blank = np.full((240, 240), 50, np.uint8)
    assert model.outline_angle(blank, off) == off.angle


def test_placed_angle_takes_out_the_template_zero_and_keeps_lights_precision() -> None:
    rng = np.random.default_rng(5)
    model = DieModel.teach(_square(0.0, (119.5, 119.5)), SIDE_PX)
    zero = 0.008  # the template's zero: LI-GHT reads every die 8 mdeg high
    placed, outline, truth = [], [], []
    for k in range(40):
        if k == 20:  # a new wafer's mapping moves the bias LI-GHT's angles are given with
            model.bias = (0.0, 0.0, 0.003)
        angle = float(rng.uniform(-0.5, 0.5))
        image = _square(angle, (121.3, 118.6))
        noisy = np.clip(image + rng.normal(0.0, 6.0, image.shape), 0, 255).astype(np.uint8)
        light = angle + zero + float(rng.normal(0.0, 0.001)) - model.bias[2]
        seen = DieSighting(121.3, 118.6, light, 0.9, False)
        outline.append(model.outline_angle(noisy, seen))
        placed.append(model.placed_angle(noisy, seen))
        truth.append(angle)
    assert placed[0] == outline[0]  # the first die: its outline
    err_placed = np.array(placed[10:]) - np.array(truth[10:])
    err_outline = np.array(outline[10:]) - np.array(truth[10:])
    assert abs(err_placed.mean()) < 0.002  # LI-GHT's own reading is 8 mdeg off
    assert err_placed.std() < 0.7 * err_outline.std()


def test_the_verify_takes_the_placed_angle() -> None:
    class PlacedOff(FakeDieModel):
        def placed_angle(self, image: np.ndarray, seen: DieSighting) -> float:
            return seen.angle + 0.02

    results = []
    for model_class in (FakeDieModel, PlacedOff):
        world = standard_world()
        cx = make_context(world)
        cx.die_model = model_class(world)
        die, site = world.dies["W1-R00C00"].pose, world.crosses["S1-00"]
        unit = unit_for("W1-R00C00", "S1-00", (die.x, die.y), (site.x, site.y))
        cycle = Cycle(cx)
        cycle.run_unit(unit)
        cycle.finish()
        assert unit.post_place is not None
        results.append(unit.post_place[2])
    assert abs((results[1] - results[0]) - 0.02) < 1e-9
