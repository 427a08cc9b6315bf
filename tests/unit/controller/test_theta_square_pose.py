"""The die outline's angle (``square_pose``) is free of the sub-pixel phase pull (issue 11).

The up-looking camera's reference die is measured once, by its outline, and every later die
is measured against it, so that one reading's angle error is a theta bias of the whole job.
A level crossing on interpolated profile samples is pulled towards pixel centres by an amount
that depends on the edge's sub-pixel phase; along a side a few tenths of a degree off the
pixel axes the phase hardly changes, the pull turns the side, and the die read 0.05-0.1 deg
off (0.082 deg on the ideal machine, seed 1). The images here are exact area coverage
(:func:`sim.raster.coverage`) blurred like the simulator's cameras.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from controller.die_vision import TeachError, square_pose
from sim.raster import coverage

SIDE_PX = 180.0
LOW, HIGH = 50.0, 156.0  # nozzle body behind a die's backside (bottom camera levels)


def _square(angle_deg: float, centre: tuple[float, float], blur: float, noise: float,
            rng: np.random.Generator, shape: tuple[int, int] = (300, 300)) -> np.ndarray:
    """A square die of SIDE_PX at ``angle_deg`` (CCW on screen) about ``centre`` (px)."""
    h = SIDE_PX / 2.0
    a = math.radians(angle_deg)
    turn = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]]) @ turn.T + np.asarray(centre)
    img = (LOW + (HIGH - LOW) * coverage(shape, corners)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), blur)
    if noise:
        img = img + rng.normal(0.0, noise, img.shape).astype(np.float32)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _fold(a: float) -> float:
    return (a + 45.0) % 90.0 - 45.0


def _errors(n: int, blur: float, noise: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    angle_err, centre_err = [], []
    for _ in range(n):
        angle = float(rng.uniform(-2.0, 2.0))
        centre = (149.5 + float(rng.uniform(-1, 1)), 149.5 + float(rng.uniform(-1, 1)))
        u, v, found = square_pose(_square(angle, centre, blur, noise, rng), SIDE_PX)
        angle_err.append(_fold(found - angle))
        centre_err.append(math.hypot(u - centre[0], v - centre[1]))
    return np.array(angle_err), np.array(centre_err)


def test_outline_angle_has_no_phase_pull_without_noise() -> None:
    # the level-crossing refinement: max 0.079 deg, sigma 0.031 deg on these 24 dies
    angle_err, centre_err = _errors(24, blur=0.6, noise=0.0, seed=5)
    assert np.abs(angle_err).max() < 0.005
    assert centre_err.max() < 0.01


@pytest.mark.parametrize("blur", [0.6, 1.5])
def test_outline_angle_with_camera_noise(blur: float) -> None:
    # noise 1.5 grey levels on a 106-level step, as the simulated up-looking camera;
    # the level-crossing refinement: sigma 0.018 deg, max 0.056 deg
    angle_err, centre_err = _errors(24, blur=blur, noise=1.5, seed=7)
    assert float(np.std(angle_err)) < 0.005
    assert np.abs(angle_err).max() < 0.012
    assert abs(float(np.mean(angle_err))) < 0.003
    assert centre_err.max() < 0.02


def test_an_upright_die_is_read_upright() -> None:
    rng = np.random.default_rng(1)
    u, v, angle = square_pose(_square(0.0, (149.5, 149.5), 0.6, 0.0, rng), SIDE_PX)
    assert abs(angle) < 1e-3
    assert abs(u - 149.5) < 1e-3 and abs(v - 149.5) < 1e-3


def test_a_side_too_near_the_frames_edge_is_an_error_not_a_rough_angle() -> None:
    # the right side 5 px inside the frame: its integration windows and plateaus reach past
    # the edge. The rough side (level crossings, phase-pulled) was returned silently before,
    # and this die read 0.025 deg off; now the caller is told and takes its fallback (the
    # reference registration, LI-GHT's angle)
    rng = np.random.default_rng(3)
    image = _square(0.4, (205.0 - SIDE_PX / 2.0, 149.5), 0.6, 0.0, rng, shape=(300, 210))
    with pytest.raises(TeachError, match="frame's edge"):
        square_pose(image, SIDE_PX, (205.0 - SIDE_PX / 2.0, 149.5))
    # the same die with room around it is measured
    u, _, angle = square_pose(_square(0.4, (149.5, 149.5), 0.6, 0.0, rng), SIDE_PX)
    assert abs(_fold(angle - 0.4)) < 0.005 and abs(u - 149.5) < 0.01


def _on_nozzle_body(dx: float, angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """The die ``dx`` px right of the centre of a 120 px radius nozzle body (level 55 on a
    black 8), so that beyond its right side the body shows in the middle and black at both
    ends, the rim's blurred edge in between; blur 0.6 px, noise 1 grey level."""
    shape, c = (320, 340), np.array([150.0, 160.0])
    t = np.linspace(0.0, 2.0 * np.pi, 721)[:-1]
    body = coverage(shape, np.stack([c[0] + 120.0 * np.cos(t), c[1] + 120.0 * np.sin(t)], 1))
    h, a = SIDE_PX / 2.0, math.radians(angle_deg)
    turn = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    die = coverage(shape, np.array([[-h, -h], [h, -h], [h, h], [-h, h]]) @ turn.T
                   + c + np.array([dx, 0.0]))
    img = (8.0 + 47.0 * body) * (1.0 - die) + HIGH * die
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.6)
    img = img + rng.normal(0.0, 1.0, img.shape).astype(np.float32)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def test_a_side_with_the_nozzle_body_beyond_its_middle_only_is_measured() -> None:
    # neither the body's level nor black is beyond most of that side's rows, so a level
    # started from the rows' median sat on the rim between them and no row was on it
    # (dx 20: a TeachError on the first die of an ideal-machine job); before that, one line
    # for the whole side turned it
    rng = np.random.default_rng(4)
    for dx in np.arange(18.0, 44.0, 2.0):
        image = _on_nozzle_body(float(dx), 0.3, rng)
        _, _, angle = square_pose(image, SIDE_PX, (150.0 + float(dx), 160.0))
        assert abs(_fold(angle - 0.3)) < 0.01, (dx, angle)
