"""Camera model of the simulated cameras: machine mm around the optical axis <-> image pixels.

Forward model, for a point at machine-frame offset ``d`` (mm) from the camera's optical axis:

1. into camera axes: ``c = R(-rotation_deg) @ d`` (the camera is turned ``rotation_deg`` CCW
   seen from above);
2. ideal pixels: ``u = c_x / pixel_size_x``; ``v = -c_y / pixel_size_y`` for a down-looking
   camera (image y along machine -y), ``v = +c_y / pixel_size_y`` when ``mirror`` (an
   up-looking camera: image y along machine +y, so CCW from above shows CW on screen);
3. radial distortion about the principal point: ``(u, v) *= 1 + k1 * (u^2 + v^2) / r0^2``,
   ``r0`` = half the image width in pixels;
4. add the principal point, the image centre ``((width - 1) / 2, (height - 1) / 2)``.

Pixel convention as in DESIGN.md: pixel (0, 0)'s centre is (0.0, 0.0), x right, y down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class CameraModel:
    """Exact intrinsic/extrinsic model of one camera (the ground truth, not a calibration)."""

    width: int
    height: int
    pixel_size_x: float  # mm per pixel along image x
    pixel_size_y: float  # mm per pixel along image y
    rotation_deg: float = 0.0
    k1: float = 0.0
    mirror: bool = False

    @property
    def principal_point(self) -> tuple[float, float]:
        """Pixel coordinates of the optical axis."""
        return ((self.width - 1) / 2.0, (self.height - 1) / 2.0)

    @property
    def r0(self) -> float:
        """Distortion normalisation radius, px."""
        return self.width / 2.0

    def linear(self) -> np.ndarray:
        """2x2 matrix taking machine mm offsets to undistorted pixel offsets."""
        a = math.radians(self.rotation_deg)
        c, s = math.cos(a), math.sin(a)
        to_cam = np.array([[c, s], [-s, c]])  # R(-a)
        flip = 1.0 if self.mirror else -1.0
        scale = np.diag([1.0 / self.pixel_size_x, flip / self.pixel_size_y])
        return scale @ to_cam

    def to_pixel(self, offsets_mm: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of machine-frame offsets (..., 2) from the optical axis (mm)."""
        d = np.asarray(offsets_mm, dtype=np.float64)
        p = d @ self.linear().T
        if self.k1 != 0.0:
            r2 = (p[..., 0] ** 2 + p[..., 1] ** 2) / (self.r0 * self.r0)
            p = p * (1.0 + self.k1 * r2)[..., None]
        return p + np.array(self.principal_point)

    def to_machine(self, pixels: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`to_pixel`: machine offsets (mm) of pixel coordinates (..., 2)."""
        p = np.asarray(pixels, dtype=np.float64) - np.array(self.principal_point)
        if self.k1 != 0.0:
            rd = np.hypot(p[..., 0], p[..., 1]) / self.r0
            ru = rd.copy()
            for _ in range(30):  # Newton on ru * (1 + k1 ru^2) = rd
                f = ru * (1.0 + self.k1 * ru * ru) - rd
                ru = ru - f / (1.0 + 3.0 * self.k1 * ru * ru)
            with np.errstate(invalid="ignore", divide="ignore"):
                factor = np.where(rd > 0, ru / np.where(rd > 0, rd, 1.0), 1.0)
            p = p * factor[..., None]
        return p @ np.linalg.inv(self.linear()).T

    def to_dict(self) -> dict[str, Any]:
        """Exact parameters, for the truth file."""
        return {
            "width": self.width,
            "height": self.height,
            "pixel_size_x": self.pixel_size_x,
            "pixel_size_y": self.pixel_size_y,
            "rotation_deg": self.rotation_deg,
            "k1": self.k1,
            "distortion_r0_px": self.r0,
            "principal_point": list(self.principal_point),
            "mirror": self.mirror,
        }


def densify(polygon: np.ndarray, step: float) -> np.ndarray:
    """Closed polygon (N, 2) with extra vertices so that no edge is longer than ``step``.

    Used before a distorting map, so that straight edges come out curved as they should.
    """
    pts = np.asarray(polygon, dtype=np.float64)
    nxt = np.roll(pts, -1, axis=0)
    lengths = np.hypot(*(nxt - pts).T)
    counts = np.maximum(np.ceil(lengths / step).astype(np.int64), 1)
    if int(counts.max()) == 1:
        return pts
    ids = np.repeat(np.arange(len(pts)), counts)
    starts = np.cumsum(counts) - counts
    t = (np.arange(len(ids)) - starts[ids]) / counts[ids]
    return pts[ids] + (nxt - pts)[ids] * t[:, None]
