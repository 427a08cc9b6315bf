"""Scenes for the sub-pixel tests and benchmark: the paper's Fig. 7 edges, Fig. 8 lattice, a
TQFP48-like lead component and substrate cross marks, all with exact ground truth.

Everything is rendered by exact area coverage (:mod:`tests.support.scenes`) and smoothed by
a Gaussian of ``EDGE_BLUR`` px, standing in for the paper's "edge smoothing". Two ways:

* ``optics=True`` (default): blur *before* the pixels integrate, as a lens does: the scene is
  rendered at ``SUPERSAMPLE`` x resolution, blurred there, and binned to pixels;
* ``optics=False``: ``scenes.blur`` on the rendered pixels. Blurring after area sampling is a
  discrete filter of a sharp pixel image, so each pixel still holds a sharp sub-pixel step; the
  sub-pixel estimators then see a phase-dependent bias (up to ~0.013 px for the improved
  method on axis-aligned edges, see the benchmark) that a real camera does not produce.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tests.support import scenes

EDGE_BLUR = 0.8  # px, Gaussian sigma of the "edge smoothing"
DARK, BRIGHT = 30.0, 200.0
SUPERSAMPLE = 4


def render_blurred(shape: tuple[int, int], layers: list[tuple[np.ndarray, float]],
                   background: float, blur: float, optics: bool = True) -> np.ndarray:
    """Render polygon layers (px) with Gaussian smoothing ``blur`` px; see the module doc."""
    if not optics or blur <= 0:
        return scenes.blur(scenes.render(shape, layers, background), blur)
    s = SUPERSAMPLE
    # fine pixel u covers [u - 0.5, u + 0.5]; coarse pixel i = fine pixels s*i .. s*i + s - 1
    fine_layers = [(np.asarray(poly) * s + (s - 1) / 2.0, level) for poly, level in layers]
    fine = scenes.blur(scenes.render((shape[0] * s, shape[1] * s), fine_layers, background),
                       blur * s)
    return fine.reshape(shape[0], s, shape[1], s).mean(axis=(1, 3))


@dataclass(frozen=True)
class EdgeScene:
    """An image, pixel-level edge points (N, 2) and the signed distance to the true edge."""

    image: np.ndarray
    pixels: np.ndarray
    truth: object  # callable (N, 2) -> (N,) distances to the true edge

    def errors(self, points: np.ndarray) -> np.ndarray:
        """Absolute distances (N,) px from ``points`` to the true edge."""
        return np.abs(self.truth(points))  # type: ignore[operator]


def _half_plane(p0: np.ndarray, normal: np.ndarray, size: float = 2000) -> np.ndarray:
    t = np.array([-normal[1], normal[0]])
    return np.array([p0 + size * t, p0 + size * t + size * normal, p0 - size * t + size * normal,
                     p0 - size * t])


def straight_edge(angle_deg: float, offset: float, n_points: int = 40,
                  blur: float = EDGE_BLUR, shape: tuple[int, int] = (120, 120),
                  optics: bool = True) -> EdgeScene:
    """Edge whose bright-side normal points at ``angle_deg`` (image axes, y down) through
    (60 + offset * n); pixel points = pixels nearest the edge along it."""
    a = np.deg2rad(angle_deg)
    n = np.array([np.cos(a), np.sin(a)])
    t = np.array([-n[1], n[0]])
    p0 = np.array([shape[1] / 2.0, shape[0] / 2.0]) + offset * n
    img = render_blurred(shape, [(_half_plane(p0, n, 200), BRIGHT)], DARK, blur, optics)
    s = np.linspace(-25.0, 25.0, n_points)
    on_edge = p0[None, :] + s[:, None] * t[None, :]
    pixels = np.floor(on_edge + 0.5)
    return EdgeScene(img, pixels, lambda q: (np.asarray(q) - p0) @ n)


def round_edge(radius: float = 30.0, centre: tuple[float, float] = (60.3, 59.6),
               blur: float = EDGE_BLUR, n_points: int = 40, optics: bool = True) -> EdgeScene:
    """Bright disc; pixel points nearest the circle at ``n_points`` angles."""
    c = np.asarray(centre)
    img = render_blurred((120, 120), [(scenes.circle(radius, centre, 2880), BRIGHT)], DARK,
                         blur, optics)
    ang = np.linspace(0, 2 * np.pi, n_points, endpoint=False) + 0.1
    on_edge = c + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    pixels = np.floor(on_edge + 0.5)
    return EdgeScene(img, pixels, lambda q: np.hypot(*(np.asarray(q) - c).T) - radius)


def lattice(angle_deg: float = 0.0, seed: int = 0, blur: float = EDGE_BLUR,
            cells: int = 3, pitch: float = 100.0, side: float = 60.0, optics: bool = True
            ) -> tuple[np.ndarray, np.ndarray]:
    """Fig. 8-like lattice of ``cells`` x ``cells`` bright squares: (image, corners (M, 2))."""
    rng = np.random.default_rng(seed)
    size = int(pitch * cells + 60)
    layers = []
    corners = []
    for i in range(cells):
        for j in range(cells):
            cx = 80 + i * pitch + rng.uniform(-0.5, 0.5)
            cy = 80 + j * pitch + rng.uniform(-0.5, 0.5)
            poly = scenes.place(scenes.rectangle(side, side), cx, cy, angle_deg)
            layers.append((poly, BRIGHT))
            corners.append(poly)
    img = render_blurred((size, size), layers, DARK, blur, optics)
    return img, np.concatenate(corners)


# TQFP48-P-0707-0.5: 7 x 7 mm body, 12 leads per side at 0.5 mm pitch, 0.22 mm wide, span 9 mm.
PX_PER_MM = 30.0
LEADS_PER_SIDE = 12
BODY, PITCH, LEAD_W, LEAD_L = 7.0, 0.5, 0.24, 1.0  # mm
BODY_GREY, LEAD_GREY, BACKGROUND = 55.0, 215.0, 20.0


def tqfp48_polygons() -> list[tuple[np.ndarray, float]]:
    """Model polygons (about the component centre, px) with grey levels: body, then leads."""
    s = PX_PER_MM
    layers = [(scenes.rectangle(BODY * s, BODY * s), BODY_GREY)]
    lead = scenes.rectangle(LEAD_L * s, LEAD_W * s)  # lead pointing along x
    reach = (BODY / 2 + LEAD_L / 2) * s
    for side in range(4):
        for k in range(LEADS_PER_SIDE):
            along = (k - (LEADS_PER_SIDE - 1) / 2) * PITCH * s
            local = lead + np.array([reach, along])
            layers.append((scenes.place(local, 0.0, 0.0, 90.0 * side), LEAD_GREY))
    return layers


def tqfp48(x: float, y: float, angle_deg: float, shape: tuple[int, int] = (360, 360),
           blur: float = EDGE_BLUR, noise: float = 0.0, seed: int = 0,
           optics: bool = True) -> np.ndarray:
    """TQFP48-like component, centre at (x, y) px, rotated ``angle_deg`` (CCW on screen)."""
    layers = [(scenes.place(poly, x, y, angle_deg), level) for poly, level in tqfp48_polygons()]
    img = render_blurred(shape, layers, BACKGROUND, blur, optics)
    if noise > 0:
        img = scenes.noise(img, noise, np.random.default_rng(seed))
    return scenes.to_uint8(img)


def die(x: float, y: float, angle_deg: float, size: tuple[float, float] = (140.0, 90.0),
        shape: tuple[int, int] = (240, 240), noise: float = 0.0, seed: int = 0,
        optics: bool = True) -> np.ndarray:
    """A bare rectangular die (bright) on a dark nozzle background."""
    poly = scenes.place(scenes.rectangle(*size), x, y, angle_deg)
    img = render_blurred(shape, [(poly, 190.0)], 25.0, EDGE_BLUR, optics)
    if noise > 0:
        img = scenes.noise(img, noise, np.random.default_rng(seed))
    return scenes.to_uint8(img)


def cross(x: float, y: float, angle_deg: float, length: float = 90.0, width: float = 12.0,
          shape: tuple[int, int] = (240, 320), bright: bool = True, noise: float = 5.0,
          gradient: float = 0.0, seed: int = 0, blur: float = 1.0,
          optics: bool = True) -> np.ndarray:
    """Substrate cross mark: two perpendicular bars centred at (x, y), rotated ``angle_deg``."""
    fg, bg = (180.0, 60.0) if bright else (50.0, 170.0)
    bar = scenes.rectangle(length, width)
    layers = [(scenes.place(bar, x, y, angle_deg), fg),
              (scenes.place(bar, x, y, angle_deg + 90.0), fg)]
    img = render_blurred(shape, layers, bg, blur, optics)
    if gradient:
        img = scenes.light(img, 1.0, gradient)
    img = scenes.noise(img, noise, np.random.default_rng(seed))
    return scenes.to_uint8(img)
