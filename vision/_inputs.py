"""Validation of images, templates and search parameters for the chip locators.

Colour images are refused, not converted: the locators cannot know the channel order. Convert
with ``cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)`` first.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from vision.errors import VisionInputError


class ImageShapeError(VisionInputError):
    """The array is not a 2-D image (wrong number of dimensions, or empty)."""


class ColourImageError(ImageShapeError):
    """A colour (H, W, 3|4) image was given where a grey image is required."""


class EmptyImageError(ImageShapeError):
    """The image or template has no pixels."""


class ImageDtypeError(VisionInputError):
    """The image is not ``uint8``."""


class TemplateTooLargeError(VisionInputError):
    """The template (or its search region) does not fit in the image."""


class NoEdgesError(VisionInputError):
    """The template has no usable edges, so there is nothing to match."""


class SearchParameterError(VisionInputError):
    """A search parameter (max_matches, min_score, angle_range, roi, origin) is invalid."""


def grey_image(image: Any, name: str) -> np.ndarray:
    """Return ``image`` as a C-contiguous 2-D uint8 array, or raise a VisionInputError."""
    if not isinstance(image, np.ndarray):
        raise ImageShapeError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.ndim == 3 and image.shape[2] in (3, 4):
        raise ColourImageError(
            f"{name} is a colour image of shape {image.shape}; convert it to grey first "
            "(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))"
        )
    if image.ndim != 2:
        raise ImageShapeError(f"{name} must be a 2-D array, got shape {image.shape}")
    if image.size == 0:
        raise EmptyImageError(f"{name} is empty (shape {image.shape})")
    if image.dtype != np.uint8:
        raise ImageDtypeError(f"{name} must be uint8, got dtype {image.dtype}")
    return np.ascontiguousarray(image)


def origin_point(origin: Sequence[float] | None, shape: tuple[int, int]) -> tuple[float, float]:
    """Template origin (x, y) in template pixels; default is the centre ((w-1)/2, (h-1)/2)."""
    h, w = shape
    if origin is None:
        return (w - 1) / 2.0, (h - 1) / 2.0
    try:
        ox, oy = (float(v) for v in origin)
    except (TypeError, ValueError) as exc:
        raise SearchParameterError(f"origin must be (x, y), got {origin!r}") from exc
    if not (math.isfinite(ox) and math.isfinite(oy)):
        raise SearchParameterError(f"origin must be finite, got {origin!r}")
    return ox, oy


def check_max_matches(max_matches: Any) -> int:
    """``max_matches`` as a positive int."""
    if isinstance(max_matches, bool) or not isinstance(max_matches, int | np.integer):
        raise SearchParameterError(f"max_matches must be an int >= 1, got {max_matches!r}")
    if max_matches < 1:
        raise SearchParameterError(f"max_matches must be >= 1, got {max_matches}")
    return int(max_matches)


def check_min_score(min_score: Any) -> float:
    """``min_score`` as a float in [0, 1]."""
    try:
        value = float(min_score)
    except (TypeError, ValueError) as exc:
        raise SearchParameterError(
            f"min_score must be a number in [0, 1], got {min_score!r}"
        ) from exc
    if not 0.0 <= value <= 1.0:
        raise SearchParameterError(f"min_score must be in [0, 1], got {value}")
    return value


def check_option(name: str, value: Any, low: float, high: float, *,
                 include_low: bool = False) -> float:
    """A locator option ``name`` as a float in (``low``, ``high``] (``include_low``:
    [``low``, ``high``]); SearchParameterError naming it otherwise (a bool is not a number)."""
    number = isinstance(value, int | float | np.integer | np.floating) and \
        not isinstance(value, bool)
    inside = number and (low <= value if include_low else low < value) and value <= high
    if not inside:
        bounds = f"[{low:g}, {high:g}]" if include_low else f"({low:g}, {high:g}]"
        raise SearchParameterError(f"{name} must be in {bounds}, got {value!r}")
    return float(value)


def check_angle_range(angle_range: Any) -> tuple[float, float] | None:
    """``angle_range`` (lo, hi) in degrees CCW, as (start, width) with width in (0, 360].

    ``None`` or a span of 360 degrees or more means the full circle. The range runs
    counter-clockwise from ``lo`` to ``hi``, so (170, -170) is the 20 degree span across 180.
    """
    if angle_range is None:
        return None
    try:
        lo, hi = (float(v) for v in angle_range)
    except (TypeError, ValueError) as exc:
        raise SearchParameterError(
            f"angle_range must be (lo, hi) degrees, got {angle_range!r}"
        ) from exc
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise SearchParameterError(f"angle_range must be finite, got {angle_range!r}")
    if hi - lo >= 360.0:
        return None
    width = (hi - lo) % 360.0
    if hi < lo and width == 0.0:
        raise SearchParameterError(f"angle_range {angle_range!r} is empty")
    return lo, width


def check_roi(roi: Any, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """``roi`` (x, y, w, h) in whole pixels, clipped to the image; raises if nothing remains."""
    h_img, w_img = shape
    if roi is None:
        return 0, 0, w_img, h_img
    try:
        x, y, w, h = (int(v) for v in roi)
    except (TypeError, ValueError) as exc:
        raise SearchParameterError(f"roi must be (x, y, w, h) ints, got {roi!r}") from exc
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + w, w_img), min(y + h, h_img)
    if w <= 0 or h <= 0 or x1 <= x0 or y1 <= y0:
        raise SearchParameterError(f"roi {roi!r} does not overlap the {w_img}x{h_img} image")
    return x0, y0, x1 - x0, y1 - y0
