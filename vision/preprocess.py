"""Input checks and the paper's preprocessing (§2): grey closing, Otsu threshold, binary opening.

Pixel convention as in :mod:`vision`: pixel (0, 0)'s centre is (0.0, 0.0), x right, y down.
"""

from __future__ import annotations

import cv2
import numpy as np

from vision.errors import VisionInputError


class ImageShapeError(VisionInputError):
    """An image argument is not a non-empty, finite, real 2-D array."""


class ImageSizeMismatchError(VisionInputError):
    """Two images that must have the same size (h, w) do not."""


def as_grey(image: object, name: str = "image") -> np.ndarray:
    """Return ``image`` as a float64 2-D array, or raise :class:`ImageShapeError` naming it."""
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise ImageShapeError(f"{name} must be a 2-D grey image, got shape {arr.shape}")
    if arr.size == 0:
        raise ImageShapeError(f"{name} is empty (shape {arr.shape})")
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.number):
        raise ImageShapeError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    if np.iscomplexobj(arr):
        raise ImageShapeError(f"{name} must be real, got dtype {arr.dtype}")
    out = arr.astype(np.float64, copy=False)
    if not np.all(np.isfinite(out)):
        raise ImageShapeError(f"{name} contains NaN or infinite values")
    return out


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Round and clip a grey image to uint8 (uint8 input is returned unchanged)."""
    if image.dtype == np.uint8:
        return image
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def preprocess(image: np.ndarray, invert: bool = False) -> np.ndarray:
    """Binary foreground mask (uint8 0/1) of bright objects, following the paper's §2.

    1. grey closing with a 3x3 square element (fills dim details, suppresses dark noise);
    2. automatic (Otsu) threshold;
    3. binary opening with a 2x2 square element (removes one-pixel burrs on the outlines).

    ``invert`` segments dark objects on a bright background instead.
    """
    grey = to_uint8(as_grey(image))
    if invert:
        grey = 255 - grey
    closed = cv2.morphologyEx(grey, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    if int(closed.max()) == int(closed.min()):
        return np.zeros(closed.shape, np.uint8)
    _, binary = cv2.threshold(closed, 0, 1, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    return cv2.morphologyEx(binary, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
