"""Corpus scenes with exact truth, on either renderer.

Renderers (``renderer`` argument):

* ``"own"``: the project's renderer, ``sim.raster`` exact area coverage, then a Gaussian blur
  of the sampled pixels, a light ramp and white Gaussian noise (how the simulator's cameras
  and the older benchmarks draw);
* ``"second"``: :mod:`benchmarks.corpus.optics`, exact fine coverage, PSF before sampling,
  vignetting, PRNU, shot and read noise. At noise ``sigma`` the shot noise gives 60 % and
  the read noise 40 % of the variance at grey 128;
* a :class:`benchmarks.corpus.surfaces.Surface`: the second renderer's coverage, optics and
  sensor, with every region textured by a crop of a real photograph.

Scene generators take a list of seeds; each seed gives one scene, so the evaluation seeds
(:data:`benchmarks.corpus.EVAL_SEEDS`) and the development seeds never overlap.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from benchmarks.corpus import library as lib
from benchmarks.corpus import optics
from benchmarks.corpus.optics import Disc, Layer
from benchmarks.corpus.surfaces import Surface
from benchmarks.corpus.surfaces import render as render_surface
from sim import raster
from vision.flat_field import FlatField

Renderer = Literal["own", "second"]
RENDERERS: tuple[Renderer, ...] = ("own", "second")
#: what the scene generators draw with: a renderer, or a textured surface on the second's optics
Drawer = Renderer | Surface


@dataclass(frozen=True)
class Condition:
    """Imaging condition: blur sigma px (post-sampling on "own", PSF on "second"), noise
    sigma grey levels at grey 128, light ramp (relative gain change across x, "own") or
    vignetting ("second")."""

    blur: float = 0.8
    noise: float = 1.0
    ramp: float = 0.0


@dataclass
class Scene:
    """An image with its truth (a dict whose keys depend on the scene kind)."""

    image: np.ndarray
    truth: dict[str, Any] = field(default_factory=dict)


def _polygon(shape: optics.Shape) -> np.ndarray:
    if isinstance(shape, Disc):
        t = np.linspace(0.0, 2.0 * np.pi, 1440, endpoint=False)
        return np.stack([shape.cx + shape.r * np.cos(t), shape.cy + shape.r * np.sin(t)], 1)
    return np.asarray(shape, dtype=np.float64)


def second_optics(cond: Condition) -> optics.Optics:
    """The second renderer's optics for a condition (see the module docstring)."""
    if cond.noise <= 0:
        return optics.Optics(psf_sigma=cond.blur, vignetting=cond.ramp)
    full_well = 128.0 * 255.0 / (0.6 * cond.noise**2)
    return optics.Optics(psf_sigma=cond.blur, full_well=full_well,
                         read_noise=float(np.sqrt(0.4) * cond.noise), prnu=0.004,
                         vignetting=cond.ramp)


def render(
    renderer: Drawer,
    shape: tuple[int, int],
    layers: Sequence[Layer],
    background: float,
    cond: Condition,
    rng: np.random.Generator,
    quantise: bool = True,
) -> np.ndarray:
    """A uint8 frame of ``layers`` on ``background`` under ``cond`` by ``renderer``.

    ``quantise=False`` (noise-free conditions only) returns the float64 image before rounding,
    to tell an estimator's bias from 8-bit quantisation.
    """
    if isinstance(renderer, Surface):
        sensor = second_optics(cond) if cond.noise > 0 or cond.ramp else None
        return render_surface(renderer, shape, layers, background, cond.blur, sensor, rng,
                              quantise)
    if not quantise:
        if cond.noise > 0:
            raise ValueError("quantise=False is for noise-free conditions")
        if renderer == "second":
            return optics.render_fine(shape, layers, background, cond.blur)
    if renderer == "second":
        return optics.render(shape, layers, background, second_optics(cond), rng)
    if renderer != "own":
        raise ValueError(f"renderer must be 'own' or 'second', got {renderer!r}")
    img = raster.render(shape, [(_polygon(s), g) for s, g in layers], background)
    if cond.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), cond.blur, borderType=cv2.BORDER_REPLICATE)
    if cond.ramp:
        w = shape[1]
        img = img * (1.0 + cond.ramp * (np.arange(w) / max(w - 1, 1) - 0.5))[None, :]
    if cond.noise > 0:
        img = img + rng.normal(0.0, cond.noise, img.shape)
    if not quantise:
        return np.asarray(img, dtype=np.float64)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


