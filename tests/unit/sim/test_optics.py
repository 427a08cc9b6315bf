"""Camera model: axes, rotation, scale per axis, mirror, distortion and its inverse."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.optics import CameraModel, densify


def test_nominal_down_looking_axes() -> None:
    cam = CameraModel(800, 800, 0.005, 0.005)
    pp = np.array(cam.principal_point)
    assert np.allclose(cam.to_pixel(np.array([0.0, 0.0])), pp)
    assert np.allclose(cam.to_pixel(np.array([0.5, 0.0])), pp + np.array([100.0, 0.0]))
    assert np.allclose(cam.to_pixel(np.array([0.0, 0.5])), pp + np.array([0.0, -100.0]))  # image up


def test_mirrored_up_looking_axes() -> None:
    cam = CameraModel(640, 640, 0.005, 0.005, mirror=True)
    pp = np.array(cam.principal_point)
    assert np.allclose(cam.to_pixel(np.array([0.5, 0.0])), pp + np.array([100.0, 0.0]))
    assert np.allclose(cam.to_pixel(np.array([0.0, 0.5])), pp + np.array([0.0, 100.0]))


def test_rotation_and_scale_per_axis() -> None:
    cam = CameraModel(800, 800, 0.0051, 0.0049, rotation_deg=3.0)
    a = math.radians(3.0)
    along_x = np.array([math.cos(a), math.sin(a)])  # the camera's own x axis, 1 mm
    along_y = np.array([-math.sin(a), math.cos(a)])
    pp = np.array(cam.principal_point)
    assert np.allclose(cam.to_pixel(along_x) - pp, [1 / 0.0051, 0.0])
    assert np.allclose(cam.to_pixel(along_y) - pp, [0.0, -1 / 0.0049])


def test_radial_distortion_and_inverse() -> None:
    cam = CameraModel(800, 800, 0.005, 0.005, rotation_deg=-0.7, k1=0.002, mirror=False)
    plain = CameraModel(800, 800, 0.005, 0.005, rotation_deg=-0.7)
    pts = np.array([[1.9, 1.9], [-1.5, 0.3], [0.0, 0.0], [0.2, -1.95]])
    undist = plain.to_pixel(pts) - np.array(plain.principal_point)
    r2 = (undist**2).sum(axis=1) / 400.0**2
    expected = undist * (1 + 0.002 * r2)[:, None] + np.array(cam.principal_point)
    assert np.allclose(cam.to_pixel(pts), expected, atol=1e-12)
    corner_shift = np.hypot(*(cam.to_pixel(pts[0]) - plain.to_pixel(pts[0])))
    assert corner_shift > 1.0  # well visible at the corner
    assert np.allclose(cam.to_machine(cam.to_pixel(pts)), pts, atol=1e-12)


@pytest.mark.parametrize("mirror", [False, True])
def test_to_machine_inverts_to_pixel(mirror: bool) -> None:
    cam = CameraModel(640, 480, 0.0052, 0.0048, rotation_deg=1.2, k1=-0.003, mirror=mirror)
    rng = np.random.default_rng(0)
    pixels = rng.uniform(0, 479, (50, 2))
    assert np.allclose(cam.to_pixel(cam.to_machine(pixels)), pixels, atol=1e-9)


def test_densify_bounds_edge_length_and_keeps_vertices() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    dense = densify(square, 0.08)
    edges = np.hypot(*(np.roll(dense, -1, axis=0) - dense).T)
    assert edges.max() <= 0.08 + 1e-12
    for corner in square:
        assert np.min(np.hypot(*(dense - corner).T)) < 1e-12
