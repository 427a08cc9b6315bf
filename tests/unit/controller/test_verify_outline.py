"""The post-place verify reads the placed die's angle by its outline, not by LI-GHT.

LI-GHT's angle is relative to the die template, whose zero is one teach die's outline angle
corrected by the wafer mapping's 3-4 reference dies; one outline's angle is 3-6 mdeg sigma on
the realistic simulator, so LI-GHT read every die a few mdeg off, a different amount per run
(seed 33: 5.5-10 mdeg low), and the verify fed that into every place. The outline carries no
template.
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


def test_the_verify_takes_the_outline_angle() -> None:
    class OutlineOff(FakeDieModel):
        def outline_angle(self, image: np.ndarray, seen: DieSighting) -> float:
            return seen.angle + 0.02

    results = []
    for model_class in (FakeDieModel, OutlineOff):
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
