"""Benchmark over the evaluation corpus (issue 12): both renderers and the real-texture suite.

Run ``python -m benchmarks.vision_corpus [--quick] [--only SECTION ...] [--out DIR]``.
Sections: ``edges`` (zernike7 straight and curved edges, with the Cramer-Rao bound), ``bias``
(noise-free edge bias against sub-pixel phase and blur), ``corners`` (L-corners and
X-junctions), ``pads`` (the corners of a pad beside a second pad 3-10 px away),
``components`` (the component library and component-free frames), ``marks``
(cross and fiducial marks at noise sigma 5), ``light`` (LI-GHT suites: clean, noisy, occluded,
damaged, missing (30-45 % of the die broken off; its score against the visible fraction),
textured, and an 8-die wafer grid, with the project's own near-clean scene as the same-run
baseline), ``texture`` (real photographs under known motions), ``surfaces`` (edges and
corners drawn on surfaces textured by real photographs, exact truth), ``shading`` (edges and
corners under uneven light). Every figure is on the
evaluation seeds (:data:`benchmarks.corpus.EVAL_SEEDS`). Prints the issue's target table and
writes ``corpus.json`` into ``--out`` (default ``bench-out/vision``).
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import vision
from benchmarks import surface_bound
from benchmarks import vision_scenes as own_die
from benchmarks.corpus import DEV_SEEDS, EVAL_SEEDS
from benchmarks.corpus import library as lib
from benchmarks.corpus import scenes as cs
from benchmarks.corpus import surfaces as surf
from benchmarks.corpus import texture as tx
from benchmarks.corpus.optics import Disc, Layer
from vision.component import NoComponentError
from vision.disc import locate_disc
from vision.edge_fit import EdgeFit
from vision.zernike_candidates import edge_pixels

Result = dict[str, Any]
#: a per-frame correction applied before measuring (a flat field's ``correct``)
Correction = Callable[[np.ndarray], np.ndarray]
#: keyword arguments of refine_edge_points in the edge sections (development comparisons)
EDGE_KW: dict[str, Any] = {}


def _mean(v: Sequence[float]) -> float:
    return float(np.mean(v)) if len(v) else float("nan")


def _max(v: Sequence[float]) -> float:
    return float(np.max(v)) if len(v) else float("nan")


# -- edges -----------------------------------------------------------------------------------

def crb_edge(step: float, blur: float, noise: float, size: int = 7) -> float:
    """Cramer-Rao bound on the mean |error| (px) of an edge position from a size x size window.

    The pixel-integrated blurred step has the derivative ``k g(u)`` across the edge, g a
    Gaussian of variance blur^2 + 1/12 (the pixel box); the Fisher information of the window's
    pixels (axis-aligned edge through the centre, averaged over the phase) is
    ``sum (k g(u_i))^2 / noise^2``; the bound on the rms is its inverse square root, on the
    mean |error| sqrt(2 / pi) times that.
    """
    if noise <= 0:
        return 0.0
    var = blur**2 + 1.0 / 12.0
    info = 0.0
    phases = np.linspace(-0.5, 0.5, 21)
    for ph in phases:
        u = np.arange(size) - (size - 1) / 2.0 - ph
        g = np.exp(-(u**2) / (2 * var)) / np.sqrt(2 * np.pi * var)
        info += size * float(np.sum((step * g) ** 2)) / noise**2
    info /= len(phases)
    return float(np.sqrt(2.0 / np.pi) / np.sqrt(info))


def crb_edge_unknowns(step: float, blur: float, noise: float, radius: float = 4.0) -> float:
    """Cramer-Rao bound on the mean |error| (px) of the edge offset when offset, angle,
    curvature, blur, background and step are all unknown (the model of
    :mod:`vision.edge_fit`), from the pixels within ``radius`` px; averaged over the
    sub-pixel phase and a few orientations. The bound of :func:`crb_edge` knows all but the
    offset, so it is lower."""
    if noise <= 0:
        return 0.0
    s = float(np.sqrt(blur**2 + 1.0 / 12.0))
    r = int(np.ceil(radius))
    ys, xs = np.mgrid[-r:r + 1, -r:r + 1]
    keep = xs**2 + ys**2 <= radius * radius
    xs, ys = xs[keep].astype(float), ys[keep].astype(float)
    variances = []
    for ang in np.deg2rad([0.0, 20.0, 45.0]):
        for ph in np.linspace(-0.5, 0.5, 11):
            u = (xs - ph) * np.cos(ang) + ys * np.sin(ang)
            t = -(xs - ph) * np.sin(ang) + ys * np.cos(ang)
            z = u / s
            g = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
            f = 0.5 * (1 + np.vectorize(math.erf)(z / np.sqrt(2)))
            kg = step * g / s
            jac = np.stack([-kg, kg * t, -0.5 * kg * (t * t + s * s), -kg * z,
                            np.ones_like(z), f], axis=1)
            info = jac.T @ jac / noise**2
            variances.append(float(np.linalg.inv(info)[0, 0]))
    return float(np.sqrt(2.0 / np.pi) * np.sqrt(np.mean(variances)))


def crb_edge_contour(step: float, blur: float, noise: float, points: np.ndarray,
                     normals: np.ndarray, curvature: float, shape: tuple[int, int],
                     half_length: float = 24.0, half_width: float = 5.0, gap: int = 3,
                     noise_at: Callable[[np.ndarray], np.ndarray] | None = None,
                     low: float = cs.EDGE_LOW) -> float:
    """Cramer-Rao bound on the mean |error| (px) of the contour-support estimate
    (:mod:`vision.edge_contour`) at true edge ``points`` (N, 2) with unit ``normals`` (N, 2)
    to the bright side, on an arc of ``curvature`` (1/px, positive bending towards the bright
    side): six unknowns (offset, angle, curvature, blur, background, step) from the pixels
    within ``half_width`` of the edge and ``half_length`` along it, and ``gap`` px or more
    inside the ``shape`` image, as the estimator's last stage selects them. The bound on
    each point's variance is averaged over the points. ``noise_at`` (grey level -> noise rms)
    replaces the constant ``noise`` where the noise depends on the signal (the second
    renderer's shot noise and PRNU; ``low`` is then the dark side's grey level)."""
    if noise <= 0 or len(points) == 0:
        return 0.0
    s = float(np.sqrt(blur**2 + 1.0 / 12.0))
    r = int(np.ceil(half_length + half_width))
    ys, xs = np.mgrid[-r:r + 1, -r:r + 1]
    h, w = shape
    variances = []
    for p, n in zip(points, normals, strict=True):
        qx = np.floor(p[0] + 0.5) + xs.ravel()
        qy = np.floor(p[1] + 0.5) + ys.ravel()
        inside = (qx >= gap) & (qx < w - gap) & (qy >= gap) & (qy < h - gap)
        u = (qx - p[0]) * n[0] + (qy - p[1]) * n[1]
        t = -(qx - p[0]) * n[1] + (qy - p[1]) * n[0]
        c = curvature
        if abs(c) > 1e-9:  # exact distance to the circle and arc length
            dist = 1.0 / c - np.hypot(1.0 / c - u, t)
            arc = np.arctan2(c * t, 1.0 - c * u) / c
        else:
            dist, arc = u, t
        keep = inside & (np.abs(dist) <= half_width) & (np.abs(arc) <= half_length)
        d, a = dist[keep], arc[keep]
        z = (d - 0.5 * c * s * s) / s
        g = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
        f = 0.5 * (1 + np.vectorize(math.erf)(z / np.sqrt(2)))
        kg = step * g / s
        # derivatives of the grey level; the angle and curvature terms to first order in c
        jac = np.stack([-kg, kg * a, -0.5 * kg * (a * a + s * s), -kg * (z + c * s),
                        np.ones_like(z), f], axis=1)
        sd = np.full(len(z), noise) if noise_at is None else noise_at(low + step * f)
        info = (jac / sd[:, None] ** 2).T @ jac
        variances.append(float(np.linalg.inv(info)[0, 0]))
    return float(np.sqrt(2.0 / np.pi) * np.sqrt(np.mean(variances)))


def second_noise(cond: cs.Condition) -> Callable[[np.ndarray], np.ndarray]:
    """Noise rms (grey levels) against the mean grey level on the second renderer: shot and
    read noise, and the PRNU pattern, which a single frame cannot tell from noise."""
    optics = cs.second_optics(cond)

    def noise_at(grey: np.ndarray) -> np.ndarray:
        shot = 0.0 if optics.full_well <= 0 else grey * 255.0 / optics.full_well
        return np.sqrt(shot + optics.read_noise**2 + (optics.prnu * grey) ** 2)
    return noise_at


def _edge_candidates(img: np.ndarray, dist: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    px = edge_pixels(img, margin=5, relative=0.3)
    return px[np.abs(dist(px)) < 0.8] if len(px) else px


def _line_distance(p: np.ndarray, n: np.ndarray, rho: float) -> np.ndarray:
    return p @ n - rho


def _circle_distance(p: np.ndarray, c: np.ndarray, r: float) -> np.ndarray:
    return np.hypot(*(p - c).T) - r


def edge_errors(renderer: cs.Drawer, seeds: Sequence[int], cond: cs.Condition,
                kind: str, **kw: Any) -> list[float]:
    """|error| (px) of every zernike7 edge point on straight or curved edge scenes."""
    return edge_errors_and_bound(renderer, seeds, cond, kind, **kw)[0]


def edge_errors_and_bound(renderer: cs.Drawer, seeds: Sequence[int], cond: cs.Condition,
                          kind: str, bound: bool = False, correct: Correction | None = None,
                          **kw: Any) -> tuple[list[float], float]:
    """(|error| px of every zernike7 edge point, the contour-support Cramer-Rao bound on the
    mean |error| for those points, :func:`crb_edge_contour`; 0 unless ``bound``). ``correct``
    (a flat-field correction) is applied to each frame first; ``kw`` go to
    ``refine_edge_points`` (after :data:`EDGE_KW`)."""
    errs: list[float] = []
    variances: list[float] = []
    step = cs.EDGE_HIGH - cs.EDGE_LOW
    args = {**EDGE_KW, **kw}
    scenes = (cs.straight_edges(renderer, seeds, cond) if kind == "straight"
              else cs.curved_edges(renderer, seeds, cond))
    for sc in scenes:
        dist: Callable[[np.ndarray], np.ndarray]
        if kind == "straight":
            n, rho = sc.truth["normal"], sc.truth["rho"]
            dist = functools.partial(_line_distance, n=n, rho=rho)
        else:
            c, r = sc.truth["centre"], sc.truth["radius"]
            dist = functools.partial(_circle_distance, c=c, r=r)
        image = sc.image if correct is None else correct(sc.image)
        px = _edge_candidates(image, dist)
        if not len(px):
            continue
        out = vision.refine_edge_points(image, px, method="zernike7", **args)
        errs += np.abs(dist(out)).tolist()
        if bound and cond.noise > 0:
            sub = px[:: max(1, len(px) // 12)]
            if kind == "straight":
                feet, normals, curv = sub - dist(sub)[:, None] * n, np.tile(n, (len(sub), 1)), 0.0
            else:
                radial = (sub - c) / np.hypot(*(sub - c).T)[:, None]
                feet, normals, curv = c + r * radial, -radial, 1.0 / r
            b = crb_edge_contour(step, cond.blur, cond.noise, feet, normals, curv,
                                 sc.image.shape,
                                 noise_at=second_noise(cond) if renderer == "second" else None)
            variances.append((b / np.sqrt(2.0 / np.pi)) ** 2)
    crb = float(np.sqrt(2.0 / np.pi) * np.sqrt(np.mean(variances))) if variances else 0.0
    return errs, crb


def eval_edges(seeds: Sequence[int]) -> Result:
    rows = []
    step = cs.EDGE_HIGH - cs.EDGE_LOW
    for renderer in cs.RENDERERS:
        for blur in (0.7, 1.2):
            for noise in (0.0, 1.0):
                cond = cs.Condition(blur=blur, noise=noise)
                for kind in ("straight", "curved"):
                    e, crb_c = edge_errors_and_bound(renderer, seeds, cond, kind, bound=True)
                    p = edge_errors(renderer, seeds, cond, kind, support="point")
                    rows.append({"renderer": renderer, "kind": kind, "blur": blur,
                                 "noise": noise, "n": len(e), "mean": _mean(e), "max": _max(e),
                                 "point_mean": _mean(p),
                                 "crb_mean": crb_edge(step, blur, noise),
                                 "crb6_mean": crb_edge_unknowns(step, blur, noise),
                                 "crb_contour_mean": crb_c})
    return {"rows": rows}


def eval_bias(quick: bool) -> Result:
    """Noise-free signed bias of zernike7 against phase (0 ... 0.9) and blur, both renderers,
    on float images and on 8-bit ones (quantisation is the same on every row of an
    axis-aligned edge, so it does not average out there)."""
    rows = []
    phases = np.linspace(0.0, 0.9, 4 if quick else 10)
    for renderer, quantise in itertools.product(cs.RENDERERS, (False, True)):
        for blur in (0.5, 0.8, 1.2, 1.8):
            for angle in (0.0, 30.0):
                biases = []
                for ph in phases:
                    a = np.deg2rad(angle)
                    n = np.array([np.cos(a), np.sin(a)])
                    size = 48
                    c = np.array([23.0 + ph, 23.0])
                    t = np.array([-n[1], n[0]])
                    big = 200.0
                    poly = np.array([c + t * big, c + t * big + n * big,
                                     c - t * big + n * big, c - t * big])
                    img = cs.render(renderer, (size, size), [(poly, cs.EDGE_HIGH)],
                                    cs.EDGE_LOW, cs.Condition(blur, 0.0),
                                    np.random.default_rng(0), quantise=quantise)
                    rho = float(n @ c)
                    px = _edge_candidates(img, lambda p, n=n, rho=rho: p @ n - rho)
                    px = px[(np.abs(px[:, 1] - 23) < 12)]
                    out = vision.refine_edge_points(img, px, **EDGE_KW)
                    biases.append(float(np.mean(out @ n - rho)))
                rows.append({"renderer": renderer, "blur": blur, "angle": angle,
                             "quantised": quantise,
                             "phases": phases.tolist(), "bias": biases,
                             "max_abs": float(np.max(np.abs(biases)))})
    return {"rows": rows}


# -- corners ---------------------------------------------------------------------------------

def corner_errors(renderer: cs.Drawer, seeds: Sequence[int], cond: cs.Condition,
                  kind: str, correct: Correction | None = None) -> list[float]:
    """|error| (px) of ``vision.refine_intersections`` started 0-1 px off the apex, on each
    frame after ``correct`` (a flat-field correction) if given."""
    errs = []
    refine = getattr(vision, "refine_intersections", None)
    if refine is None:
        from vision.zernike_corners import refine_intersections as refine
    for k, sc in enumerate(cs.corners(renderer, seeds, cond, kind)):
        p = sc.truth["point"]
        start = np.rint(p) + np.array([(k % 3) - 1, ((k // 3) % 3) - 1])
        out = refine(sc.image if correct is None else correct(sc.image), start[None, :])
        errs.append(float(np.hypot(*(out[0] - p))))
    return errs


def eval_corners(seeds: Sequence[int]) -> Result:
    rows = []
    for renderer in cs.RENDERERS:
        for noise in (0.0, 1.0):
            cond = cs.Condition(blur=0.8, noise=noise)
            for kind in ("L", "X"):
                e = corner_errors(renderer, seeds, cond, kind)
                rows.append({"renderer": renderer, "kind": kind, "noise": noise, "n": len(e),
                             "mean": _mean(e), "max": _max(e)})
    return {"rows": rows}


PAD_GAPS = (3.0, 4.0, 5.0, 10.0)  # px between the two pads of :func:`cs.pad_pairs`


def eval_pads(seeds: Sequence[int]) -> Result:
    """The four corners of a pad beside a second pad ``PAD_GAPS`` px away, started at the
    nearest pixel, on both renderers."""
    rows = []
    for renderer in cs.RENDERERS:
        for gap in PAD_GAPS:
            for noise in (0.0, 1.0):
                e: list[float] = []
                for sc in cs.pad_pairs(renderer, seeds, cs.Condition(0.8, noise), gap):
                    truth = sc.truth["corners"]
                    found = vision.refine_intersections(sc.image, np.rint(truth))
                    e += np.hypot(*(found - truth).T).tolist()
                rows.append({"renderer": renderer, "gap": gap, "noise": noise, "n": len(e),
                             "mean": _mean(e), "max": _max(e)})
    return {"rows": rows}


# -- components ------------------------------------------------------------------------------

def component_results(renderer: cs.Renderer, design: lib.Design, seeds: Sequence[int],
                      cond: cs.Condition) -> list[dict[str, Any]]:
    """Per image: found, offset error px, angle error deg, or the error message."""
    ref, frames = cs.component_pairs(renderer, design, seeds, cond)
    out = []
    for sc in frames:
        try:
            pose = vision.measure_component(sc.image, ref)
        except NoComponentError as exc:
            out.append({"found": False, "error": str(exc)})
            continue
        off = float(np.hypot(pose.dx - sc.truth["dx"], pose.dy - sc.truth["dy"]))
        ang = abs((pose.angle - sc.truth["angle"] + 45.0) % 90.0 - 45.0)
        out.append({"found": True, "offset": off, "angle": ang})
    return out


def eval_components(seeds: Sequence[int]) -> Result:
    cond = cs.Condition(blur=0.8, noise=2.0)
    rows = []
    for renderer in cs.RENDERERS:
        for design in lib.components():
            res = component_results(renderer, design, seeds, cond)
            found = [r for r in res if r["found"]]
            rows.append({"renderer": renderer, "design": design.name, "family": design.family,
                         "lead_width": design.lead_width, "n": len(res), "found": len(found),
                         "offset_mean": _mean([r["offset"] for r in found]),
                         "angle_mean": _mean([r["angle"] for r in found]),
                         "offset_max": _max([r["offset"] for r in found]),
                         "angle_max": _max([r["angle"] for r in found]),
                         "errors": sorted({r["error"] for r in res if not r["found"]})})
        refused = 0
        ref, _ = cs.component_pairs(renderer, lib.components()[10], seeds[:1], cond)
        blanks = cs.blank_component_frames(renderer, seeds[:6], cond, size=ref.shape[0])
        for sc in blanks:
            try:
                vision.measure_component(sc.image, ref)
            except NoComponentError:
                refused += 1
        rows.append({"renderer": renderer, "design": "no component", "family": "blank",
                     "lead_width": 0, "n": len(blanks), "refused": refused})
    return {"rows": rows}


# -- marks -----------------------------------------------------------------------------------

def _mark_locator(design: lib.Design, renderer: cs.Renderer
                  ) -> Callable[[np.ndarray], tuple[float, float, float] | None]:
    """The locator the library offers for a design.

    Plus marks (framed or not): the generic :func:`vision.locate_cross`; circles:
    :func:`vision.disc.locate_disc` (on the inverted image for a dark disc); L-marks: LI-GHT
    taught on a noise-free image of the design (the corner as origin), as a user would teach
    a fiducial.
    """
    if design.family == "circle":
        bright = design.tags["bright"] == "True"

        def disc(img: np.ndarray) -> tuple[float, float, float] | None:
            found = locate_disc(img if bright else 255 - img)
            return None if found is None else (found[0], found[1], 0.0)
        return disc
    if design.family == "L":
        size = int(2 * design.extent + 20)
        c = (size - 1) / 2.0
        tpl = cs.render(renderer, (size, size), lib.place(design.layers, c, c, 0.0),
                        design.background, cs.Condition(1.0, 0.0), np.random.default_rng(0))
        model = vision.LIGHT.from_template(tpl, origin=(c, c))

        def taught(img: np.ndarray) -> tuple[float, float, float] | None:
            hits = model.find(img, max_matches=1, min_score=0.5)
            return None if not hits else (hits[0].x, hits[0].y, hits[0].angle)
        return taught

    def cross(img: np.ndarray) -> tuple[float, float, float] | None:
        m = vision.locate_cross(img)
        return None if m is None else (m.x, m.y, m.angle)
    return cross


def eval_marks(seeds: Sequence[int], locator: Callable[..., Any] | None = None) -> Result:
    cond = cs.Condition(blur=1.0, noise=5.0)
    make = locator or _mark_locator
    rows = []
    for renderer in cs.RENDERERS:
        for design in lib.marks():
            find = make(design, renderer)
            pos, ang, found = [], [], 0
            frames = cs.mark_scenes(renderer, design, seeds, cond)
            for sc in frames:
                hit = find(sc.image)
                if hit is None:
                    continue
                d = float(np.hypot(hit[0] - sc.truth["x"], hit[1] - sc.truth["y"]))
                if d > 3.0:
                    continue
                found += 1
                pos.append(d)
                if design.family != "circle":
                    period = design.period
                    half = period / 2.0
                    ang.append(abs((hit[2] - sc.truth["angle"] + half) % period - half))
            rows.append({"renderer": renderer, "design": design.name, "n": len(frames),
                         "found": found, "pos_mean": _mean(pos), "pos_max": _max(pos),
                         "ang_mean": _mean(ang), "ang_max": _max(ang)})
    return {"rows": rows}


# -- LI-GHT ----------------------------------------------------------------------------------

SHAPE = (800, 800)


def die_design(kind: str) -> list[Layer]:
    """The project's benchmark die (``benchmarks.vision_scenes``), or it with fine texture."""
    layers: list[Layer] = []
    for p, v in own_die.die_layers():
        if len(p) > 32:  # the dot, drawn as a fine polygon there: an exact disc here
            r = float(np.mean(np.hypot(*(p - p.mean(axis=0)).T)))
            layers.append((Disc(float(p[:, 0].mean()), float(p[:, 1].mean()), r), v))
        else:
            layers.append((p, v))
    if kind == "textured":
        rng = np.random.default_rng(777)  # part of the design
        for i in range(24):
            for j in range(24):
                if rng.random() < 0.3:
                    x, y = -69 + 6 * i, -69 + 6 * j
                    if abs(x) < 50 and abs(y) < 50:
                        layers.insert(1, (lib.rect(3.6, 3.6, x, y),
                                          float(170 + rng.uniform(-25, 25))))
    return layers


