"""Synthetic test scenes with exact sub-pixel ground truth.

Shapes are vector polygons in image pixels (pixel (0, 0)'s centre is (0.0, 0.0), x right,
y down). They are rasterised by exact area coverage (``sim.raster``, the same code the
simulated cameras use), so an edge placed at x = 100.3 really sits there.

Poses follow the vision convention: angle in degrees, counter-clockwise on screen, the same
rotation as ``cv2.getRotationMatrix2D(centre, angle, 1)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from sim import raster


def rotation(angle_deg: float) -> np.ndarray:
    """2x2 matrix rotating (dx, dy) counter-clockwise on screen by ``angle_deg`` (y down)."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, s], [-s, c]])


def place(points: np.ndarray, x: float, y: float, angle_deg: float) -> np.ndarray:
    """Move model points (N, 2), given about their own origin, to pose (x, y, angle)."""
    pts = np.asarray(points, dtype=np.float64)
    return pts @ rotation(angle_deg).T + np.array([x, y])


def rectangle(width: float, height: float) -> np.ndarray:
    """Corners (4, 2) of a width x height rectangle centred on the origin."""
    w, h = width / 2.0, height / 2.0
    return np.array([[-w, -h], [w, -h], [w, h], [-w, h]], dtype=np.float64)


def circle(radius: float, centre: tuple[float, float] = (0.0, 0.0), n: int = 720) -> np.ndarray:
    """Polygon (n, 2) approximating a circle; n = 720 keeps the chord error < 1e-4 r."""
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.stack([centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t)], axis=1)


def render(
    shape: tuple[int, int],
    layers: Sequence[tuple[np.ndarray, float]],
    background: float = 0.0,
) -> np.ndarray:
    """Rasterise polygons by exact area coverage into a float64 image of ``shape`` (h, w).

    ``layers`` are (polygon (N, 2) in pixels, grey level), painted in order, later ones on top.
    """
    return raster.render(shape, layers, background)


def blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of standard deviation ``sigma`` px (no-op for sigma <= 0)."""
    if sigma <= 0:
        return image
    return cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma,
                            borderType=cv2.BORDER_REPLICATE)


def light(image: np.ndarray, gain: float = 1.0, gradient: float = 0.0) -> np.ndarray:
    """Apply a gain and a linear illumination ramp: ``gradient`` is the gain change across x."""
    w = image.shape[1]
    ramp = 1.0 + gradient * (np.arange(w) / max(w - 1, 1) - 0.5)
    return image * gain * ramp[None, :]


def noise(image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Add white Gaussian noise of ``sigma`` grey levels."""
    if sigma <= 0:
        return image
    return image + rng.normal(0.0, sigma, image.shape)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Round and clip to an 8-bit image."""
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
