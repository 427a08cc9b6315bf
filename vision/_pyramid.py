"""Gaussian image pyramids and the coordinate map between levels.

``cv2.pyrDown`` smooths with the 5x5 binomial kernel and keeps every second pixel starting at
pixel 0, so pixel i of level l+1 is centred on pixel 2i of level l: a point x (pixels, pixel
centres at integers) at level 0 is at ``x / 2**l`` at level l. No half-pixel offset.
"""

from __future__ import annotations

import cv2
import numpy as np


def build(image: np.ndarray, levels: int) -> list[np.ndarray]:
    """Levels 0..``levels`` of the pyramid of a 2-D image (level 0 is ``image`` itself)."""
    out = [image]
    for _ in range(levels):
        out.append(cv2.pyrDown(out[-1]))
    return out


def scale(level: int) -> float:
    """Factor from level-0 pixels to level-``level`` pixels (``2 ** -level``)."""
    return float(2.0 ** -level)


def choose_level(
    template_shape: tuple[int, int], min_size: float = 40.0, max_level: int = 4
) -> int:
    """Coarsest level at which the template's smaller side is still >= ``min_size`` px."""
    side = float(min(template_shape))
    level = 0
    while level < max_level and side / 2.0 ** (level + 1) >= min_size:
        level += 1
    return level