#: the "missing" suite's break: its distance from the die centre (px) is drawn in this range,
#: which removes 30-45 % of the die model's edge points whatever the break's direction
MISSING_DISTANCE = (12.0, 38.0)


def missing_cut(seed: int) -> tuple[complex, float]:
    """The straight break of the "missing" suite's die for ``seed``: unit normal ``n`` (die
    frame, complex x + i y, template axes) and distance ``c`` (px); the die beyond the line
    ``Re(p conj(n)) = c`` is gone (background)."""
    rng = np.random.default_rng((seed, 45))
    phi = float(rng.uniform(0.0, 2.0 * np.pi))
    return complex(np.exp(1j * phi)), float(rng.uniform(*MISSING_DISTANCE))


def missing_polygon(n: complex, c: float) -> np.ndarray:
    """Die-frame polygon (4, 2) covering everything of the die beyond the break (n, c)."""
    t = 1j * n  # along the break
    corners = [c * n - 200 * t, (c + 200) * n - 200 * t, (c + 200) * n + 200 * t,
               c * n + 200 * t]
    return np.array([[z.real, z.imag] for z in corners])


def visible_fraction(rel: np.ndarray, seed: int) -> float:
    """Fraction of model points ``rel`` (complex, die frame) the "missing" break keeps."""
    n, c = missing_cut(seed)
    return float(np.mean((rel * np.conj(n)).real <= c))


