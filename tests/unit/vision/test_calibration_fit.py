"""Pixel -> stage and circle fits recover known transforms (vision.calibration)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from sim.optics import CameraModel
from vision import PixelToStage, fit_circle, fit_pixel_to_stage
from vision.calibration import PointSetError, fit_rigid

CENTRE = (399.5, 399.5)


def grid(n: int = 7, lo: float = 60.0, hi: float = 740.0) -> np.ndarray:
    g = np.linspace(lo, hi, n)
    return np.array([[a, b] for a in g for b in g])


def test_recovers_own_model_parameters() -> None:
    true = PixelToStage.from_parameters(
        0.4, 0.00502, -0.00497, (12.0, -3.0), CENTRE, shear_deg=0.03, k1=-0.002, k2=4e-4,
        norm_px=400.0,
    )
    uv = grid()
    fit = fit_pixel_to_stage(uv, true.apply(uv), centre=CENTRE, norm_px=400.0)
    assert fit.rotation_deg == pytest.approx(0.4, abs=1e-7)
    assert fit.scale_x == pytest.approx(0.00502, rel=1e-8)
    assert fit.scale_y == pytest.approx(-0.00497, rel=1e-8)
    assert fit.shear_deg == pytest.approx(0.03, abs=1e-6)
    assert fit.k1 == pytest.approx(-0.002, abs=1e-7)
    assert fit.k2 == pytest.approx(4e-4, abs=1e-7)
    assert fit.rms_mm < 1e-9


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fits_the_simulator_camera_model_within_a_third_of_a_micron(seed: int) -> None:
    """An independent model (distortion applied ideal -> observed) is matched over the FOV."""
    rng = np.random.default_rng(seed)
    cam = CameraModel(800, 800, 0.005 * (1 + rng.normal(0, 0.003)),
                      0.005 * (1 + rng.normal(0, 0.003)), rng.normal(0, 0.5),
                      rng.normal(0, 0.001))
    uv = grid(5, 120.0, 680.0)
    xy = cam.to_machine(uv) + rng.normal(0, 0.05e-3, uv.shape)  # 0.05 um location noise
    fit = fit_pixel_to_stage(uv, xy, centre=CENTRE, norm_px=400.0, radial_terms=1)
    test = rng.uniform(0, 799, (2000, 2))
    err = np.linalg.norm(fit.apply(test) - cam.to_machine(test), axis=1)
    assert err.max() < 0.3e-3
    assert fit.rotation_deg == pytest.approx(cam.rotation_deg, abs=0.002)
    assert fit.scale_x == pytest.approx(cam.pixel_size_x, rel=1e-4)
    assert -fit.scale_y == pytest.approx(cam.pixel_size_y, rel=1e-4)
    assert fit.rms_mm < 0.15e-3


def test_shear_reads_out_a_gantry_skew() -> None:
    """Points measured in skewed axis coordinates show the skew as the fit's shear."""
    skew = 0.02
    cam = CameraModel(800, 800, 0.005, 0.005, 0.3)
    uv = grid(5)
    true_xy = cam.to_machine(uv)
    g_inv = np.array([[1.0, -math.tan(math.radians(skew))], [0.0, 1.0]])
    fit = fit_pixel_to_stage(uv, true_xy @ g_inv.T, centre=CENTRE, distortion=False)
    assert abs(abs(fit.shear_deg) - skew) < 1e-4
    assert fit.rotation_deg == pytest.approx(0.3, abs=1e-5)


def test_fitted_centre_still_maps_the_points() -> None:
    true = PixelToStage.from_parameters(0.0, 0.005, 0.005, (0, 0), (300.0, 330.0), k1=0.01,
                                        norm_px=320.0)
    uv = grid(7, 20, 620)
    fit = fit_pixel_to_stage(uv, true.apply(uv))
    assert fit.max_mm < 1e-6
    np.testing.assert_allclose(fit.centre, (300.0, 330.0), atol=0.5)


def test_inverse_round_trips_and_dict_round_trips() -> None:
    true = PixelToStage.from_parameters(-1.0, 0.005, -0.005, (5.0, 6.0), CENTRE, k1=0.004,
                                        k2=-0.001, norm_px=400.0)
    uv = grid(6)
    fit = fit_pixel_to_stage(uv, true.apply(uv) + 1e-6, centre=CENTRE)
    pts = np.random.default_rng(0).uniform(0, 799, (500, 2))
    np.testing.assert_allclose(fit.inverse(fit.apply(pts)), pts, atol=1e-8)
    again = PixelToStage.from_dict(json.loads(json.dumps(fit.to_dict())))
    np.testing.assert_allclose(again.apply(pts), fit.apply(pts), atol=1e-15)
    np.testing.assert_allclose(again.residuals, fit.residuals)


def test_affine_only_fit_has_no_distortion() -> None:
    uv = grid(3)
    xy = uv * 0.005 + 1.0
    fit = fit_pixel_to_stage(uv, xy, centre=CENTRE, distortion=False)
    assert fit.k1 == 0.0 and fit.k2 == 0.0
    assert fit.max_mm < 1e-12


@pytest.mark.parametrize(
    ("uv", "xy", "match"),
    [
        (np.zeros((5, 3)), np.zeros((5, 2)), "shape"),
        (grid(3), grid(2), "must match"),
        (np.array([[0, 0], [1, 1], [2, 2], [3, 3], [4, 4.0]]), np.zeros((5, 2)), "collinear"),
        (grid(2), grid(2), "too few"),
        (np.full((9, 2), np.nan), grid(3), "NaN"),
    ],
)
def test_bad_point_sets_raise(uv: np.ndarray, xy: np.ndarray, match: str) -> None:
    with pytest.raises(PointSetError, match=match):
        fit_pixel_to_stage(uv, xy, centre=CENTRE)