#: the blank target's grey level in :func:`flat_field` (a white tile, below saturation)
FLAT_GREY = 200.0


@functools.lru_cache(maxsize=64)
def flat_field(cond: Condition, shape: tuple[int, int], frames: int = 16,
               order: int | None = None) -> FlatField:
    """The second renderer's flat field under ``cond``, as a station measures one:
    ``frames`` frames of a blank target at :data:`FLAT_GREY` through the same optics and
    sensor (the same PRNU pattern, fresh shot and read noise), into
    :meth:`vision.flat_field.FlatField.from_frames` (per pixel, or of degree ``order``)."""
    rng = np.random.default_rng([shape[0], shape[1], 77])
    blank = [optics.render(shape, [], FLAT_GREY, second_optics(cond), rng)
             for _ in range(frames)]
    return FlatField.from_frames(blank, order=order)


# -- sub-pixel edges -------------------------------------------------------------------------

EDGE_LOW, EDGE_HIGH = 60.0, 180.0


def straight_edges(renderer: Drawer, seeds: Sequence[int], cond: Condition,
                   size: int = 48) -> list[Scene]:
    """A straight step edge at a random angle and sub-pixel offset through the centre region.

    Truth: ``normal`` (2,) unit, pointing to the bright side, and ``rho`` with the edge at
    ``normal . p = rho``.
    """
    out = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        a = rng.uniform(0.0, 2.0 * np.pi)
        n = np.array([np.cos(a), np.sin(a)])
        c = (size - 1) / 2.0 + rng.uniform(-0.5, 0.5, 2)
        t = np.array([-n[1], n[0]])
        big = 4.0 * size
        bright = np.array([c + t * big, c + t * big + n * big, c - t * big + n * big,
                           c - t * big])
        img = render(renderer, (size, size), [(bright, EDGE_HIGH)], EDGE_LOW, cond, rng)
        out.append(Scene(img, {"normal": n, "rho": float(n @ c), "step": EDGE_HIGH - EDGE_LOW}))
    return out


def curved_edges(renderer: Drawer, seeds: Sequence[int], cond: Condition) -> list[Scene]:
    """A bright disc of radius 12 ... 40 px at a sub-pixel centre. Truth: centre, radius."""
    out = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        r = float(rng.uniform(12.0, 40.0))
        size = int(2 * r + 24)
        c = (size - 1) / 2.0 + rng.uniform(-0.5, 0.5, 2)
        img = render(renderer, (size, size), [(Disc(c[0], c[1], r), EDGE_HIGH)], EDGE_LOW,
                     cond, rng)
        out.append(Scene(img, {"centre": c, "radius": r, "step": EDGE_HIGH - EDGE_LOW}))
    return out


# -- L-corners and X-junctions ---------------------------------------------------------------

def corners(renderer: Drawer, seeds: Sequence[int], cond: Condition, kind: str,
            size: int = 64) -> list[Scene]:
    """``kind`` "L" (one bright 90-degree quadrant) or "X" (two opposite bright quadrants, a
    checkerboard junction), apex at a random sub-pixel point, random angle. Truth: ``point``.
    """
    out = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        apex = (size - 1) / 2.0 + rng.uniform(-1.0, 1.0, 2)
        ang = float(rng.uniform(-180.0, 180.0))
        big = 3.0 * size
        quad = np.array([[0.0, 0.0], [big, 0.0], [big, big], [0.0, big]])
        layers: list[Layer] = [(lib.place_shape(quad, apex[0], apex[1], ang), EDGE_HIGH)]
        if kind == "X":
            layers.append((lib.place_shape(-quad, apex[0], apex[1], ang), EDGE_HIGH))
        elif kind != "L":
            raise ValueError(f"kind must be 'L' or 'X', got {kind!r}")
        img = render(renderer, (size, size), layers, EDGE_LOW, cond, rng)
        out.append(Scene(img, {"point": apex, "angle": ang}))
    return out


