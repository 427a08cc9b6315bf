"""Harris corners at pixel level, as in the paper's §4.

Steps: 3x3 Prewitt gradients I_x, I_y; products I_x^2, I_y^2, I_x I_y weighted by a 9x9
Gaussian window; response R = det M - 0.04 trace(M)^2; threshold; 3x3 non-maximum suppression.

The paper's eq. (14) writes det M = AC - B^2 with A = I_x^2 (x) w, B = I_y^2 (x) w and
C = I_x I_y (x) w (its eq. 13); with those names the determinant of M = [[A, C], [C, B]] is
AB - C^2 and the trace A + B, which is what is computed here (eq. 14's letters are swapped).
"""

from __future__ import annotations

import cv2
import numpy as np

from vision.errors import VisionInputError
from vision.preprocess import as_grey

PREWITT_X = np.array([[-1.0, 0.0, 1.0]] * 3)
HARRIS_ALPHA = 0.04
WINDOW_SIZE = 9
WINDOW_SIGMA = 1.5  # px; +-3 sigma nearly fills the 9x9 window
# R of an ideal corner is ~0.2 x trace^2; a straight edge has R = -alpha x trace^2 < 0
MIN_CORNERNESS = 0.005


def harris_response(image: np.ndarray, alpha: float = HARRIS_ALPHA) -> np.ndarray:
    """Harris response R (h, w) float64 of a grey image (grey levels^4 units)."""
    return _response_and_trace(image, alpha)[0]


def _response_and_trace(image: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    grey = as_grey(image)
    ix = cv2.filter2D(grey, cv2.CV_64F, PREWITT_X, borderType=cv2.BORDER_REPLICATE)
    iy = cv2.filter2D(grey, cv2.CV_64F, PREWITT_X.T, borderType=cv2.BORDER_REPLICATE)
    win = (WINDOW_SIZE, WINDOW_SIZE)

    def weigh(p: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(p, win, WINDOW_SIGMA, borderType=cv2.BORDER_REPLICATE)

    a = weigh(ix * ix)
    b = weigh(iy * iy)
    c = weigh(ix * iy)
    return a * b - c * c - alpha * (a + b) ** 2, a + b


def harris_corners(
    image: np.ndarray,
    threshold: float = 0.05,
    relative: bool = True,
    border: int = 0,
) -> np.ndarray:
    """Pixel-level Harris corners (N, 2) float64 (x, y), strongest first.

    A pixel is a corner when its response R exceeds the threshold and is the maximum of its
    3x3 neighbourhood. ``threshold`` is a fraction of the image's largest response when
    ``relative`` (default 0.05), else an absolute response. Corners closer than ``border``
    pixels to the image edge are dropped (use 3 before a 7x7 Zernike refinement). Responses
    below ``MIN_CORNERNESS`` x (largest trace)^2 never count, so an image with edges but no
    corner (R <= 0 there up to rounding) has none.
    """
    if relative and not 0.0 < threshold < 1.0:
        raise VisionInputError(f"relative threshold must be in (0, 1), got {threshold}")
    if border < 0:
        raise VisionInputError(f"border must be >= 0, got {border}")
    response, trace = _response_and_trace(image, HARRIS_ALPHA)
    top = float(response.max())
    floor = MIN_CORNERNESS * float(trace.max()) ** 2
    if top <= floor:
        return np.zeros((0, 2), dtype=np.float64)
    level = max(threshold * top if relative else threshold, floor)
    peak = cv2.dilate(response, np.ones((3, 3), np.uint8))
    keep = (response >= peak) & (response > level)
    if border:
        keep[:border], keep[-border:] = False, False
        keep[:, :border], keep[:, -border:] = False, False
    ys, xs = np.nonzero(keep)
    order = np.argsort(-response[ys, xs], kind="stable")
    found = np.stack([xs[order], ys[order]], axis=1).astype(np.float64)
    return _drop_ties(found)


def _drop_ties(corners: np.ndarray, radius: float = 2.0) -> np.ndarray:
    """Keep the first (strongest) of corners closer than ``radius`` px (plateaus of equal R)."""
    kept: list[int] = []
    for i in range(len(corners)):
        if kept and np.min(np.hypot(*(corners[kept] - corners[i]).T)) < radius:
            continue
        kept.append(i)
    return corners[kept]
