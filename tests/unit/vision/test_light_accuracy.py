"""LI-GHT accuracy and robustness on exactly rendered scenes with known poses.

The fast subset (default run) reproduces the paper's protocol (ten 0.1 px shifts in x and
y, ten 1 degree rotations) and samples each robustness axis; the ``slow`` tests sweep more
poses at full frame size.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

import vision
from tests.unit.vision import light_scenes as ls

LAYERS = ls.die_layers()
Pose = tuple[float, float, float]


@pytest.fixture(scope="module")
def model() -> vision.LIGHT:
    return vision.LIGHT.from_template(ls.template(LAYERS))


def _errors(
    model: vision.LIGHT,
    poses: Sequence[Pose],
    shape: tuple[int, int],
    seed: int = 0,
    layers: ls.Layers = LAYERS,
    **render: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Position (px) and angle (deg) errors, one per pose; a miss fails the test."""
    rng = np.random.default_rng(seed)
    pos, ang = [], []
    for x, y, a in poses:
        img = ls.scene(shape, [(x, y, a)], layers, rng=rng, **render)  # type: ignore[arg-type]
        hits = model.find(img)
        assert hits, f"die at {(x, y, a)} not found"
        pos.append(np.hypot(hits[0].x - x, hits[0].y - y))
        ang.append(ls.angle_error(hits[0].angle, a))
    return np.array(pos), np.array(ang)


def _random_poses(n: int, shape: tuple[int, int], seed: int, margin: float = 150.0) -> list[Pose]:
    rng = np.random.default_rng(seed)
    h, w = shape
    return [(float(rng.uniform(margin, w - margin)), float(rng.uniform(margin, h - margin)),
             float(rng.uniform(-180.0, 180.0))) for _ in range(n)]


def test_paper_protocol_ten_shifts_of_a_tenth_pixel(model: vision.LIGHT) -> None:
    poses = [(150.0 + 0.1 * k, 151.0 + 0.1 * k, 12.0) for k in range(10)]
    pos, ang = _errors(model, poses, (300, 300), blur=0.8, noise=1.0)
    assert pos.mean() <= 0.02 and pos.max() <= 0.05
    assert ang.mean() <= 0.02 and ang.max() <= 0.05


def test_paper_protocol_ten_rotations_of_one_degree(model: vision.LIGHT) -> None:
    poses = [(150.4, 149.7, 1.0 * k) for k in range(1, 11)]
    pos, ang = _errors(model, poses, (300, 300), blur=0.8, noise=1.0)
    assert pos.mean() <= 0.02 and pos.max() <= 0.05
    assert ang.mean() <= 0.02 and ang.max() <= 0.05


def test_random_poses_over_the_full_circle_near_clean(model: vision.LIGHT) -> None:
    pos, ang = _errors(model, _random_poses(10, (400, 400), seed=1), (400, 400),
                       blur=0.8, noise=1.0)
    assert pos.mean() <= 0.02 and pos.max() <= 0.05
    assert ang.mean() <= 0.02 and ang.max() <= 0.05


def test_harder_noise_blur_and_uneven_light(model: vision.LIGHT) -> None:
    pos, ang = _errors(model, _random_poses(8, (400, 400), seed=2), (400, 400),
                       blur=1.0, noise=5.0, gain=0.8, gradient=0.4)
    assert pos.mean() <= 0.05 and ang.mean() <= 0.05


@pytest.mark.parametrize("sigma", [0.0, 2.0, 5.0, 10.0])
def test_noise_levels(model: vision.LIGHT, sigma: float) -> None:
    pos, ang = _errors(model, _random_poses(2, (400, 400), seed=int(sigma) + 10), (400, 400),
                       blur=0.8, noise=sigma)
    limit = 0.05 if sigma <= 5 else 0.1
    assert pos.max() <= limit and ang.max() <= limit


@pytest.mark.parametrize("blur", [0.5, 1.5, 2.5])
def test_gaussian_blur(model: vision.LIGHT, blur: float) -> None:
    pos, ang = _errors(model, _random_poses(2, (400, 400), seed=20), (400, 400),
                       blur=blur, noise=1.0)
    assert pos.max() <= 0.05 and ang.max() <= 0.05