def light_frames(renderer: cs.Renderer, suite: str, seeds: Sequence[int],
                 shape: tuple[int, int] = SHAPE
                 ) -> list[tuple[np.ndarray, list[tuple[float, float, float]]]]:
    """LI-GHT frames of a suite with the true die poses (one die, or a 3x3 grid less one).

    Suites: clean, noisy, occluded (a 92 px square over a corner), damaged (a chipped corner
    and a scratch), missing (a straight break removes 30-45 % of the die, see
    :func:`missing_cut`), textured, grid."""
    out = []
    layers = die_design("textured" if suite == "textured" else "plain")
    for seed in seeds:
        rng = np.random.default_rng(seed)
        cond = {"clean": cs.Condition(0.8, 0.5), "noisy": cs.Condition(1.0, 5.0, 0.3),
                "occluded": cs.Condition(0.8, 2.0), "damaged": cs.Condition(0.8, 2.0),
                "textured": cs.Condition(0.8, 1.0), "grid": cs.Condition(0.8, 2.0),
                "missing": cs.Condition(0.8, 2.0)}[suite]
        if suite == "grid":
            poses = [(150.0 + 250 * i + rng.uniform(-4, 4), 150.0 + 250 * j + rng.uniform(-4, 4),
                      float(rng.uniform(-180, 180))) for j in range(3) for i in range(3)]
            del poses[int(rng.integers(0, 9))]
        else:
            poses = [(float(rng.uniform(160, shape[1] - 160)),
                      float(rng.uniform(160, shape[0] - 160)), float(rng.uniform(-180, 180)))]
        all_layers: list[Layer] = []
        for x, y, a in poses:
            all_layers += lib.place(layers, x, y, a)
            if suite == "occluded":
                corner = int(rng.integers(0, 4))
                sx, sy = [(-1, -1), (1, -1), (1, 1), (-1, 1)][corner]
                all_layers.append((lib.place_shape(lib.rect(92, 92, 45 * sx, 45 * sy), x, y, a),
                                   70.0))
            if suite == "damaged":  # a chipped corner and a scratch in the die's own colours
                u, v = rng.uniform(-40, 40, 2)
                all_layers.append((lib.place_shape(lib.rect(70, 12, u, v), x, y,
                                                   a + float(rng.uniform(-90, 90))), 170.0))
                cx, cy = [(-1, -1), (1, -1), (1, 1), (-1, 1)][int(rng.integers(0, 4))]
                chip = np.array([[90 * cx, 90 * cy], [40 * cx, 90 * cy], [90 * cx, 40 * cy]])
                all_layers.append((lib.place_shape(chip.astype(float), x, y, a),
                                   own_die.BACKGROUND))
            if suite == "missing":  # a straight break: 30-45 % of the die is gone
                gone = missing_polygon(*missing_cut(seed))
                all_layers.append((lib.place_shape(gone, x, y, a), own_die.BACKGROUND))
        out.append((cs.render(renderer, shape, all_layers, own_die.BACKGROUND, cond, rng),
                    poses))
    return out