def pad_pairs(renderer: Drawer, seeds: Sequence[int], cond: Condition, gap: float,
              size: int = 112) -> list[Scene]:
    """Two 30 x 20 px bright pads on a dark ground, ``gap`` px apart beyond their long sides
    (long sides parallel, short sides collinear), centred near the frame's middle at a random
    angle in [-40, 40] degrees. Truth: ``corners`` (4, 2) px, the first pad's."""
    out = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        c = (size - 16) / 2.0 + rng.uniform(-1.0, 1.0, 2)
        ang = float(rng.uniform(-40.0, 40.0))
        pad = lib.place_shape(lib.rect(30.0, 20.0), c[0], c[1], ang)
        off = lib.rotation(ang) @ np.array([0.0, 20.0 + gap])
        other = lib.place_shape(lib.rect(30.0, 20.0), c[0] + off[0], c[1] + off[1], ang)
        img = render(renderer, (size, size), [(pad, EDGE_HIGH), (other, EDGE_HIGH)], EDGE_LOW,
                     cond, rng)
        out.append(Scene(img, {"corners": np.asarray(pad, dtype=np.float64)}))
    return out


# -- components ------------------------------------------------------------------------------

def component_pairs(renderer: Renderer, design: lib.Design, seeds: Sequence[int],
                    cond: Condition) -> tuple[np.ndarray, list[Scene]]:
    """The reference image (design centred, angle 0) and one moved image per seed.

    Truth per image: ``dx``, ``dy`` px (displacement of the centre), ``angle`` deg in
    [-10, 10] (CCW), as :func:`vision.measure_component` defines them.
    """
    size = int(2 * (design.extent * 1.05 + 20.0))
    c = (size - 1) / 2.0
    ref_rng = np.random.default_rng(10_000 + len(design.name))
    reference = render(renderer, (size, size), lib.place(design.layers, c, c, 0.0),
                       design.background, cond, ref_rng)
    out = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        dx, dy = rng.uniform(-3.0, 3.0, 2)
        ang = float(rng.uniform(-10.0, 10.0))
        img = render(renderer, (size, size), lib.place(design.layers, c + dx, c + dy, ang),
                     design.background, cond, rng)
        out.append(Scene(img, {"dx": float(dx), "dy": float(dy), "angle": ang}))
    return reference, out


def blank_component_frames(renderer: Renderer, seeds: Sequence[int], cond: Condition,
                           size: int = 200) -> list[Scene]:
    """Frames that really hold no component: flat, a light ramp, a lone straight edge."""
    out = []
    for k, seed in enumerate(seeds):
        rng = np.random.default_rng(seed)
        layers: list[Layer] = []
        if k % 3 == 2:
            layers = [(lib.rect(size, 3 * size, size, 0.0), 150.0)]
        ramp = 0.3 if k % 3 == 1 else 0.0
        c = Condition(cond.blur, cond.noise, ramp)
        out.append(Scene(render(renderer, (size, size), layers, 60.0, c, rng), {}))
    return out


# -- marks -----------------------------------------------------------------------------------

def clutter(rng: np.random.Generator, size: int, keep_out: float, grey: float) -> list[Layer]:
    """Pad edges and text-like strokes away from the centre (a square of half ``keep_out``)."""
    out: list[Layer] = []
    c = (size - 1) / 2.0
    for _ in range(6):
        for _try in range(20):
            x, y = rng.uniform(8, size - 8, 2)
            if max(abs(x - c), abs(y - c)) > keep_out + 14:
                break
        else:
            continue
        w, h = rng.uniform(3, 14), rng.uniform(3, 14)
        out.append((lib.place_shape(lib.rect(w, h), x, y, float(rng.uniform(-90, 90))), grey))
    return out


def mark_scenes(renderer: Renderer, design: lib.Design, seeds: Sequence[int], cond: Condition,
                with_clutter: bool = True) -> list[Scene]:
    """The mark at a random pose (angle in (-45, 45]) in a frame with clutter round it.

    Truth: ``x``, ``y`` (the design's origin), ``angle`` deg.
    """
    out = []
    size = int(2 * design.extent + 70)
    fg = design.layers[0][1]
    for seed in seeds:
        rng = np.random.default_rng(seed)
        c = (size - 1) / 2.0
        x, y = c + rng.uniform(-4, 4), c + rng.uniform(-4, 4)
        ang = float(rng.uniform(-40.0, 40.0))
        layers = lib.place(design.layers, x, y, ang)
        if with_clutter:
            layers = clutter(rng, size, design.extent, fg) + layers
        img = render(renderer, (size, size), layers, design.background, cond, rng)
        out.append(Scene(img, {"x": x, "y": y, "angle": ang}))
    return out
