"""Harris corners (paper §4): 3x3 gradients, 9x9 Gaussian window, R = det - 0.04 tr^2, NMS."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from tests.support import scenes
from tests.unit.vision import subpixel_scenes as ss
from vision.harris import harris_response


def _square(angle: float) -> tuple[np.ndarray, np.ndarray]:
    poly = scenes.place(scenes.rectangle(40, 30), 50.3, 49.6, angle)
    return ss.render_blurred((100, 100), [(poly, 200.0)], 30.0, 0.8), poly


@pytest.mark.parametrize("angle", [0.0, 25.0])
def test_each_corner_of_a_rectangle_is_found_once(angle: float) -> None:
    image, poly = _square(angle)
    corners = vision.harris_corners(image)
    assert corners.shape == (4, 2)
    d = np.hypot(*(corners[:, None, :] - poly[None, :, :]).transpose(2, 0, 1))
    assert np.all(d.min(axis=1) < 3.0)  # pixel level, pulled inside by the 9x9 window
    assert sorted(np.argmin(d, axis=1).tolist()) == [0, 1, 2, 3]


def test_straight_edges_and_flat_images_have_no_corners() -> None:
    edge = ss.straight_edge(30.0, 0.2).image
    assert len(vision.harris_corners(edge[10:-10, 10:-10], border=12)) == 0
    assert len(vision.harris_corners(np.full((50, 50), 90.0))) == 0


def test_response_is_positive_at_corners_and_negative_on_edges() -> None:
    image, poly = _square(0.0)
    r = harris_response(image)
    cx, cy = np.rint(poly[0] + [1.5, 1.5]).astype(int)
    assert r[cy, cx] > 0
    assert r[50, round(poly[1, 0])] < 0  # middle of the right side


def test_border_drops_corners_near_the_image_edge() -> None:
    image, _ = _square(0.0)
    assert len(vision.harris_corners(image, border=40)) == 0


def test_bad_arguments() -> None:
    with pytest.raises(vision.VisionInputError, match="2-D"):
        vision.harris_corners(np.zeros(10))
    with pytest.raises(vision.VisionInputError, match="threshold"):
        vision.harris_corners(np.zeros((10, 10)), threshold=2.0)