def _score_hits(truth: Sequence[tuple[float, float, float]], hits: Sequence[Any]
                ) -> tuple[int, int, list[float], list[float]]:
    used = [False] * len(hits)
    pos, ang, det = [], [], 0
    for x, y, a in truth:
        best, best_d = -1, 5.0
        for k, m in enumerate(hits):
            d = float(np.hypot(m.x - x, m.y - y))
            da = abs((m.angle - a + 180.0) % 360.0 - 180.0)
            if not used[k] and d <= best_d and da <= 3.0:
                best, best_d = k, d
        if best >= 0:
            used[best] = True
            det += 1
            pos.append(best_d)
            ang.append(abs((hits[best].angle - a + 180.0) % 360.0 - 180.0))
    return det, used.count(False), pos, ang


def _matched_scores(truth: Sequence[tuple[float, float, float]], hits: Sequence[Any]
                    ) -> list[float]:
    """Per true pose the score of the best hit within 5 px and 3 deg of it (NaN if none)."""
    out = []
    for x, y, a in truth:
        near = [m.score for m in hits if np.hypot(m.x - x, m.y - y) <= 5.0
                and abs((m.angle - a + 180.0) % 360.0 - 180.0) <= 3.0]
        out.append(max(near) if near else float("nan"))
    return out


def _time_find(model: Any, frames: Sequence[tuple[np.ndarray, list[Any]]], grid: bool
               ) -> dict[str, Any]:
    times, cpu, pos, ang, det, fp, dies = [], [], [], [], 0, 0, 0
    scores: list[float] = []
    for img, truth in frames:
        n = len(truth) + (1 if grid else 0)
        c0 = time.process_time()
        t0 = time.perf_counter()
        hits = model.find(img, max_matches=n, min_score=0.5)
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        d, f, p, a = _score_hits(truth, hits)
        det, fp, dies = det + d, fp + f, dies + len(truth)
        pos += p
        ang += a
        scores += _matched_scores(truth, hits)
    return {"scores": scores, "n": len(frames), "median_ms": float(np.median(times)),
            "max_ms": float(np.max(times)),
            "cpu_median_ms": float(np.median(cpu)), "cpu_max_ms": float(np.max(cpu)),
            "pos_mean": _mean(pos), "ang_mean": _mean(ang), "pos_max": _max(pos),
            "ang_max": _max(ang), "detected": det, "dies": dies, "false_positives": fp}


LIGHT_SUITES = ("clean", "noisy", "occluded", "damaged", "missing", "textured", "grid")


def eval_light(seeds: Sequence[int]) -> Result:
    template = own_die.template(own_die.die_layers())
    plain = vision.LIGHT.from_template(template)
    tex_t = cs.render("second", (220, 220), lib.place(die_design("textured"), 109.5, 109.5, 0.0),
                      own_die.BACKGROUND, cs.Condition(0.8, 0.0), np.random.default_rng(0))
    textured = vision.LIGHT.from_template(tex_t)
    baseline_rng = np.random.default_rng(7)
    baseline = []
    for _ in range(len(seeds)):
        pose = (float(baseline_rng.uniform(160, 640)), float(baseline_rng.uniform(160, 640)),
                float(baseline_rng.uniform(-180, 180)))
        baseline.append((own_die.scene(SHAPE, [pose], own_die.die_layers(), baseline_rng,
                                       blur=0.8, noise=1.0), [pose]))
    plain.find(baseline[0][0])
    rows = []
    base = _time_find(plain, baseline, False)
    rows.append({"renderer": "own (vision_locators scene)", "suite": "baseline near-clean",
                 **base})
    for renderer in cs.RENDERERS:
        for suite in LIGHT_SUITES:
            frames = light_frames(renderer, suite, seeds if suite != "grid" else seeds[:4])
            model = textured if suite == "textured" else plain
            r = _time_find(model, frames, suite == "grid")
            r["score_mean"] = float(np.nanmean(r["scores"])) if r["detected"] else 0.0
            if suite == "missing":  # the score against the fraction of the model left
                vis = np.array([visible_fraction(plain.coverage_model.rel, s) for s in seeds])
                r["visible"] = vis.tolist()
                r["score_minus_visible_mean"] = float(np.nanmean(np.array(r["scores"]) - vis))
                r["score_minus_visible_max"] = float(np.nanmax(np.abs(np.array(r["scores"])
                                                                      - vis)))
            rows.append({"renderer": renderer, "suite": suite, **r})
            print(f"  light {renderer} {suite}: {r['median_ms']:.1f} ms", file=sys.stderr)
    again = _time_find(plain, baseline, False)
    rows.append({"renderer": "own (vision_locators scene)", "suite": "baseline again", **again})
    return {"rows": rows}


