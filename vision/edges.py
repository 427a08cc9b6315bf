"""Edge extraction as in the LI-GHT paper: 5-tap gradients and Canny edges.

Gradients use the fourth-order central-difference mask ``[1/12, -8/12, 0, 8/12, -1/12]``
(paper §II.B A3): ``g(x) = (f(x-2) - 8 f(x-1) + 8 f(x+1) - f(x+2)) / 12``, applied in x and
in y. The result is in grey levels per pixel; x to the right, y down (image coordinates), so
a dark-to-bright step going down gives ``gy > 0``.

Canny edges (paper A1 / B2) are computed by ``cv2.Canny`` fed with these gradients (its
``dx, dy`` overload), so thinning and hysteresis see the same gradient as the voting.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

#: the paper's 5-tap derivative mask, as a correlation kernel over offsets -2..2
GRADIENT_MASK: np.ndarray = np.array([1.0, -8.0, 0.0, 8.0, -1.0], dtype=np.float32) / 12.0

# cv2.Canny takes int16 gradients: scale grey levels/px by this before rounding
_CANNY_SCALE = 16.0


def gradient(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """5-tap gradients (gx, gy) of a 2-D image, float32 grey levels per pixel.

    Borders are reflected (``BORDER_REFLECT_101``), so the outer two rows/columns are
    approximate.
    """
    src = image if image.dtype == np.float32 else image.astype(np.float32)
    kx = GRADIENT_MASK.reshape(1, 5)
    ky = GRADIENT_MASK.reshape(5, 1)
    gx = cv2.filter2D(src, cv2.CV_32F, kx, borderType=cv2.BORDER_REFLECT_101)
    gy = cv2.filter2D(src, cv2.CV_32F, ky, borderType=cv2.BORDER_REFLECT_101)
    return gx, gy


def magnitude(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Gradient magnitude, same units as the gradients."""
    return cv2.magnitude(gx, gy)


def noise_gradient_level(mag: np.ndarray) -> float:
    """Robust estimate of the gradient magnitude produced by noise alone (grey levels/px).

    For white noise the magnitude is Rayleigh distributed; its median is 1.18 sigma_g. Most
    pixels of a scene are flat, so the median magnitude is a fair noise estimate.
    """
    if mag.size == 0:
        return 0.0
    sub = (mag[::2, ::2] if mag.ndim == 2 else mag).ravel()
    k = sub.size // 2
    if sub.size % 2:
        median = float(np.partition(sub, k)[k])
    else:
        part = np.partition(sub, (k - 1, k))
        median = 0.5 * (float(part[k - 1]) + float(part[k]))
    return median / 1.1774


def canny(
    gx: np.ndarray, gy: np.ndarray, low: float, high: float
) -> np.ndarray:
    """Canny edge mask (bool, same shape) from precomputed gradients.

    ``low`` and ``high`` are hysteresis thresholds on the L2 gradient magnitude, in grey levels
    per pixel (the units of :func:`gradient`).
    """
    return _canny_u8(gx, gy, low, high) > 0


def _canny_u8(gx: np.ndarray, gy: np.ndarray, low: float, high: float) -> np.ndarray:
    """``cv2.Canny`` output (uint8, 255 on edges) for :func:`canny`'s arguments."""
    # scaled, rounded and saturated to int16 in one pass each (cv2 saturate_cast)
    dx = cv2.multiply(gx, _CANNY_SCALE, dtype=cv2.CV_16S)
    dy = cv2.multiply(gy, _CANNY_SCALE, dtype=cv2.CV_16S)
    lo = max(float(low), 1e-3) * _CANNY_SCALE
    hi = max(float(high), float(low), 1e-3) * _CANNY_SCALE
    out: np.ndarray = cv2.Canny(dx, dy, lo, hi, L2gradient=True)
    return out


@dataclass(frozen=True)
class EdgePoints:
    """Edge pixels and their gradients.

    ``x``, ``y``: pixel coordinates (float64, pixel centres); ``gx``, ``gy``: gradient in grey
    levels per pixel at those pixels. All four arrays have shape (N,).
    """

    x: np.ndarray
    y: np.ndarray
    gx: np.ndarray
    gy: np.ndarray

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @functools.cached_property
    def theta(self) -> np.ndarray:
        """Gradient direction ``atan2(gy, gx)`` in radians, image coordinates (y down)
        (computed once; do not modify)."""
        return np.arctan2(self.gy, self.gx)

    @functools.cached_property
    def pos(self) -> np.ndarray:
        """Positions as complex numbers ``x + i y``, shape (N,) (computed once; do not modify)."""
        return self.x + 1j * self.y

    @functools.cached_property
    def unit(self) -> np.ndarray:
        """Unit gradient as complex numbers ``(gx + i gy) / |g|``, shape (N,) (computed once;
        do not modify)."""
        g = self.gx + 1j * self.gy
        return g / np.maximum(np.abs(g), 1e-12)


def edge_points(
    gx: np.ndarray, gy: np.ndarray, low: float, high: float, border: int = 2
) -> EdgePoints:
    """Canny edge pixels with their gradients, ignoring ``border`` pixels at the image rim."""
    mask = _canny_u8(gx, gy, low, high)
    if border > 0:
        mask[:border, :] = 0
        mask[-border:, :] = 0
        mask[:, :border] = 0
        mask[:, -border:] = 0
    found = cv2.findNonZero(mask)  # (N, 1, 2) x, y in row-major order; None if empty
    xy = np.zeros((0, 2), np.int64) if found is None else found.reshape(-1, 2).astype(np.int64)
    xs, ys = xy[:, 0], xy[:, 1]
    return EdgePoints(
        x=xs.astype(np.float64),
        y=ys.astype(np.float64),
        gx=gx[ys, xs].astype(np.float64),
        gy=gy[ys, xs].astype(np.float64),
    )


def canny_image(image: np.ndarray, low: float, high: float) -> np.ndarray:
    """Canny edge mask of a 2-D image using the paper's 5-tap gradient (convenience)."""
    gx, gy = gradient(image)
    return canny(gx, gy, low, high)
