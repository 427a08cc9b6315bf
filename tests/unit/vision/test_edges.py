"""Edge extraction: the paper's 5-tap gradient and Canny edges."""

from __future__ import annotations

import numpy as np

from tests.support import scenes
from vision import edges


def test_gradient_of_a_linear_ramp_is_its_slope() -> None:
    y, x = np.mgrid[0:40, 0:50].astype(np.float32)
    gx, gy = edges.gradient(3.0 * x - 2.0 * y + 7.0)
    inner = (slice(3, -3), slice(3, -3))
    np.testing.assert_allclose(gx[inner], 3.0, atol=1e-4)
    np.testing.assert_allclose(gy[inner], -2.0, atol=1e-4)


def test_five_tap_mask_is_exact_for_cubics() -> None:
    # the fourth-order central difference differentiates polynomials up to degree 4 exactly
    x = np.tile((np.arange(30, dtype=np.float32) - 15.0) / 4.0, (9, 1))
    gx, _ = edges.gradient(x**3 - 2 * x**2)
    slope_per_px = (3 * x**2 - 4 * x) / 4.0
    np.testing.assert_allclose(gx[:, 3:-3], slope_per_px[:, 3:-3], atol=2e-3)


def test_mask_matches_the_paper() -> None:
    np.testing.assert_allclose(edges.GRADIENT_MASK, [1 / 12, -8 / 12, 0, 8 / 12, -1 / 12])


def test_gradient_points_from_dark_to_bright_in_image_coordinates() -> None:
    img = np.zeros((20, 20), np.float32)
    img[10:, :] = 100.0  # bright below: gradient points down, +y
    gx, gy = edges.gradient(img)
    assert gy[10, 10] > 0 and abs(gx[10, 10]) < 1e-4


def test_canny_finds_the_outline_of_a_square_and_nothing_inside() -> None:
    square = scenes.place(scenes.rectangle(40, 40), 50.3, 49.6, 0.0)
    img = scenes.to_uint8(scenes.blur(scenes.render((100, 100), [(square, 200.0)], 20.0), 0.8))
    gx, gy = edges.gradient(img)
    pts = edges.edge_points(gx, gy, 20.0, 40.0)
    # every edge pixel lies within 1 px of the square's boundary
    dx = np.abs(pts.x - 50.3)
    dy = np.abs(pts.y - 49.6)
    dist = np.maximum(dx, dy) - 20.0
    assert len(pts) > 120
    assert np.all(np.abs(dist) <= 1.0)
    # gradients point outwards->inwards (bright inside): towards the centre
    radial = (pts.x - 50.3) * pts.gx + (pts.y - 49.6) * pts.gy
    assert np.all(radial < 0)


def test_flat_image_has_no_edges() -> None:
    gx, gy = edges.gradient(np.full((30, 30), 90, np.uint8))
    assert len(edges.edge_points(gx, gy, 5.0, 10.0)) == 0
    assert not edges.canny_image(np.full((30, 30), 90, np.uint8), 5.0, 10.0).any()