def test_from_dict_names_the_missing_key() -> None:
    d = PixelToStage.from_parameters(0, 0.005, 0.005, (0, 0), CENTRE).to_dict()
    del d["k1"]
    with pytest.raises(PointSetError, match="k1"):
        PixelToStage.from_dict(d)


def test_circle_fit_on_a_noisy_partial_arc() -> None:
    rng = np.random.default_rng(4)
    t = rng.uniform(0.2, 2.5, 40)
    pts = np.column_stack([3.0 + 7.0 * np.cos(t), -2.0 + 7.0 * np.sin(t)])
    pts += rng.normal(0, 0.001, pts.shape)
    cx, cy, r, res = fit_circle(pts)
    assert (cx, cy, r) == pytest.approx((3.0, -2.0, 7.0), abs=0.003)
    assert res.shape == (40,)
    assert np.sqrt(np.mean(res**2)) < 0.002


def test_circle_fit_of_a_tiny_circle_far_from_the_origin() -> None:
    t = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    pts = np.column_stack([150.0 + 0.004 * np.cos(t), 20.0 + 0.004 * np.sin(t)])
    cx, cy, r, _ = fit_circle(pts)
    assert (cx, cy, r) == pytest.approx((150.0, 20.0, 0.004), abs=1e-9)


def test_circle_fit_refuses_collinear_points() -> None:
    with pytest.raises(PointSetError, match="collinear"):
        fit_circle([[0, 0], [1, 1], [2, 2]])


def test_rigid_fit_recovers_rotation_and_shift() -> None:
    src = grid(3)
    a = math.radians(12.0)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    dst = src @ rot.T + (3.0, -4.0)
    fit = fit_rigid(src, dst)
    assert fit.angle_deg == pytest.approx(12.0)
    np.testing.assert_allclose(fit.inverse(fit.apply(src)), src, atol=1e-9)
    assert np.abs(fit.residuals).max() < 1e-9


def _distorted_cross(fit: PixelToStage, centre_ideal: np.ndarray, size: int = 320,
                     half_len: float = 100.0, half_width: float = 10.0) -> np.ndarray:
    """A bright "+" with straight bars in ``fit``'s ideal pixels, imaged through its
    distortion: 4 x 4 supersampled coverage (its edges fall on quarter pixels where the lens
    does not move them), area-downsampled, blurred (sigma 1 px)."""
    import cv2

    ss = 4
    ys, xs = np.mgrid[0:size * ss, 0:size * ss].astype(np.float64)
    px = np.column_stack([(xs.ravel() + 0.5) / ss - 0.5, (ys.ravel() + 0.5) / ss - 0.5])
    u, v = (fit.undistort(px) - centre_ideal).T
    bars = (((np.abs(u) <= half_len) & (np.abs(v) <= half_width))
            | ((np.abs(v) <= half_len) & (np.abs(u) <= half_width)))
    img = cv2.resize(bars.reshape(size * ss, size * ss).astype(np.float64), (size, size),
                     interpolation=cv2.INTER_AREA)
    return np.round(50 + 150 * cv2.GaussianBlur(img, (0, 0), 1.0)).astype(np.uint8)


def test_a_straightened_frame_unbends_the_bars_for_the_cross_locator() -> None:
    """Near an image corner a strong lens bends the bars; the locator, which fits straight
    ones, is biased there, and on the straightened frame it is not."""
    from vision.cross import locate_cross

    fit = PixelToStage(np.diag([0.005, -0.005]), np.zeros(2), np.array(CENTRE), 400.0, k1=0.004)
    raw, straight = [], []
    for phase in (0.0, 0.25, 0.5, 0.75):  # quarter pixels: what 4 x 4 supersampling draws
        ideal = np.array([110.0 + phase, 120.0 + phase])  # ~400 px from the centre
        image = _distorted_cross(fit, ideal)
        truth = fit.distort(ideal[None])[0]
        found = locate_cross(image)
        again = locate_cross(fit.straightened(image, (0, 0, 320, 320)))
        assert found is not None and again is not None
        raw.append(np.hypot(*(np.array([found.x, found.y]) - truth)))
        seen = fit.distort(np.array([[again.x, again.y]]))[0]
        straight.append(np.hypot(*(seen - truth)))
    assert max(raw) > 0.08  # the bias is there to remove
    assert max(straight) < 0.045, straight


def test_straightened_keeps_the_dtype_and_checks_the_box() -> None:
    fit = PixelToStage(np.eye(2) * 0.005, np.zeros(2), np.array(CENTRE), 400.0, k1=0.001)
    image = np.full((40, 50), 100, np.uint8)
    out = fit.straightened(image, (5, 6, 20, 10))
    assert out.dtype == np.uint8 and out.shape == (10, 20)
    assert np.all(out == 100)
    assert fit.straightened(image.astype(np.float64), (0, 0, 8, 8)).dtype == np.float64
    with pytest.raises(PointSetError, match="width and height"):
        fit.straightened(image, (0, 0, 0, 10))
    with pytest.raises(PointSetError, match="2-D"):
        fit.straightened(np.zeros((4, 4, 3)), (0, 0, 2, 2))
