"""Flat-field (shading) correction: a camera's relative gain per pixel, divided out of frames.

A lens's vignetting and the sensor's PRNU multiply the scene by a gain that is the same in
every frame. Measured once from frames of a uniform, evenly lit target (a white tile, a blank
wafer tape), it is divided out, as machine-vision systems do before measuring::

    gain      = (mean flat frame - dark) / its mean over the frame      (mean 1)
    corrected = (image - dark) / gain                                    (grey levels)

``dark`` is the mean of frames taken with the light off or the lens capped (the sensor's
black level), or 0.

Two kinds of gain (``order`` of :meth:`FlatField.from_frames`):

* ``None``: per pixel. It also takes out the PRNU and the target's own flaws, but carries
  the flat frames' temporal noise, ``sigma / (level sqrt(N))`` relative, into every corrected
  frame: take ``N`` >= 16 frames near the top of the range.
* an int ``k``: a 2-D polynomial of total degree ``k`` fitted to the mean flat frame, which
  holds the vignetting only (smooth), and no pixel's noise.

Pixel convention as in :mod:`vision`: pixel (0, 0)'s centre is (0.0, 0.0), x right, y down.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vision.errors import VisionInputError
from vision.preprocess import ImageShapeError, ImageSizeMismatchError, as_grey

#: the mean flat frame must be at least this far above the dark level, grey levels
MIN_FLAT_LEVEL = 20.0
#: a gain below this (relative to the frame's mean) is a dead, shadowed or dusty pixel
MIN_GAIN = 0.2
#: more than this fraction of a flat frame's pixels at the top of an integer range saturates
MAX_SATURATED = 1e-3
#: highest polynomial degree of a smooth gain
MAX_ORDER = 8
#: a per-pixel gain this far (relative) from its smooth fall-off marks a pixel of structure
STRUCTURE_STEP = 0.1
#: more than this fraction of such pixels: the target was not uniform
MAX_STRUCTURE = 0.01
#: degree of the smooth fall-off the structure check compares with
STRUCTURE_ORDER = 4


class FlatFieldError(VisionInputError):
    """Flat or dark frames that cannot give a gain: none, too dark, saturated, of a target
    that is not uniform, or with pixels whose gain is too low to divide by."""


def _stack(frames: Sequence[object], what: str) -> np.ndarray:
    """The frames as a float64 (N, h, w) array; typed errors naming ``what``."""
    if isinstance(frames, np.ndarray) and frames.ndim == 2:
        frames = [frames]
    items = list(frames)
    if not items:
        raise FlatFieldError(f"{what}: no frames given")
    out: list[np.ndarray] = []
    for k, frame in enumerate(items):
        arr = np.asarray(frame)
        grey = as_grey(arr, f"{what}[{k}]")
        if out and grey.shape != out[0].shape:
            raise ImageSizeMismatchError(
                f"{what}[{k}] has shape {grey.shape}, {what}[0] has {out[0].shape}")
        if np.issubdtype(arr.dtype, np.integer):
            top = np.iinfo(arr.dtype).max
            saturated = int(np.count_nonzero(arr >= top))
            if saturated > MAX_SATURATED * arr.size:
                raise FlatFieldError(
                    f"{what}[{k}]: {saturated} of {arr.size} pixels at {top} (saturated); "
                    f"lower the light or the exposure")
        out.append(grey)
    return np.stack(out)


def _polynomial(image: np.ndarray, order: int) -> np.ndarray:
    """Least-squares 2-D polynomial of total degree ``order`` through ``image`` (fitted on
    a grid of at most ~40 000 of its pixels, evaluated on all)."""
    h, w = image.shape
    yy, xx = np.mgrid[0:h, 0:w]
    u = (2.0 * xx - (w - 1)) / max(w - 1, 1)  # -1 .. 1 across the frame
    v = (2.0 * yy - (h - 1)) / max(h - 1, 1)
    terms = np.stack([u**i * v**j for i in range(order + 1) for j in range(order + 1 - i)])
    step = max(1, int(np.sqrt(h * w / 40_000.0)))
    fit = terms[:, ::step, ::step].reshape(len(terms), -1).T
    coef = np.linalg.lstsq(fit, image[::step, ::step].ravel(), rcond=None)[0]
    return np.asarray(np.tensordot(coef, terms, axes=1))


@dataclass(frozen=True, eq=False)
class FlatField:
    """A camera's relative gain ``gain`` (float64 (h, w), mean 1) and its black level
    ``dark`` (float64 (h, w), grey levels)."""

    gain: np.ndarray
    dark: np.ndarray

    @classmethod
    def from_frames(cls, frames: Sequence[object], dark_frames: Sequence[object] | None = None,
                    *, order: int | None = None) -> FlatField:
        """The flat field from ``frames`` of a uniform target (2-D grey images, one size),
        less the mean of ``dark_frames`` (or 0); per pixel, or a polynomial of degree
        ``order`` (0 .. :data:`MAX_ORDER`). Raises :class:`FlatFieldError` on frames that
        are too dark or saturated, of a target that is not uniform (more than
        :data:`MAX_STRUCTURE` of the pixels :data:`STRUCTURE_STEP` off a smooth fall-off), or
        with dead pixels."""
        if order is not None and (isinstance(order, bool) or not isinstance(order, int)
                                  or not 0 <= order <= MAX_ORDER):
            raise FlatFieldError(f"order must be None or an int 0..{MAX_ORDER}, got {order!r}")
        flat = _stack(frames, "frames").mean(0)
        dark = np.zeros_like(flat)
        if dark_frames is not None:
            dark = _stack(dark_frames, "dark_frames").mean(0)
            if dark.shape != flat.shape:
                raise ImageSizeMismatchError(
                    f"dark_frames have shape {dark.shape}, frames have {flat.shape}")
        signal = flat - dark
        level = float(signal.mean())
        if level < MIN_FLAT_LEVEL:
            raise FlatFieldError(f"frames: mean {level:.1f} grey levels above dark; a flat "
                                 f"needs >= {MIN_FLAT_LEVEL:g} (more light or exposure)")
        relative = signal / level
        low = int(np.count_nonzero(relative < MIN_GAIN))
        if low:
            y, x = np.unravel_index(int(np.argmin(relative)), relative.shape)
            raise FlatFieldError(f"frames: {low} pixels with a gain below {MIN_GAIN:g} of the "
                                 f"mean (lowest at x={x}, y={y}): dead, shadowed or dirty")
        check = _polynomial(signal, max(STRUCTURE_ORDER, order or 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            off = int(np.count_nonzero(~(np.abs(signal / check - 1.0) <= STRUCTURE_STEP)))
        if off > MAX_STRUCTURE * signal.size:
            raise FlatFieldError(
                f"frames: {off} of {signal.size} pixels differ from a smooth fall-off by more "
                f"than {100 * STRUCTURE_STEP:g} %: the target is not uniform (a mark, an "
                f"edge or a shadow in view)")
        if order is None:
            return cls(relative, dark)
        gain = check if order >= STRUCTURE_ORDER else _polynomial(signal, order)
        return cls(gain / float(gain.mean()), dark)

    @property
    def shape(self) -> tuple[int, int]:
        """(h, w) of the frames this flat field corrects."""
        return (int(self.gain.shape[0]), int(self.gain.shape[1]))

    def correct(self, image: object) -> np.ndarray:
        """``(image - dark) / gain`` as float64 grey levels; ``image`` must be
        :attr:`shape`."""
        grey = as_grey(image)
        self._check(grey.shape)
        return np.asarray((grey - self.dark) / self.gain)

    def correct_mono8(self, image: np.ndarray) -> np.ndarray:
        """The same for a camera's uint8 frame, in float32 and rounded back to uint8 (clipped
        to 0..255): ~1 ms for 800 x 800 px against ~3 ms for :meth:`correct`."""
        arr = np.asarray(image)
        if arr.dtype != np.uint8 or arr.ndim != 2:
            raise ImageShapeError(f"image must be a 2-D uint8 frame, got {arr.dtype} "
                                  f"{arr.shape}")
        self._check(arr.shape)
        out = arr.astype(np.float32)
        out -= self._dark32
        out *= self._inverse32
        return np.clip(np.rint(out, out=out), 0, 255, out=out).astype(np.uint8)

    def _check(self, shape: tuple[int, ...]) -> None:
        if shape != self.shape:
            raise ImageSizeMismatchError(f"image has shape {shape}, the flat field {self.shape}")

    @functools.cached_property
    def _inverse32(self) -> np.ndarray:
        return (1.0 / self.gain).astype(np.float32)

    @functools.cached_property
    def _dark32(self) -> np.ndarray:
        return self.dark.astype(np.float32)
