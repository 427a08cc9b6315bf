"""Component offset and deflection (paper §6, Tables 7 and 8) on a TQFP48-like package."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from tests.unit.vision import subpixel_scenes as ss
from vision.component import NoComponentError
from vision.preprocess import ImageSizeMismatchError

X0, Y0 = 180.3, 179.6


@pytest.fixture(scope="module")
def reference() -> np.ndarray:
    return ss.tqfp48(X0, Y0, 0.0)


def _pose(image: np.ndarray, reference: np.ndarray, method: str) -> vision.ComponentPose:
    return vision.measure_component(image, reference, method=method)


def test_deflection_table7(reference: np.ndarray) -> None:
    errors = []
    for angle in (1.0, 4.0, 7.0, 10.0):
        pose = vision.measure_component(ss.tqfp48(X0, Y0, angle), reference)
        errors.append(abs(pose.angle - angle))
        assert abs(pose.dx) < 0.02 and abs(pose.dy) < 0.02  # rotated about its centre
    assert np.mean(errors) <= 0.02


def test_offset_table8(reference: np.ndarray) -> None:
    errors = []
    for shift in (0.5, 0.99, 1.3):
        pose = vision.measure_component(ss.tqfp48(X0 + shift, Y0, 0.0), reference)
        errors.append(abs(pose.dx - shift))
        assert abs(pose.dy) < 0.01 and abs(pose.angle) < 0.01
    assert np.mean(errors) <= 0.01


def test_rotated_and_shifted_component_gives_centre_displacement(reference: np.ndarray) -> None:
    dx, dy, angle = -0.73, 1.18, -6.5
    pose = vision.measure_component(ss.tqfp48(X0 + dx, Y0 + dy, angle), reference)
    assert pose.angle == pytest.approx(angle, abs=0.02)
    assert pose.dx == pytest.approx(dx, abs=0.02)
    assert pose.dy == pytest.approx(dy, abs=0.02)


def test_ghosal_and_pixel_side_by_side(reference: np.ndarray) -> None:
    image = ss.tqfp48(X0 + 0.6, Y0, 0.0)
    err = {m: abs(_pose(image, reference, m).dx - 0.6) for m in ("pixel", "ghosal5", "zernike7")}
    assert err["zernike7"] <= 0.01
    assert err["ghosal5"] > 5 * err["zernike7"]
    assert err["pixel"] > err["zernike7"]


def test_bare_die_with_noise() -> None:
    ref = ss.die(120.4, 119.7, 0.0, noise=2.0, seed=1)
    image = ss.die(121.1, 119.2, 3.0, noise=2.0, seed=2)
    pose = vision.measure_component(image, ref)
    assert pose.angle == pytest.approx(3.0, abs=0.05)
    assert pose.dx == pytest.approx(0.7, abs=0.05)
    assert pose.dy == pytest.approx(-0.5, abs=0.05)


def test_size_mismatch_is_rejected(reference: np.ndarray) -> None:
    with pytest.raises(ImageSizeMismatchError, match="differ in size"):
        vision.measure_component(reference[:-1], reference)
    assert issubclass(ImageSizeMismatchError, vision.VisionInputError)


def test_no_component_is_rejected(reference: np.ndarray) -> None:
    blank = np.full(reference.shape, 20, np.uint8)
    with pytest.raises(NoComponentError, match="no component"):
        vision.measure_component(blank, reference)
    noisy = np.clip(np.random.default_rng(0).normal(20, 3, reference.shape), 0, 255)
    with pytest.raises(NoComponentError):
        vision.measure_component(reference, noisy)
    assert issubclass(NoComponentError, ValueError)


def test_not_2d_is_rejected(reference: np.ndarray) -> None:
    with pytest.raises(vision.VisionInputError, match="2-D"):
        vision.measure_component(np.stack([reference] * 3, axis=2), reference)


@pytest.mark.slow
def test_full_tables_7_and_8(reference: np.ndarray) -> None:
    deflection = [abs(vision.measure_component(ss.tqfp48(X0, Y0, a), reference).angle - a)
                  for a in range(1, 11)]
    shifts = [0.5, 0.6, 0.7, 0.8, 0.9, 0.99, 1.0, 1.1, 1.3, 1.49, 1.5]
    offset = [abs(vision.measure_component(ss.tqfp48(X0 + s, Y0, 0.0), reference).dx - s)
              for s in shifts]
    assert np.mean(deflection) <= 0.02 and max(deflection) <= 0.04
    assert np.mean(offset) <= 0.01 and max(offset) <= 0.02
