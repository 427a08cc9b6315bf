"""Zernike sub-pixel edges: masks, the paper's Tables 2-5 on rendered edges, bad input."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from tests.support import scenes
from tests.unit.vision import subpixel_scenes as ss
from vision.zernike import (
    RECENTRE_KERNELS,
    PointNearBorderError,
    PointOutsideImageError,
    estimate_edges,
)
from vision.zernike_masks import masks, shifted_masks


def _edge_errors(scene: ss.EdgeScene, method: str) -> np.ndarray:
    return scene.errors(vision.refine_edge_points(scene.image, scene.pixels, method=method))


def _straight(angle: float, optics: bool = True) -> np.ndarray:
    """Errors (px) over edges at 7 sub-pixel offsets of one orientation."""
    return np.concatenate([_edge_errors(ss.straight_edge(angle, e, optics=optics), "zernike7")
                           for e in np.linspace(-0.5, 0.5, 7)])


@pytest.mark.parametrize("size", [5, 7])
def test_masks_integrate_the_kernels_over_the_disc(size: int) -> None:
    m = masks(size)
    assert m["00"].sum() == pytest.approx(np.pi, abs=1e-5)  # area of the unit disc
    for odd in ("11x", "11y", "31x", "31y", "22y"):
        assert abs(m[odd].sum()) < 1e-9
    # R20 and R40 are orthogonal to a constant over the disc
    assert abs(m["20"].sum()) < 1e-5 and abs(m["40"].sum()) < 1e-5
    # int x^2 over the unit disc = pi / 4  ->  sum_ij M11x * x_ij ~ pi / 4
    xs = (np.arange(size) - size // 2) / (size / 2)
    assert (m["11x"] * xs[None, :]).sum() == pytest.approx(np.pi / 4, rel=0.05)
    assert np.allclose(m["11y"], m["11x"].T)


def test_shifted_masks_agree_with_centred_masks_at_zero_offset() -> None:
    shifted = shifted_masks(7, RECENTRE_KERNELS)  # the instance the refiner uses (cached)
    table = shifted.at(np.zeros((1, 2)))[0]
    assert np.allclose(table[0, 0, 1:-1, 1:-1], masks(7)["11x"], atol=1e-4)
    assert np.allclose(table[2, 0, 1:-1, 1:-1], masks(7)["20"], atol=1e-4)
    assert np.allclose(table[:, 0, [0, -1], :], 0.0) and np.allclose(table[:, 0, :, [0, -1]], 0.0)
    moved = shifted.at(np.array([[0.3, -0.2]]))[0]
    assert moved[0, 0].sum() == pytest.approx(0.0, abs=1e-4)  # still an odd kernel about c


@pytest.mark.parametrize(("angle", "table"), [(45.0, 2), (90.0, 3), (0.0, 4)])
def test_straight_edges_improved_beats_ghosal(angle: float, table: int) -> None:
    """Tables 2-4: hypotenuse, horizontal, vertical edges, Ghosal vs improved side by side."""
    improved = _straight(angle)
    ghosal = np.concatenate([_edge_errors(ss.straight_edge(angle, e), "ghosal5")
                             for e in np.linspace(-0.5, 0.5, 7)])
    assert improved.mean() <= 0.02
    assert improved.max() <= 0.03
    assert ghosal.mean() > 3 * improved.mean()


def test_round_edge_table5() -> None:
    scene = ss.round_edge()
    improved = _edge_errors(scene, "zernike7")
    ghosal = _edge_errors(scene, "ghosal5")
    # the improved method's curvature term removes the straight-step model's 0.046 px bias
    assert improved.mean() <= 0.02  # the paper's Table 5: 0.057
    assert ghosal.mean() > 10 * improved.mean()


def test_edges_blurred_after_sampling_stay_within_target() -> None:
    """scenes.blur blurs the sampled pixels; the phase bias is larger but within 0.02 px."""
    for angle in (0.0, 30.0, 45.0):
        assert _straight(angle, optics=False).mean() <= 0.02


def test_edge_point_follows_a_moved_edge_and_reports_normal_and_step() -> None:
    scene = ss.straight_edge(30.0, 0.27)
    est = estimate_edges(scene.image, scene.pixels)
    assert np.allclose(est.normal, np.deg2rad(30.0), atol=np.deg2rad(0.5))
    assert np.allclose(est.step, ss.BRIGHT - ss.DARK, rtol=0.1)
    assert np.all(scene.errors(est.points) < 0.02)


def test_noisy_edge_is_still_sub_pixel() -> None:
    scene = ss.straight_edge(20.0, 0.1)
    noisy = scenes.noise(scene.image, 5.0, np.random.default_rng(3))
    err = scene.errors(vision.refine_edge_points(noisy, scene.pixels))
    assert err.mean() < 0.06


def test_flat_window_returns_the_point_unchanged() -> None:
    image = np.full((40, 40), 77.0)
    pts = np.array([[20.0, 20.0], [10.2, 30.7]])
    assert np.array_equal(vision.refine_edge_points(image, pts), pts)


def test_not_a_2d_image_is_rejected() -> None:
    with pytest.raises(vision.VisionInputError, match="2-D"):
        vision.refine_edge_points(np.zeros((20, 20, 3)), np.array([[10.0, 10.0]]))


def test_point_outside_the_image_is_named() -> None:
    image = np.zeros((30, 40))
    with pytest.raises(PointOutsideImageError, match=r"point 1 \(45\.000, 10\.000\)"):
        vision.refine_edge_points(image, np.array([[10.0, 10.0], [45.0, 10.0]]))
    assert issubclass(PointOutsideImageError, ValueError)


def test_point_too_close_to_the_border_for_7x7_is_named() -> None:
    image = np.zeros((30, 40))
    with pytest.raises(PointNearBorderError, match=r"point 0 .*7x7"):
        vision.refine_edge_points(image, np.array([[2.0, 15.0]]))
    # the 5x5 Ghosal mask fits there
    fits = vision.refine_edge_points(image, np.array([[2.0, 15.0]]), method="ghosal5")
    assert fits.shape == (1, 2)
    with pytest.raises(PointNearBorderError, match="5x5"):
        vision.refine_edge_points(image, np.array([[1.0, 15.0]]), method="ghosal5")


def test_bad_points_and_method_are_rejected() -> None:
    image = np.zeros((30, 40))
    with pytest.raises(vision.VisionInputError, match=r"\(N, 2\)"):
        vision.refine_edge_points(image, np.zeros((3, 3)))
    with pytest.raises(vision.VisionInputError, match="not finite"):
        vision.refine_edge_points(image, np.array([[np.nan, 3.0]]))
    with pytest.raises(vision.VisionInputError, match="method"):
        vision.refine_edge_points(image, np.array([[10.0, 10.0]]), method="canny")