# -- real texture ----------------------------------------------------------------------------

def _texture_pairs_source(name: str, seeds: Sequence[int], source: str, noise: float
                          ) -> tuple[int, int, list[Any], Callable[[Any, int], np.ndarray]]:
    """(h, w, one motion per seed, image(motion, seed)) of photo ``name``: its 4x upsampled
    copy (``"upsampled"``) or the photo itself as the 4x scene (``"native"``)."""
    if source == "native":
        h, w = tx.native_shape(name)
        moves = tx.native_motions(name, seeds)
    else:
        h, w = tx.photo(name).shape
        moves = tx.motions(name, seeds, similarity=True, max_angle=30.0)

    def image(m: Any, seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        if source == "native":
            return tx.warp_native(name, m, noise=noise, rng=rng)
        return tx.warp(name, m, noise=noise, rng=rng)
    return h, w, moves, image


def _genuine_steps(a: np.ndarray, noise: float) -> tuple[np.ndarray, EdgeFit, np.ndarray]:
    """(edge pixels, their blurred-step fit, which are genuine step edges) of photo ``a``: see
    :func:`texture_edge_pairs`."""
    from vision.edge_fit import fit_edge_states
    from vision.zernike import estimate_edges

    px = edge_pixels(a, margin=12, relative=0.15)
    est = estimate_edges(a, px, "zernike7")
    fit = fit_edge_states(a.astype(np.float64), est.points, est.normal, est.step,
                          est.background)
    keep = (fit.k >= 40) & (fit.s > 0.3) & (fit.s < 2.0) & (np.abs(fit.curv) <= 0.05)
    keep &= fit.rms <= 2.0 * noise + 0.04 * fit.k
    return px, fit, keep


def texture_edge_pairs(name: str, seeds: Sequence[int], source: str = "upsampled",
                       support: str = "contour", noise: float = 1.0) -> list[float]:
    """|d| (px) between an edge point refined in the unmoved photo A, mapped through the
    exact motion, and the same edge refined in the moved photo B, along the edge normal.

    Like with like: A and B go through the same pipeline (``source`` "upsampled": the bicubic
    4x scene of :func:`texture.warp`; "native": the photo itself as the 4x scene,
    :func:`texture.warp_native`), each with its own noise ``noise``, so a pair combines two
    equal measurements (divide by sqrt 2 for one). Only genuine step edges are compared: a
    point is kept when the blurred-step fit in A (:func:`vision.edge_fit.fit_edge_states`)
    finds a step >= 40 grey levels, blur 0.3-2 px, |curvature| <= 0.05 / px and a residual
    <= 2 noise + 4 % of the step (lines, ramps and texture fail this)."""
    h, w, moves, image = _texture_pairs_source(name, seeds, source, noise)

    errs: list[float] = []
    for k, m in enumerate(moves):
        a = image(tx.Motion(0.0, 1.0, (0.0, 0.0), m.centre), seeds[k] + 2)
        px, fit, keep = _genuine_steps(a, noise)
        if not keep.any():
            continue
        ref = vision.refine_edge_points(a, px[keep], support=support)  # type: ignore[arg-type]
        mapped = m.apply(ref)
        nrm = fit.phi[keep] + np.deg2rad(-m.angle)  # screen CCW -> y-down math angle
        ok = (mapped[:, 0] > 8) & (mapped[:, 0] < w - 9) & (mapped[:, 1] > 8) & \
             (mapped[:, 1] < h - 9)
        if not ok.any():
            continue
        b = image(m, seeds[k] + 1)
        q = vision.refine_edge_points(b, np.rint(mapped[ok]), support=support)  # type: ignore[arg-type]
        nn = np.stack([np.cos(nrm[ok]), np.sin(nrm[ok])], axis=1)
        d = np.abs(np.einsum("ij,ij->i", q - mapped[ok], nn))
        errs += d[d < 1.0].tolist()
    return errs


def texture_edge_crb(name: str, seeds: Sequence[int], source: str = "upsampled",
                     noise: float = 1.0) -> float:
    """Cramer-Rao bound on the mean |error| (px) of one measurement of the genuine step
    edges that :func:`texture_edge_pairs` compares: per point, :func:`crb_edge_unknowns`
    (six unknowns, the pixels within 4 px) at the step and blur fitted in A, the variances
    averaged. A bound for an edge that is the model; a photographed one is not quite."""
    _h, _w, moves, image = _texture_pairs_source(name, seeds, source, noise)
    variances: list[float] = []
    for k, m in enumerate(moves):
        _px, fit, keep = _genuine_steps(
            image(tx.Motion(0.0, 1.0, (0.0, 0.0), m.centre), seeds[k] + 2), noise)
        for step, blur in zip(fit.k[keep], fit.s[keep], strict=True):
            bound = _crb_at_120(round(float(blur) * 10)) * 120.0 / float(step)
            variances.append((bound / np.sqrt(2.0 / np.pi)) ** 2)
    if not variances or noise <= 0:
        return float("nan")
    return float(np.sqrt(2.0 / np.pi) * np.sqrt(np.mean(variances))) * noise


@functools.cache
def _crb_at_120(blur_tenths: int) -> float:
    """:func:`crb_edge_unknowns` for a 120 grey step at noise 1 (the bound scales as noise /
    step), blur in tenths of a pixel."""
    return crb_edge_unknowns(120.0, blur_tenths / 10.0, 1.0)


def texture_corner_pairs(name: str, seeds: Sequence[int], source: str = "upsampled",
                         noise: float = 1.0) -> tuple[list[float], int]:
    """(|d| px between an L-corner / X-junction refined in A and mapped through the motion,
    and the same corner refined in B; the number of Harris corners tried), as
    :func:`texture_edge_pairs`. Only genuine corners are compared: the wedge fit in A
    (:func:`vision.intersections.fit_intersections`) has a step >= 40 grey levels, blur
    0.3-2 px and a residual <= 2 noise + 4 % of the step."""
    from vision.intersections import fit_intersections

    h, w, moves, image = _texture_pairs_source(name, seeds, source, noise)

    errs: list[float] = []
    tried = 0
    for k, m in enumerate(moves):
        a = image(tx.Motion(0.0, 1.0, (0.0, 0.0), m.centre), seeds[k] + 2)
        corners = vision.harris_corners(a, 0.05, border=16)[:60]
        tried += len(corners)
        if not len(corners):
            continue
        apexes = []
        for found in fit_intersections(a, corners):
            if found is None or found[1] is None:
                continue
            fit = found[1]
            if abs(fit.step) >= 40 and 0.3 < fit.blur < 2.0 and \
                    fit.rms <= 2.0 * noise + 0.04 * abs(fit.step):
                apexes.append(found[0])
        if not apexes:
            continue
        mapped = m.apply(np.array(apexes))
        ok = (mapped[:, 0] > 16) & (mapped[:, 0] < w - 17) & (mapped[:, 1] > 16) & \
             (mapped[:, 1] < h - 17)
        if not ok.any():
            continue
        q = vision.refine_intersections(image(m, seeds[k] + 1), np.rint(mapped[ok]))
        d = np.hypot(*(q - mapped[ok]).T)
        errs += d[d < 1.5].tolist()
    return errs, tried


def eval_texture(seeds: Sequence[int]) -> Result:
    rows = []
    for name in tx.PHOTOS:
        ref = tx.reference(name)
        h, w = ref.shape
        # LI-GHT: teach a 150 px crop round the centre, find it in the moved photo (rigid)
        c = ((w - 1) / 2.0, (h - 1) / 2.0)
        half = 75
        x0, y0 = int(c[0]) - half + 1, int(c[1]) - half + 1
        crop = ref[y0:y0 + 2 * half, x0:x0 + 2 * half]
        origin = (c[0] - x0, c[1] - y0)
        pos, ang, det, times = [], [], 0, []
        try:
            model = vision.LIGHT.from_template(crop, origin=origin)
        except vision.VisionInputError:
            model = None
        motions = tx.motions(name, seeds, similarity=False, max_shift=20.0)
        for k, m in enumerate(motions):
            img = tx.warp(name, m, noise=1.0, rng=np.random.default_rng(seeds[k]))
            truth = m.apply(np.array([c]))[0]
            if model is None:
                continue
            t0 = time.perf_counter()
            hits = model.find(img, max_matches=1)
            times.append((time.perf_counter() - t0) * 1e3)
            if hits and np.hypot(hits[0].x - truth[0], hits[0].y - truth[1]) < 5:
                det += 1
                pos.append(float(np.hypot(hits[0].x - truth[0], hits[0].y - truth[1])))
                ang.append(abs((hits[0].angle - m.angle + 180) % 360 - 180))
        # edges and corners: measured in the reference and in the moved photo, compared
        # through the known motion (similarity); the error combines two measurements
        sim_m = tx.motions(name, seeds[:4], similarity=True, max_angle=30.0)
        e_err, c_err = [], []
        px = edge_pixels(ref, margin=12, relative=0.35)
        from vision.zernike_corners import intersection_measures
        if len(px):
            straight = np.abs(intersection_measures(ref, px).corner) < 0.05
            px = px[straight][:400]
        est = vision.refine_edge_points(ref, px) if len(px) else np.zeros((0, 2))
        from vision.zernike import estimate_edges
        normals = estimate_edges(ref, px, "zernike7").normal if len(px) else np.zeros(0)
        corners = vision.harris_corners(ref, 0.05, border=16)[:60]
        refine = getattr(vision, "refine_intersections", None)
        if refine is None:
            from vision.zernike_corners import refine_intersections as refine
        c_ref = refine(ref, corners) if len(corners) else corners
        for k, m in enumerate(sim_m):
            img = tx.warp(name, m, noise=1.0, rng=np.random.default_rng(seeds[k] + 1))
            if len(est):
                mapped = m.apply(est)
                a = np.deg2rad(-m.angle)  # screen CCW -> math angle in y-down axes
                nrm = normals + a
                ok = (mapped[:, 0] > 8) & (mapped[:, 0] < w - 9) & (mapped[:, 1] > 8) & \
                     (mapped[:, 1] < h - 9)
                q = vision.refine_edge_points(img, np.rint(mapped[ok]))
                nn = np.stack([np.cos(nrm[ok]), np.sin(nrm[ok])], axis=1)
                d = np.abs(np.einsum("ij,ij->i", q - mapped[ok], nn))
                e_err += d[d < 1.0].tolist()
            if len(c_ref):
                mapped = m.apply(c_ref)
                ok = (mapped[:, 0] > 16) & (mapped[:, 0] < w - 17) & (mapped[:, 1] > 16) & \
                     (mapped[:, 1] < h - 17)
                q = refine(img, np.rint(mapped[ok]))
                d = np.hypot(*(q - mapped[ok]).T)
                c_err += d[d < 1.5].tolist()
        steps = {}
        for source in ("upsampled", "native"):
            for support, noise in (("contour", 1.0), ("point", 1.0), ("contour", 0.0)):
                e = texture_edge_pairs(name, seeds, source, support, noise=noise)
                key = f"step_{source}_{support}" + ("_noisefree" if noise == 0 else "")
                steps[f"{key}_n"] = len(e)
                steps[f"{key}_median"] = float(np.median(e)) if e else float("nan")
                steps[f"{key}_single"] = _mean(e) / np.sqrt(2.0)
            steps[f"step_{source}_crb"] = texture_edge_crb(name, seeds, source)
        for source in ("upsampled", "native"):
            e, tried = texture_corner_pairs(name, seeds, source)
            steps[f"corner_{source}_n"] = len(e)
            steps[f"corner_{source}_tried"] = tried
            steps[f"corner_{source}_median"] = float(np.median(e)) if e else float("nan")
            steps[f"corner_{source}_single"] = _mean(e) / np.sqrt(2.0)
        rows.append({"photo": name, **steps, "light_n": len(motions), "light_found": det,
                     "light_pos_mean": _mean(pos), "light_ang_mean": _mean(ang),
                     "light_median_ms": float(np.median(times)) if times else float("nan"),
                     "edge_pair_median": float(np.median(e_err)) if e_err else float("nan"),
                     "edge_pair_mean": _mean(e_err), "edge_n": len(e_err),
                     "corner_pair_median": float(np.median(c_err)) if c_err else float("nan"),
                     "corner_pair_mean": _mean(c_err), "corner_n": len(c_err)})
    return {"rows": rows}


def _kind_errors(drawer: cs.Drawer, seeds: Sequence[int], cond: cs.Condition, kind: str,
                 correct: Correction | None = None) -> list[float]:
    """|error| (px) of the edge (``"straight"``, ``"curved"``) or corner (``"L"``, ``"X"``)
    scenes of ``kind``, each frame after ``correct`` if given."""
    if kind in ("straight", "curved"):
        return edge_errors(drawer, seeds, cond, kind, correct=correct)
    return corner_errors(drawer, seeds, cond, kind, correct=correct)


def flat_corrector(cond: cs.Condition, order: int | None = None) -> Correction:
    """Each frame divided by the second renderer's flat field for its size under ``cond``
    (:func:`benchmarks.corpus.scenes.flat_field`: 16 blank frames, per pixel or of degree
    ``order``)."""
    def correct(image: np.ndarray) -> np.ndarray:
        return cs.flat_field(cond, image.shape, order=order).correct(image)
    return correct


# -- real-texture surfaces --------------------------------------------------------------------

SURFACE_CONTRASTS = (0.01, 0.02)  # texture std relative to the region's grey level


def eval_surfaces(seeds: Sequence[int], edge_seeds: Sequence[int] | None = None) -> Result:
    """Edges and corners drawn with exact truth on surfaces textured by each photograph
    (:mod:`benchmarks.corpus.surfaces`), blur 0.8, noise 0 and 1; contrast 0 is the same
    pipeline untextured, for reference. Edges on ``edge_seeds`` (default ``seeds``): every
    point of an edge frame shares one band of texture, so a frame is one sample: 8 frames left
    a photo's mean up to 1.6x off that of 40 (coins at 1 %, noise-free: 0.0077 against
    0.0047 px)."""
    rows = []
    cells = [(tx.PHOTOS[0], 0.0)] + [(p, c) for c in SURFACE_CONTRASTS for p in tx.PHOTOS]
    for photo, contrast in cells:
        surface = surf.Surface(photo, contrast)
        photo_cov = surface_bound.texture_autocovariance(photo, np.random.default_rng(7))
        for noise in (0.0, 1.0):
            cond = cs.Condition(blur=0.8, noise=noise)
            for kind in ("straight", "curved", "L", "X"):
                frames = seeds if kind in ("L", "X") or edge_seeds is None else edge_seeds
                e = _kind_errors(surface, frames, cond, kind)
                row = {"photo": photo if contrast else "none", "contrast": contrast,
                       "noise": noise, "kind": kind, "n": len(e), "mean": _mean(e),
                       "max": _max(e)}
                if kind in ("L", "X"):
                    row["bound"] = _mean([surface_bound.apex_bound(kind, s, photo_cov, contrast,
                                                                   noise) for s in seeds])
                elif kind == "straight":
                    row["bound"] = surface_bound.edge_bound(photo_cov, contrast, noise)
                rows.append(row)
    return {"rows": rows}


# -- uneven light ------------------------------------------------------------------------------

SHADING_RAMPS = (0.1, 0.3)  # the own renderer's gain change across the frame; the second's
#                             vignetting


def eval_shading(seeds: Sequence[int]) -> Result:
    """Edges and corners under uneven light (``Condition.ramp``), both renderers, blur 0.8,
    noise 0 and 1; on the second renderer also after a per-pixel flat field from 16 blank
    frames (``flat`` "pixel"; also evenly lit, where it takes out the PRNU)."""
    rows = []
    cells: list[tuple[cs.Renderer, float, str | None]] = [
        (renderer, ramp, None) for renderer in cs.RENDERERS for ramp in SHADING_RAMPS]
    cells += [("second", 0.0, None)] + [("second", ramp, "pixel")
                                         for ramp in (0.0, *SHADING_RAMPS)]
    for renderer, ramp, flat in cells:
        for noise in (0.0, 1.0):
            cond = cs.Condition(blur=0.8, noise=noise, ramp=ramp)
            correct = flat_corrector(cond) if flat else None
            for kind in ("straight", "curved", "L", "X"):
                e = _kind_errors(renderer, seeds, cond, kind, correct)
                rows.append({"renderer": renderer, "ramp": ramp, "flat": flat, "noise": noise,
                             "kind": kind, "n": len(e), "mean": _mean(e), "max": _max(e)})
    return {"rows": rows}


# -- report ----------------------------------------------------------------------------------

def _print_section(name: str, result: Result) -> None:
    print(f"\n## {name}")
    for r in result["rows"]:
        parts = []
        for k, v in r.items():
            if k in ("phases", "errors"):
                continue
            if isinstance(v, float):
                parts.append(f"{k}={v:.4g}")
            elif isinstance(v, list):
                parts.append(f"{k}=[{', '.join(f'{x:+.4f}' for x in v)}]")
            else:
                parts.append(f"{k}={v}")
        print("  " + " ".join(parts))
        if r.get("errors"):
            print("     errors: " + "; ".join(r["errors"])[:200])


def summary(results: dict[str, Result]) -> list[tuple[str, str, str, str, str]]:
    """The issue's target table: (measure, own, second, real texture, target)."""
    out: list[tuple[str, str, str, str, str]] = []

    def by(section: str, **keys: Any) -> list[dict[str, Any]]:
        return [r for r in results.get(section, {}).get("rows", [])
                if all(r.get(k) == v for k, v in keys.items())]

    def fmt(v: float, unit: str = "", digits: int = 4) -> str:
        return "—" if not np.isfinite(v) else f"{v:.{digits}f}{unit}"

    if "edges" in results:
        cells = []
        for rnd in cs.RENDERERS:
            rows = by("edges", renderer=rnd, noise=1.0)
            cells.append("; ".join(f"{r['kind'][0]} b{r['blur']} {r['mean']:.4f} "
                                   f"(CRB {r['crb_contour_mean']:.4f}; point "
                                   f"{r['point_mean']:.4f}, CRB {r['crb6_mean']:.4f})"
                                   for r in rows))
        out.append(("edges zernike7 mean, noise 1 (straight s / curved c), contour support "
                    "(its CRB, 6 unknowns); point support (its CRB, 6 unknowns, r = 4)",
                    cells[0], cells[1], "", "<= 0.005 px, <= 3x CRB"))
        cells = []
        for rnd in cs.RENDERERS:
            rows = by("edges", renderer=rnd, noise=0.0)
            cells.append("; ".join(f"{r['kind'][0]} b{r['blur']} {r['mean']:.4f} (point "
                                   f"{r['point_mean']:.4f})" for r in rows))
        out.append(("edges zernike7 mean, noise-free", cells[0], cells[1], "", "<= 0.005 px"))
    if "bias" in results:
        for q in (False, True):
            cells = [fmt(max(r["max_abs"] for r in by("bias", renderer=rnd, quantised=q)))
                     for rnd in cs.RENDERERS]
            out.append((f"edge bias, max |mean| over phase x blur 0.5-1.8, "
                        f"{'8-bit' if q else 'float'} images", *cells, "", "—"))
    if "corners" in results:
        cells = []
        for rnd in cs.RENDERERS:
            cells.append("; ".join(f"{r['kind']} n{r['noise']:g} {r['mean']:.4f}/{r['max']:.4f}"
                                   for r in by("corners", renderer=rnd)))
        tex = results.get("texture", {}).get("rows", [])
        t = fmt(_mean([r["corner_pair_median"] for r in tex])) if tex else ""
        out.append(("L-corners / X-junctions mean/max", *cells, t + " (pair median)" if t else "",
                    "<= 0.01 px"))
    if "pads" in results:
        cells = ["; ".join(f"gap {r['gap']:g} n{r['noise']:g} {r['mean']:.4f}/{r['max']:.3f}"
                           for r in by("pads", renderer=rnd)) for rnd in cs.RENDERERS]
        out.append(("corners of a pad beside another, mean/max (the gap of 10 px is the pad "
                    "alone)", *cells, "", "—"))
    if "components" in results:
        cells_f, cells_o, cells_a = [], [], []
        for rnd in cs.RENDERERS:
            rows = [r for r in by("components", renderer=rnd) if r["family"] != "blank"]
            n = sum(r["n"] for r in rows)
            f = sum(r["found"] for r in rows)
            cells_f.append(f"{100 * f / max(n, 1):.0f} % ({f}/{n})")
            offs = [r["offset_mean"] for r in rows if r["found"]]
            angs = [r["angle_mean"] for r in rows if r["found"]]
            cells_o.append(fmt(_mean(offs)) + f" (worst design {fmt(_max(offs))})")
            cells_a.append(fmt(_mean(angs)) + f" (worst design {fmt(_max(angs))})")
            blank = by("components", renderer=rnd, family="blank")
            if blank:
                cells_f[-1] += f"; no-component refused {blank[0]['refused']}/{blank[0]['n']}"
        out.append(("component library found (lead >= 3 px)", *cells_f, "", "100 %"))
        out.append(("component deflection mean (deg)", *cells_a, "", "<= 0.02"))
        out.append(("component offset mean (px)", *cells_o, "", "<= 0.01"))
    if "marks" in results:
        cf, cp = [], []
        for rnd in cs.RENDERERS:
            rows = by("marks", renderer=rnd)
            n = sum(r["n"] for r in rows)
            f = sum(r["found"] for r in rows)
            cf.append(f"{100 * f / max(n, 1):.0f} % ({f}/{n})")
            angs = [r["ang_mean"] for r in rows if r["found"] and np.isfinite(r["ang_mean"])]
            cp.append(f"{fmt(_mean([r['pos_mean'] for r in rows if r['found']]))} px, "
                      f"{fmt(_mean(angs))} deg")
        out.append(("marks found (all designs, polarities)", *cf, "", "100 %"))
        out.append(("marks at noise 5: centre, angle mean", *cp, "", "<= 0.02 px, 0.02 deg"))
    if "light" in results:
        cells_t, cells_a, cells_g = [], [], []
        for rnd in cs.RENDERERS:
            rows = [r for r in by("light", renderer=rnd) if r["suite"] != "grid"]
            cells_t.append("; ".join(f"{r['suite']} {r['median_ms']:.1f}/{r['max_ms']:.1f} "
                                     f"(cpu {r['cpu_median_ms']:.1f}/{r['cpu_max_ms']:.1f})"
                                     for r in rows))
            cells_a.append("; ".join(f"{r['suite']} {r['pos_mean']:.4f}/{r['ang_mean']:.4f} "
                                     f"{r['detected']}/{r['dies']}" for r in rows))
            g = by("light", renderer=rnd, suite="grid")
            cells_g.append(f"{g[0]['median_ms']:.1f} ms (cpu {g[0]['cpu_median_ms']:.1f}), "
                           f"{g[0]['detected']}/{g[0]['dies']}, "
                           f"FP {g[0]['false_positives']}" if g else "")
        tex = results.get("texture", {}).get("rows", [])
        t_t = "; ".join(f"{r['photo']} {r['light_median_ms']:.1f}" for r in tex)
        t_a = "; ".join(f"{r['photo']} {r['light_pos_mean']:.4f}/{r['light_ang_mean']:.4f} "
                        f"{r['light_found']}/{r['light_n']}" for r in tex)
        out.append(("LI-GHT one die, median/max ms", *cells_t, t_t, "<= 8 / 15 ms"))
        out.append(("LI-GHT accuracy px/deg mean, found", *cells_a, t_a, "<= 0.01 / 0.01"))
        out.append(("LI-GHT 8-die grid", *cells_g, "", "<= 25 ms"))
        cells_m = []
        for rnd in cs.RENDERERS:
            m = by("light", renderer=rnd, suite="missing")
            cells_m.append(f"score - visible {m[0]['score_minus_visible_mean']:+.3f} mean, "
                           f"{m[0]['score_minus_visible_max']:.3f} max; visible "
                           f"{min(m[0]['visible']):.2f}-{max(m[0]['visible']):.2f}"
                           if m and "visible" in m[0] else "")
        out.append(("LI-GHT missing 30-45 %: score vs visible fraction", *cells_m, "",
                    "score tracks the visible fraction"))
    if "texture" in results:
        tex = results["texture"]["rows"]
        out.append(("real texture: edge pair |d| median (all straight-ish edge pixels, the "
                    "old measure)", "", "",
                    "; ".join(f"{r['photo']} {r['edge_pair_median']:.4f}" for r in tex),
                    "same as synthetic"))
        for source in ("upsampled", "native"):
            for support, noise in (("contour", "noise 1"), ("point", "noise 1"),
                                   ("contour", "noise-free")):
                key = f"step_{source}_{support}" + ("_noisefree" if noise == "noise-free"
                                                    else "")
                out.append((f"real texture, genuine step edges, {source} source, {support} "
                            f"support, {noise}: one measurement (pair mean / sqrt 2), pair "
                            "median, n",
                            "", "", "; ".join(
                                f"{r['photo']} {fmt(r[key + '_single'])} / "
                                f"{fmt(r[key + '_median'])} n{r[key + '_n']}" for r in tex),
                            "<= 0.005 px"))
            out.append((f"real texture, genuine step edges, {source} source, noise 1: "
                        "Cramer-Rao bound of one measurement (six unknowns, pixels within "
                        "4 px, at the fitted step and blur)", "", "", "; ".join(
                            f"{r['photo']} {fmt(r[f'step_{source}_crb'])}" for r in tex),
                        "<= 3x CRB"))
        for source in ("upsampled", "native"):
            key = f"corner_{source}"
            out.append((f"real texture, genuine L-corners / X-junctions (wedge fit), {source} "
                        "source: one measurement (pair mean / sqrt 2), pair median, n of "
                        "Harris corners tried", "", "", "; ".join(
                            f"{r['photo']} {fmt(r[key + '_single'])} / "
                            f"{fmt(r[key + '_median'])} n{r[key + '_n']}/{r[key + '_tried']}"
                            for r in tex), "<= 0.01 px"))
    if "surfaces" in results:
        for contrast in (0.0, *SURFACE_CONTRASTS):
            for noise in (0.0, 1.0):
                rows = by("surfaces", contrast=contrast, noise=noise)
                kinds = ("straight", "curved", "L", "X")
                cell = "; ".join(
                    f"{k} {_mean([r['mean'] for r in rows if r['kind'] == k]):.4f} (worst "
                    f"photo {_max([r['mean'] for r in rows if r['kind'] == k]):.4f}"
                    + (f", bound {_mean([r['bound'] for r in rows if r['kind'] == k]):.4f})"
                       if k != "curved" else ")")
                    for k in kinds)
                what = (f"photo texture {100 * contrast:g} %" if contrast
                        else "untextured (same pipeline)")
                out.append((f"real-texture surfaces, drawn edges / L-corners / X-junctions, "
                            f"{what}, noise {noise:g}: mean over the photos", "", "", cell,
                            "<= 0.005 px edges, <= 0.01 px corners"))
    if "shading" in results:
        for ramp in SHADING_RAMPS:
            for noise in (0.0, 1.0):
                cells = ["; ".join(f"{r['kind']} {r['mean']:.4f}" for r in
                                   by("shading", renderer=rnd, ramp=ramp, noise=noise,
                                      flat=None))
                         for rnd in cs.RENDERERS]
                out.append((f"uneven light: gain ramp (own) / vignetting (second) {ramp:g}, "
                            f"noise {noise:g}: straight, curved edges, L, X mean", *cells, "",
                            "<= 0.005 px edges, <= 0.01 px corners"))
        for ramp in (0.0, *SHADING_RAMPS):
            for noise in (0.0, 1.0):
                pairs = zip(*(by("shading", renderer="second", ramp=ramp, noise=noise,
                                 flat=flat) for flat in (None, "pixel")), strict=True)
                cell = "; ".join(f"{raw['kind']} {raw['mean']:.4f} -> {fixed['mean']:.4f}"
                                 for raw, fixed in pairs)
                out.append((f"vignetting {ramp:g}, noise {noise:g}, raw -> after a flat field "
                            f"(16 blank frames, per pixel): straight, curved edges, L, X mean",
                            "", cell, "", "<= 0.005 px edges, <= 0.01 px corners"))
    return out


SECTIONS = ("edges", "bias", "corners", "pads", "components", "marks", "light", "texture",
            "surfaces", "shading")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.vision_corpus",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer seeds per cell")
    parser.add_argument("--dev", action="store_true",
                        help="development seeds (DEV_SEEDS) instead of the evaluation seeds")
    parser.add_argument("--only", nargs="*", choices=SECTIONS, default=list(SECTIONS))
    parser.add_argument("--out", type=Path, default=Path("bench-out/vision"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    n = {"edges": 6, "bias": 0, "corners": 12, "pads": 6, "components": 2, "marks": 3,
         "light": 6, "texture": 4, "surfaces": 3, "surface edges": 3,
         "shading": 4} if args.quick else {
             "edges": 20, "bias": 0, "corners": 40, "pads": 20, "components": 5, "marks": 8,
             "light": 15, "texture": 8, "surfaces": 8, "surface edges": 40, "shading": 12}
    results: dict[str, Result] = {}
    t_start = time.perf_counter()
    for section in args.only:
        seeds = (DEV_SEEDS if args.dev else EVAL_SEEDS)[:n[section]]
        t0 = time.perf_counter()
        if section == "edges":
            results[section] = eval_edges(seeds)
        elif section == "bias":
            results[section] = eval_bias(args.quick)
        elif section == "corners":
            results[section] = eval_corners(seeds)
        elif section == "pads":
            results[section] = eval_pads(seeds)
        elif section == "components":
            results[section] = eval_components(seeds)
        elif section == "marks":
            results[section] = eval_marks(seeds)
        elif section == "light":
            results[section] = eval_light(seeds)
        elif section == "texture":
            results[section] = eval_texture(seeds)
        elif section == "surfaces":
            edge_seeds = (DEV_SEEDS if args.dev else EVAL_SEEDS)[:n["surface edges"]]
            results[section] = eval_surfaces(seeds, edge_seeds)
        elif section == "shading":
            results[section] = eval_shading(seeds)
        print(f"  {section}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        _print_section(section, results[section])
    which = "development" if args.dev else "evaluation"
    print(f"\n# vision corpus ({which} seeds), {os.cpu_count()} CPUs, load average "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}, cv2 {cv2.__version__}, "
          f"{time.perf_counter() - t_start:.0f} s")
    table = summary(results)
    print("| measure | own renderer | second renderer | real texture | target |")
    print("|---|---|---|---|---|")
    for row in table:
        print("| " + " | ".join(row) + " |")
    results["table"] = {"rows": [list(r) for r in table]}
    results["machine"] = {"rows": [{"load": os.getloadavg(), "cpus": os.cpu_count(),
                                    "median_of": statistics.__name__}]}
    (args.out / "corpus.json").write_text(json.dumps(results, indent=1, default=float))
    print(f"\nwrote {args.out / 'corpus.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
