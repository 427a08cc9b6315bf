"""Cross-mark locator: sub-pixel centre and angle at noise sigma 5, polarities, uneven light."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from tests.unit.vision import subpixel_scenes as ss


def _random_crosses(n: int, seed: int) -> list[tuple[np.ndarray, float, float, float]]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        x, y = rng.uniform(110, 210), rng.uniform(100, 140)
        angle = rng.uniform(-44.0, 44.0)
        image = ss.cross(x, y, angle, length=rng.uniform(60, 120), width=rng.uniform(8, 16),
                         bright=bool(i % 2), noise=5.0, gradient=0.4 if i % 3 == 0 else 0.0,
                         seed=seed * 100 + i)
        out.append((image, x, y, angle))
    return out


def _angle_error(found: float, true: float) -> float:
    return abs((found - true + 45.0) % 90.0 - 45.0)


def test_centre_and_angle_at_noise_5() -> None:
    centre, angle = [], []
    for image, x, y, a in _random_crosses(8, seed=1):
        mark = vision.locate_cross(image)
        assert mark is not None
        centre.append(np.hypot(mark.x - x, mark.y - y))
        angle.append(_angle_error(mark.angle, a))
        assert -45.0 < mark.angle <= 45.0
        assert 0.6 <= mark.score <= 1.0
    assert np.mean(centre) <= 0.03 and max(centre) <= 0.06
    assert np.mean(angle) <= 0.03 and max(angle) <= 0.08


@pytest.mark.parametrize("bright", [True, False])
def test_both_polarities_under_a_light_gradient(bright: bool) -> None:
    image = ss.cross(150.37, 118.81, 12.3, length=100, width=12, bright=bright, gradient=0.6)
    mark = vision.locate_cross(image)
    assert mark is not None
    assert mark.x == pytest.approx(150.37, abs=0.05)
    assert mark.y == pytest.approx(118.81, abs=0.05)
    assert mark.angle == pytest.approx(12.3, abs=0.05)


def test_angle_is_reported_modulo_90_in_half_open_range() -> None:
    mark = vision.locate_cross(ss.cross(160.0, 120.0, 70.0))  # == -20 mod 90
    assert mark is not None and mark.angle == pytest.approx(-20.0, abs=0.05)


def test_blank_frames_have_no_cross() -> None:
    rng = np.random.default_rng(4)
    assert vision.locate_cross(np.clip(rng.normal(90, 5, (240, 320)), 0, 255)) is None
    assert vision.locate_cross(np.full((240, 320), 90, np.uint8)) is None
    assert vision.locate_cross(ss.cross(-500, -500, 0.0, gradient=0.5)) is None


def test_a_single_bar_or_a_square_is_not_a_cross() -> None:
    from tests.support import scenes
    bar = scenes.place(scenes.rectangle(100, 12), 160, 120, 10)
    square = scenes.place(scenes.rectangle(30, 30), 160, 120, 10)
    for poly in (bar, square):
        image = ss.render_blurred((240, 320), [(poly, 180.0)], 60.0, 1.0)
        image = image + np.random.default_rng(0).normal(0, 5, image.shape)
        assert vision.locate_cross(image) is None


def test_not_2d_is_rejected() -> None:
    with pytest.raises(vision.VisionInputError, match="2-D"):
        vision.locate_cross(np.zeros((10, 10, 3)))


@pytest.mark.slow
def test_many_crosses() -> None:
    centre, angle = [], []
    for image, x, y, a in _random_crosses(40, seed=7):
        mark = vision.locate_cross(image)
        assert mark is not None
        centre.append(np.hypot(mark.x - x, mark.y - y))
        angle.append(_angle_error(mark.angle, a))
    assert np.mean(centre) <= 0.03 and np.mean(angle) <= 0.03


def _clean_cross(cx: float, cy: float, size: int = 320, half_len: float = 100.0,
                 half_width: float = 10.0) -> np.ndarray:
    """A noise-free bright "+": 8 x 8 supersampled coverage (exact for centres on 1/8 px),
    area-downsampled, Gaussian blur sigma 1 px, rounded to uint8."""
    import cv2

    k = 8
    ys, xs = np.mgrid[0:size * k, 0:size * k].astype(np.float64)
    u, v = (xs + 0.5) / k - 0.5 - cx, (ys + 0.5) / k - 0.5 - cy
    bars = (((np.abs(u) <= half_len) & (np.abs(v) <= half_width))
            | ((np.abs(v) <= half_len) & (np.abs(u) <= half_width)))
    image = cv2.resize(bars.astype(np.float64), (size, size), interpolation=cv2.INTER_AREA)
    return np.round(50 + 150 * cv2.GaussianBlur(image, (0, 0), 1.0)).astype(np.uint8)


def test_a_noise_free_cross_is_found_within_a_hundredth_at_every_phase() -> None:
    """On a clean frame the residuals' MAD is the uint8 rounding; with no floor under the
    robust sigma, Tukey's weights dropped pixels for the model's own small mismatch and the
    centre jumped 0.097 px at phase 0.75 (0.01 px at its neighbours)."""
    errors = []
    for phase in np.arange(8) / 8.0:
        mark = vision.locate_cross(_clean_cross(110.0 + phase, 120.0 + phase))
        assert mark is not None
        errors.append(max(abs(mark.x - 110.0 - phase), abs(mark.y - 120.0 - phase)))
    assert max(errors) <= 0.012, np.round(errors, 4)


def _sharp_site_cross(machine_angle: float, camera_rotation: float, phase: float) -> np.ndarray:
    """The simulator's substrate cross (0.6 mm arms, 0.06 mm bars: 120 x 12 px) drawn with
    exact polygon coverage and no blur, on a camera turned ``camera_rotation`` deg, the view
    ``phase`` px off the cross."""
    from sim.optics import CameraModel
    from sim.render_top import FaceUpDies, TopRenderer, TopScene
    from sim.world_config import WorldConfig

    model = CameraModel(400, 400, 0.005, 0.005, camera_rotation, 0.0, False)
    strip = np.array([[25.0, 25.0], [35.0, 25.0], [35.0, 35.0], [25.0, 35.0]])
    view = (30.0 + phase * 0.005, 30.0 - phase * 0.005)
    scene = TopScene(view, FaceUpDies.none(), strip, np.array([[30.0, 30.0]]),
                     np.array([machine_angle]))
    image = TopRenderer(model, WorldConfig()).render(scene)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def test_a_sharp_cross_nearly_along_the_pixel_axes_keeps_its_angle() -> None:
    """Unblurred, a bar's edges keep nearly one pixel phase all along it. The strip model
    without the pixel's own box (an erf of one effective sigma) read such crosses up to
    0.48 deg off; averaged over the pixel, within 0.0073 deg (0.0003-0.0073)."""
    errors = []
    for rotation in (0.18, -0.4):
        for angle in (0.0, 0.7, -1.5):
            for phase in (0.0, 0.3, 0.5):
                mark = vision.locate_cross(_sharp_site_cross(angle, rotation, phase))
                assert mark is not None
                # square pixels: the image angle (CCW on screen) is the machine angle less
                # the camera's rotation
                errors.append(_angle_error(mark.angle, angle - rotation))
    assert max(errors) <= 0.01, np.round(errors, 4)
