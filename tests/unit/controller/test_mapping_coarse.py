"""Coarse wafer alignment: the teach outline searched in the whole frame (an edge cell told
from its inner neighbour) and the position prediction from the dies found."""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np
import pytest

from controller.die_vision import TeachError
from controller.job.mapping import predict_position, teach_outline

PITCH_PX = 120.0  # 1.2 mm at 10 um/px
SIZE_PX = 100.0


def _frame(die_centres: list[tuple[float, float]]) -> np.ndarray:
    image = np.full((400, 400), 40, np.uint8)
    for u, v in die_centres:
        h = SIZE_PX / 2.0
        cv2.rectangle(image, (round(u - h), round(v - h)), (round(u + h), round(v + h)), 200, -1)
    return image


def _grid(u0: float, v0: float) -> Callable[[float, float], tuple[float, float]]:
    """(row, col) offset of a pixel from the frame centre's nominal cell: cols go +u, rows +v."""
    def grid(u: float, v: float) -> tuple[float, float]:
        return (v - v0) / PITCH_PX, (u - u0) / PITCH_PX
    return grid


def test_the_corner_die_is_taken_even_when_its_inner_neighbour_is_nearer_the_centre() -> None:
    # wafer corner cell (0, 0) lies 75 px (0.63 pitch) left of the centre: its neighbour (0, 1)
    # is then 45 px from the centre, nearer than the corner die itself
    c = 199.5
    corner = (c - 75.0, c - 75.0)
    dies = [(corner[0] + PITCH_PX * j, corner[1] + PITCH_PX * i) for i in range(3)
            for j in range(3)]
    dies = [d for d in dies if d[0] + SIZE_PX / 2 < 399 and d[1] + SIZE_PX / 2 < 399]
    image = _frame(dies)
    u, v = teach_outline(image, SIZE_PX, (0, 0), _grid(c, c), rows=8, cols=8)
    assert math.hypot(u - corner[0], v - corner[1]) < 2.0
    # an inner cell has no edge to tell by: the die nearest the centre is taken
    u, v = teach_outline(image, SIZE_PX, (3, 3), _grid(c, c), rows=8, cols=8)
    assert math.hypot(u - (corner[0] + PITCH_PX), v - (corner[1] + PITCH_PX)) < 2.0


def test_no_outline_or_only_impossible_ones_is_a_teach_error() -> None:
    with pytest.raises(TeachError, match="wholly inside"):
        teach_outline(_frame([]), SIZE_PX, (0, 0), _grid(199.5, 199.5))
    # (0, 0) with its missing: the two neighbours seen each put the other off the wafer
    image = _frame([(199.5 + PITCH_PX, 199.5), (199.5, 199.5 + PITCH_PX)])
    with pytest.raises(TeachError, match="none of them can be die R00C00"):
        teach_outline(image, SIZE_PX, (0, 0), _grid(199.5, 199.5), rows=8, cols=8)


def _nominal(row: int, col: int) -> tuple[float, float]:
    return 60.0 + 1.2 * col, 140.0 - 1.2 * row


def test_prediction_follows_offset_then_rotation_and_scale() -> None:
    angle, scale, shift = math.radians(2.0), 1.001, complex(0.4, -0.3)
    centre = complex(*_nominal(6, 6))

    def truth(row: int, col: int) -> tuple[float, float]:
        z = centre + scale * complex(math.cos(angle), math.sin(angle)) * (
            complex(*_nominal(row, col)) - centre) + shift
        return z.real, z.imag

    one = {(0, 0): truth(0, 0)}
    x, y = predict_position(_nominal, one, (0, 12))
    # the offset alone: 14.4 mm along the row at 2 deg leaves ~0.5 mm
    assert math.hypot(x - truth(0, 12)[0], y - truth(0, 12)[1]) > 0.4
    two = {(0, 0): truth(0, 0), (0, 6): truth(0, 6)}
    for cell in ((0, 12), (12, 12), (12, 0)):
        x, y = predict_position(_nominal, two, cell)
        assert math.hypot(x - truth(*cell)[0], y - truth(*cell)[1]) < 1e-9
    with pytest.raises(ValueError, match="at least one"):
        predict_position(_nominal, {}, (0, 0))
