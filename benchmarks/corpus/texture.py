"""Real-texture known-truth suite: scikit-image's bundled photographs under known motions.

Each photograph (``skimage.data.camera``, ``coins``, ``text``, ``page``, ``moon``; shipped
inside the package, no network) is upsampled 4x (bicubic) into a "scene", warped at that
resolution by a known sub-pixel rigid (or similarity) transform with Lanczos interpolation,
then area-downsampled 4x. The result keeps the photograph's real texture and has exact truth:
the transform ``p' = s R(angle) (p - c) + c + t`` in output pixels, with the vision package's
conventions (pixel (0, 0)'s centre at (0.0, 0.0), angle counter-clockwise on screen).

Optional noise is added after downsampling.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

PHOTOS: tuple[str, ...] = ("camera", "coins", "text", "page", "moon")
UP = 4  # upsampling factor of the scene


@functools.cache
def photo(name: str) -> np.ndarray:
    """A bundled scikit-image photograph as a grey uint8 array (read-only)."""
    from skimage import data  # imported here: only the texture suite needs scikit-image

    if name not in PHOTOS:
        raise ValueError(f"unknown photo {name!r}; choose from {PHOTOS}")
    img = np.asarray(getattr(data, name)())
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    img = np.ascontiguousarray(img.astype(np.uint8))
    img.setflags(write=False)
    return img


@dataclass(frozen=True)
class Motion:
    """``p' = scale R(angle) (p - centre) + centre + shift`` (px, deg CCW on screen)."""

    angle: float
    scale: float
    shift: tuple[float, float]
    centre: tuple[float, float]

    def matrix(self) -> np.ndarray:
        """2x3 affine matrix of the motion in output pixels."""
        m = cv2.getRotationMatrix2D(self.centre, self.angle, self.scale)
        m[:, 2] += np.asarray(self.shift, dtype=np.float64)
        return m

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map (N, 2) points."""
        m = self.matrix()
        return np.asarray(points, dtype=np.float64) @ m[:, :2].T + m[:, 2]


def _upsampled(name: str) -> np.ndarray:
    img = photo(name).astype(np.float32)
    h, w = img.shape
    return cv2.resize(img, (w * UP, h * UP), interpolation=cv2.INTER_CUBIC)


_UP_CACHE: dict[str, np.ndarray] = {}


def warp(name: str, motion: Motion, noise: float = 0.0,
         rng: np.random.Generator | None = None) -> np.ndarray:
    """The photo moved by ``motion``, sampled as described in the module docstring; uint8."""
    if name not in _UP_CACHE:
        _UP_CACHE[name] = _upsampled(name)
    hi = _UP_CACHE[name]
    h, w = photo(name).shape
    m = motion.matrix()
    # output px x maps to scene px X = UP x + (UP - 1) / 2 (pixel centres)
    s = np.array([[UP, 0.0, (UP - 1) / 2.0], [0.0, UP, (UP - 1) / 2.0], [0.0, 0.0, 1.0]])
    big = s @ np.vstack([m, [0.0, 0.0, 1.0]]) @ np.linalg.inv(s)
    moved = cv2.warpAffine(hi, big[:2], (w * UP, h * UP), flags=cv2.INTER_LANCZOS4,
                           borderMode=cv2.BORDER_REFLECT)
    out = cv2.resize(moved, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
    if noise > 0:
        out = out + (rng or np.random.default_rng(0)).normal(0.0, noise, out.shape)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def native_shape(name: str, factor: int = UP) -> tuple[int, int]:
    """Output shape of :func:`warp_native`: the photo's shape divided by ``factor``."""
    h, w = photo(name).shape
    return h // factor, w // factor


def warp_native(name: str, motion: Motion, noise: float = 0.0,
                rng: np.random.Generator | None = None, factor: int = UP) -> np.ndarray:
    """The photo itself as the high-resolution scene: moved by ``motion`` (given in output
    pixels) at the photo's own resolution (Lanczos), then area-downsampled ``factor`` x; uint8.

    Unlike :func:`warp`, whose scene is a bicubic 4x upsampling (it holds only the photo's
    own detail: its 1 px staircases and grain, which the unmoved reference keeps on the pixel
    grid and a moved copy resamples), every output pixel here integrates ``factor`` x
    ``factor`` real photo pixels, moved or not, so an edge is sampled alike in both.
    """
    img = photo(name).astype(np.float32)
    oh, ow = native_shape(name, factor)
    img = img[:oh * factor, :ow * factor]
    m = motion.matrix()
    s = np.array([[factor, 0.0, (factor - 1) / 2.0], [0.0, factor, (factor - 1) / 2.0],
                  [0.0, 0.0, 1.0]])
    big = s @ np.vstack([m, [0.0, 0.0, 1.0]]) @ np.linalg.inv(s)
    moved = cv2.warpAffine(img, big[:2], (ow * factor, oh * factor), flags=cv2.INTER_LANCZOS4,
                           borderMode=cv2.BORDER_REFLECT)
    out = cv2.resize(moved, (ow, oh), interpolation=cv2.INTER_AREA).astype(np.float64)
    if noise > 0:
        out = out + (rng or np.random.default_rng(0)).normal(0.0, noise, out.shape)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _random_motions(seeds: Sequence[int], h: int, w: int, similarity: bool, max_angle: float,
                    max_shift: float) -> list[Motion]:
    """One random motion per seed about the centre of an h x w image."""
    out = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        out.append(Motion(
            angle=float(rng.uniform(-max_angle, max_angle)),
            scale=float(rng.uniform(0.97, 1.03)) if similarity else 1.0,
            shift=(float(rng.uniform(-max_shift, max_shift)),
                   float(rng.uniform(-max_shift, max_shift))),
            centre=((w - 1) / 2.0, (h - 1) / 2.0),
        ))
    return out


def native_motions(name: str, seeds: Sequence[int], similarity: bool = True,
                   max_angle: float = 30.0, max_shift: float = 3.0,
                   factor: int = UP) -> list[Motion]:
    """As :func:`motions`, about the centre of the :func:`warp_native` output."""
    h, w = native_shape(name, factor)
    return _random_motions(seeds, h, w, similarity, max_angle, max_shift)


def reference(name: str) -> np.ndarray:
    """The photo through the same pipeline with the identity motion (same resampling)."""
    h, w = photo(name).shape
    return warp(name, Motion(0.0, 1.0, (0.0, 0.0), ((w - 1) / 2.0, (h - 1) / 2.0)))


def motions(name: str, seeds: Sequence[int], similarity: bool = False,
            max_angle: float = 180.0, max_shift: float = 6.0) -> list[Motion]:
    """One random motion per seed about the photo's centre (scale 0.97-1.03 if similarity)."""
    h, w = photo(name).shape
    return _random_motions(seeds, h, w, similarity, max_angle, max_shift)