@pytest.mark.parametrize(("gain", "gradient"), [(0.6, 0.0), (1.4, 0.0), (0.6, 0.5), (1.4, -0.5)])
def test_gain_and_linear_illumination_gradient(
    model: vision.LIGHT, gain: float, gradient: float
) -> None:
    pos, ang = _errors(model, _random_poses(2, (400, 400), seed=30), (400, 400),
                       blur=0.8, noise=2.0, gain=gain, gradient=gradient)
    assert pos.max() <= 0.05 and ang.max() <= 0.05


def _occluder(x: float, y: float, a: float, corner: int) -> tuple[np.ndarray, float]:
    """A background-coloured block covering one quarter (a 90x90 corner) of the die."""
    sx, sy = [(-1, -1), (1, -1), (1, 1), (-1, 1)][corner]
    block = ls.scenes.rectangle(92.0, 92.0) + np.array([45.0 * sx, 45.0 * sy])
    return ls.scenes.place(block, x, y, a), 70.0


def test_quarter_occlusion_is_still_found(model: vision.LIGHT) -> None:
    rng = np.random.default_rng(40)
    for i, (x, y, a) in enumerate(_random_poses(6, (400, 400), seed=41)):
        img = ls.scene((400, 400), [(x, y, a)], LAYERS, blur=0.8, noise=2.0, rng=rng,
                       occluders=[_occluder(x, y, a, i % 4)])
        hits = model.find(img, min_score=0.5)
        assert hits, f"occluded die at {(x, y, a)} not found"
        assert np.hypot(hits[0].x - x, hits[0].y - y) < 0.1
        assert ls.angle_error(hits[0].angle, a) < 0.1


def test_wafer_grid_with_one_die_missing(model: vision.LIGHT) -> None:
    rng = np.random.default_rng(50)
    dies = [(150.0 + 250 * i + rng.uniform(-3, 3), 150.0 + 250 * j + rng.uniform(-3, 3),
             float(rng.uniform(-8, 8))) for j in range(3) for i in range(3)]
    del dies[5]
    img = ls.scene((800, 800), dies, LAYERS, blur=0.8, noise=2.0, rng=rng)
    hits = model.find(img, max_matches=9, min_score=0.5)
    assert len(hits) == 8  # all dies, no false positive in the empty slot
    for x, y, a in dies:
        best = min(hits, key=lambda h: np.hypot(h.x - x, h.y - y))
        assert np.hypot(best.x - x, best.y - y) < 0.05
        assert ls.angle_error(best.angle, a) < 0.05


def test_nearly_symmetric_die_angle_is_fixed_by_its_mark() -> None:
    layers = ls.symmetric_die_layers()
    m = vision.LIGHT.from_template(ls.template(layers))
    pos, ang = _errors(m, _random_poses(6, (400, 400), seed=60), (400, 400), layers=layers,
                       blur=0.8, noise=2.0)
    assert ang.max() <= 0.05 and pos.max() <= 0.05


@pytest.mark.slow
def test_sweep_near_clean_full_frames(model: vision.LIGHT) -> None:
    pos, ang = _errors(model, _random_poses(40, (800, 800), seed=70), (800, 800),
                       blur=0.8, noise=1.0)
    assert pos.mean() <= 0.02 and pos.max() <= 0.05
    assert ang.mean() <= 0.02 and ang.max() <= 0.05


@pytest.mark.slow
def test_sweep_harder_full_frames(model: vision.LIGHT) -> None:
    pos, ang = _errors(model, _random_poses(40, (800, 800), seed=71), (800, 800),
                       blur=1.0, noise=5.0, gain=0.7, gradient=0.5)
    assert pos.mean() <= 0.05 and ang.mean() <= 0.05


@pytest.mark.slow
@pytest.mark.parametrize("sigma", [1.0, 3.0, 6.0, 8.0, 10.0])
def test_sweep_noise(model: vision.LIGHT, sigma: float) -> None:
    pos, ang = _errors(model, _random_poses(15, (800, 800), seed=72), (800, 800),
                       blur=1.0, noise=sigma)
    assert pos.mean() <= 0.05 and ang.mean() <= 0.05


@pytest.mark.slow
def test_sweep_occlusion_detection_rate(model: vision.LIGHT) -> None:
    rng = np.random.default_rng(73)
    for i, (x, y, a) in enumerate(_random_poses(40, (800, 800), seed=74)):
        img = ls.scene((800, 800), [(x, y, a)], LAYERS, blur=1.0, noise=3.0, rng=rng,
                       occluders=[_occluder(x, y, a, i % 4)])
        hits = model.find(img, min_score=0.5)
        assert hits and np.hypot(hits[0].x - x, hits[0].y - y) < 0.2
