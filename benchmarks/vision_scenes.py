"""Benchmark scenes: exact area-coverage rendering of a synthetic die (locator benchmark).

Rendering uses ``sim.raster`` (exact polygon area coverage per pixel: an edge placed at
x = 100.3 really sits there), the same code as the simulated cameras and the test scenes.
The die is the one the unit tests use: a 180 px body with pads, an off-centre logo and a
corner dot, so its angle is unique over 360 degrees.

Pixel (0, 0)'s centre is (0.0, 0.0), x right, y down; angles in degrees counter-clockwise on
screen (``cv2.getRotationMatrix2D``'s sense).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from sim.raster import render

Layers = list[tuple[np.ndarray, float]]
BACKGROUND = 40.0


def rectangle(width: float, height: float, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    """Corners (4, 2) of a width x height rectangle centred on (cx, cy)."""
    w, h = width / 2.0, height / 2.0
    return np.array([[cx - w, cy - h], [cx + w, cy - h], [cx + w, cy + h], [cx - w, cy + h]])


def circle(radius: float, cx: float, cy: float, n: int = 240) -> np.ndarray:
    """Polygon (n, 2) approximating a circle."""
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.stack([cx + radius * np.cos(t), cy + radius * np.sin(t)], axis=1)


def place(points: np.ndarray, x: float, y: float, angle_deg: float) -> np.ndarray:
    """Model points (N, 2) about their origin moved to pose (x, y, angle)."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return points @ np.array([[c, s], [-s, c]]).T + np.array([x, y])


def die_layers() -> Layers:
    """The 180 px benchmark die: body, pads, logo block and a corner dot."""
    layers: Layers = [(rectangle(180, 180), 170.0)]
    for i in range(5):
        layers.append((rectangle(18, 14, -60 + 30 * i, -72), 230.0))
        layers.append((rectangle(18, 14, -60 + 30 * i, 72), 230.0))
    for cy in (-25.0, 25.0):
        layers.append((rectangle(14, 18, -72, cy), 230.0))
    layers.append((rectangle(56, 26, 20, 10), 100.0))
    layers.append((circle(8, 55, -40), 240.0))
    return layers


def template(layers: Layers, canvas: int = 220, blur: float = 0.8) -> np.ndarray:
    """The die at angle 0 centred on a ``canvas`` px square (origin = canvas centre)."""
    c = (canvas - 1) / 2.0
    img = render((canvas, canvas), [(place(p, c, c, 0.0), v) for p, v in layers], BACKGROUND)
    return _to_uint8(_blur(img, blur))


def occluder(x: float, y: float, angle: float, corner: int) -> tuple[np.ndarray, float]:
    """A grey block hiding one quarter (a 90x90 corner) of a die at pose (x, y, angle)."""
    sx, sy = [(-1, -1), (1, -1), (1, 1), (-1, 1)][corner % 4]
    return place(rectangle(92, 92, 45 * sx, 45 * sy), x, y, angle), 70.0


def scene(
    shape: tuple[int, int],
    dies: Sequence[tuple[float, float, float]],
    layers: Layers,
    rng: np.random.Generator,
    *,
    blur: float = 0.8,
    noise: float = 0.0,
    gain: float = 1.0,
    gradient: float = 0.0,
    occluders: Sequence[tuple[np.ndarray, float]] = (),
) -> np.ndarray:
    """Dies at poses (x, y, angle), occluders, blur, gain and x-ramp, noise; uint8."""
    all_layers: Layers = [(place(p, x, y, a), v) for x, y, a in dies for p, v in layers]
    all_layers.extend(occluders)
    img = _blur(render(shape, all_layers, BACKGROUND), blur)
    w = shape[1]
    ramp = 1.0 + gradient * (np.arange(w) / max(w - 1, 1) - 0.5)
    img = img * gain * ramp[None, :]
    if noise > 0:
        img = img + rng.normal(0.0, noise, img.shape)
    return _to_uint8(img)


def _blur(image: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0:
        return image
    return cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma,
                            borderType=cv2.BORDER_REPLICATE)


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
