"""Real-texture surfaces with exact truth: drawn shapes whose regions carry a photograph's texture.

The photo-pair suite (:mod:`benchmarks.corpus.texture`) measures an edge of a photograph in two
positions and compares them through the known motion. There the texture moves with the edge,
so a bias that texture gives both measurements alike goes unseen. Here the geometry is drawn,
so the truth is exact, and every region is textured by its own crop of a bundled photograph,
independent of the edge:

    grey (1 + contrast t),   t = (crop - mean) / std of the crop,

so ``contrast`` is the texture's standard deviation relative to the region's grey level on the
4x grid (1 %: 1.8 grey levels on a region of 180); in the output frame, after the blur (0.8 px)
and the area sampling, it is 0.6-0.9 % depending on the photo. A :class:`Surface` is passed
wherever the scene generators of :mod:`benchmarks.corpus.scenes` take a renderer.

Pipeline, on a grid ``UP`` = 4 x finer than the output:

1. each shape's exact coverage of the 4x cells, from the second renderer's fine coverage
   (:func:`benchmarks.corpus.optics.render_fine` without blur: 8 x 8 fine cells per 4x cell);
2. painting in order, ``img = img (1 - c) + texture c``, the background textured too; the
   crops are taken at random places of the photo (4x cells = photo pixels; a photo smaller
   than the grid is first enlarged by a whole factor, bicubic);
3. the optical PSF on the 4x grid, area-downsampling by 4;
4. the second renderer's sensor (:func:`benchmarks.corpus.optics.sensor`): PRNU, shot and read
   noise, rounding.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from benchmarks.corpus import optics, texture
from benchmarks.corpus.optics import Disc, Layer

UP = 4  # grid cells per output pixel and axis


@dataclass(frozen=True)
class Surface:
    """Texture of every region: ``photo`` (one of :data:`benchmarks.corpus.texture.PHOTOS`) at
    relative standard deviation ``contrast`` (0.01 = 1 % of the region's grey level)."""

    photo: str
    contrast: float

    def __post_init__(self) -> None:
        if self.photo not in texture.PHOTOS:
            raise ValueError(f"unknown photo {self.photo!r}; choose from {texture.PHOTOS}")
        if not 0.0 <= self.contrast <= 0.5:
            raise ValueError(f"contrast must be in [0, 0.5], got {self.contrast!r}")


def texture_crop(photo: str, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A crop of ``photo`` of ``shape`` (rows, cols) at a random place, zero mean, unit std."""
    src = texture.photo(photo).astype(np.float64)
    h, w = shape
    if src.shape[0] < h or src.shape[1] < w:
        f = int(np.ceil(max(h / src.shape[0], w / src.shape[1])))
        src = cv2.resize(src, (src.shape[1] * f, src.shape[0] * f),
                         interpolation=cv2.INTER_CUBIC)
    y = int(rng.integers(0, src.shape[0] - h + 1))
    x = int(rng.integers(0, src.shape[1] - w + 1))
    crop = src[y:y + h, x:x + w]
    return (crop - crop.mean()) / max(float(crop.std()), 1e-9)


def _to_grid(shape: optics.Shape) -> optics.Shape:
    """Output-pixel coordinates -> 4x-grid coordinates (cell k's centre at k)."""
    if isinstance(shape, Disc):
        return Disc((shape.cx + 0.5) * UP - 0.5, (shape.cy + 0.5) * UP - 0.5, shape.r * UP)
    return (np.asarray(shape, dtype=np.float64) + 0.5) * UP - 0.5


def render(
    surface: Surface,
    shape: tuple[int, int],
    layers: Sequence[Layer],
    background: float,
    psf_sigma: float,
    sensor: optics.Optics | None,
    rng: np.random.Generator,
    quantise: bool = True,
) -> np.ndarray:
    """A frame (h, w) of ``layers`` on ``background``, every region textured by ``surface``:
    uint8 through ``sensor`` (None: noise-free, rounded), or float64 with ``quantise=False``
    (noise-free only)."""
    h, w = shape
    grid = (h * UP, w * UP)

    def textured(grey: float) -> np.ndarray:
        return grey * (1.0 + surface.contrast * texture_crop(surface.photo, grid, rng))

    img = textured(background)
    for shp, grey in layers:
        cover = optics.render_fine(grid, [(_to_grid(shp), 1.0)], 0.0, 0.0)
        img += cover * (textured(float(grey)) - img)
    if psf_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), psf_sigma * UP, borderType=cv2.BORDER_REPLICATE)
    out = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
    if not quantise:
        if sensor is not None:
            raise ValueError("quantise=False is for noise-free conditions")
        return out
    if sensor is None:
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)
    return optics.sensor(out, sensor, rng)
