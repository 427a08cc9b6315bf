"""Benchmark scenes: exact area-coverage rendering of a synthetic die (for ``vision.bench``).

``vision`` may not import ``sim`` (layering contract), so the rasteriser below repeats the
algorithm of ``sim.raster`` (exact polygon area coverage per pixel: an edge placed at
x = 100.3 really sits there). The die is the one the unit tests use: a 180 px body with pads,
an off-centre logo and a corner dot, so its angle is unique over 360 degrees.

Pixel (0, 0)'s centre is (0.0, 0.0), x right, y down; angles in degrees counter-clockwise on
screen (``cv2.getRotationMatrix2D``'s sense).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

Layers = list[tuple[np.ndarray, float]]
BACKGROUND = 40.0


def coverage(shape: tuple[int, int], polygon: np.ndarray) -> np.ndarray:
    """Fraction (h, w) of each pixel covered by ``polygon`` (N, 2), in [0, 1]."""
    h, w = shape
    pts = np.asarray(polygon, dtype=np.float64) + 0.5  # pixel i now spans [i, i + 1]
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
        raise ValueError("polygon must be an (N >= 3, 2) array of (x, y) points")
    # clip x to the image; area left of x = 0 is folded into column 0's cover, which is
    # what we want: cover accumulates from the left edge.
    p0 = pts
    p1 = np.roll(pts, -1, axis=0)
    area = np.zeros((h, w + 2), dtype=np.float64)
    cover = np.zeros((h, w + 2), dtype=np.float64)
    xs0, ys0, xs1, ys1 = _split_at_grid(p0, p1)
    dy = ys1 - ys0
    keep = dy != 0.0
    xs0, ys0, xs1, ys1, dy = xs0[keep], ys0[keep], xs1[keep], ys1[keep], dy[keep]
    ym = 0.5 * (ys0 + ys1)
    xm = 0.5 * (xs0 + xs1)
    row = np.floor(ym).astype(np.int64)
    inside = (row >= 0) & (row < h)
    row, xm, dy = row[inside], xm[inside], dy[inside]
    xm_clamped = np.clip(xm, -1.0, w + 0.0)
    col = np.floor(xm_clamped).astype(np.int64)  # -1 .. w
    frac = xm_clamped - col
    # shift columns by one so column -1 (left of the image) is index 0
    np.add.at(area, (row, col + 1), dy * (1.0 - frac))
    np.add.at(cover, (row, np.minimum(col + 2, w + 1)), dy)
    total = area + np.cumsum(cover, axis=1)
    return np.abs(total[:, 1 : w + 1]).clip(0.0, 1.0)


def _split_at_grid(
    p0: np.ndarray, p1: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split segments p0->p1 at every integer x and y crossing, so each piece lies in one cell."""
    x0, y0 = p0[:, 0], p0[:, 1]
    x1, y1 = p1[:, 0], p1[:, 1]
    pieces_t: list[np.ndarray] = []
    seg_ids: list[np.ndarray] = []
    for a0, a1 in ((x0, x1), (y0, y1)):
        lo = np.minimum(a0, a1)
        hi = np.maximum(a0, a1)
        first = np.floor(lo) + 1.0
        counts = np.maximum(np.ceil(hi) - first, 0).astype(np.int64)
        ids = np.repeat(np.arange(len(a0)), counts)
        if len(ids):
            offsets = np.arange(len(ids)) - np.repeat(np.cumsum(counts) - counts, counts)
            values = first[ids] + offsets
            span = (a1 - a0)[ids]
            t = (values - a0[ids]) / span
            pieces_t.append(t)
            seg_ids.append(ids)
    n = len(x0)
    all_ids = np.concatenate([np.arange(n), np.arange(n), *seg_ids])
    all_t = np.concatenate([np.zeros(n), np.ones(n), *pieces_t])
    order = np.lexsort((all_t, all_ids))
    all_ids, all_t = all_ids[order], all_t[order]
    same = all_ids[:-1] == all_ids[1:]
    ids = all_ids[:-1][same]
    ta, tb = all_t[:-1][same], all_t[1:][same]
    dx, dyv = (x1 - x0)[ids], (y1 - y0)[ids]
    return x0[ids] + ta * dx, y0[ids] + ta * dyv, x0[ids] + tb * dx, y0[ids] + tb * dyv


def coverage_window(
    shape: tuple[int, int], polygon: np.ndarray
) -> tuple[slice, slice, np.ndarray] | None:
    """Coverage of ``polygon`` restricted to its bounding box inside the image.

    Returns (rows, cols, fractions) with ``fractions`` of shape (len(rows), len(cols)), or
    None when the polygon lies wholly outside the image.
    """
    h, w = shape
    pts = np.asarray(polygon, dtype=np.float64)
    x_lo = max(int(np.floor(pts[:, 0].min() + 0.5)), 0)
    x_hi = min(int(np.floor(pts[:, 0].max() + 0.5)) + 1, w)
    y_lo = max(int(np.floor(pts[:, 1].min() + 0.5)), 0)
    y_hi = min(int(np.floor(pts[:, 1].max() + 0.5)) + 1, h)
    if x_lo >= x_hi or y_lo >= y_hi:
        return None
    local = pts - np.array([x_lo, y_lo], dtype=np.float64)
    fractions = coverage((y_hi - y_lo, x_hi - x_lo), local)
    return slice(y_lo, y_hi), slice(x_lo, x_hi), fractions


def render(
    shape: tuple[int, int],
    layers: Sequence[tuple[np.ndarray, float]],
    background: float | np.ndarray = 0.0,
) -> np.ndarray:
    """Paint polygons with grey levels over ``background``, later layers on top; float64 (h, w)."""
    image = np.broadcast_to(np.asarray(background, dtype=np.float64), shape).copy()
    for polygon, level in layers:
        window = coverage_window(shape, polygon)
        if window is None:
            continue
        rows, cols, c = window
        patch = image[rows, cols]
        patch += c * (float(level) - patch)
    return image


def rectangle(width: float, height: float, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    """Corners (4, 2) of a width x height rectangle centred on (cx, cy)."""
    w, h = width / 2.0, height / 2.0
    return np.array([[cx - w, cy - h], [cx + w, cy - h], [cx + w, cy + h], [cx - w, cy + h]])


def circle(radius: float, cx: float, cy: float, n: int = 240) -> np.ndarray:
    """Polygon (n, 2) approximating a circle."""
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.stack([cx + radius * np.cos(t), cy + radius * np.sin(t)], axis=1)


def place(points: np.ndarray, x: float, y: float, angle_deg: float) -> np.ndarray:
    """Model points (N, 2) about their origin moved to pose (x, y, angle)."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return points @ np.array([[c, s], [-s, c]]).T + np.array([x, y])


def die_layers() -> Layers:
    """The 180 px benchmark die: body, pads, logo block and a corner dot."""
    layers: Layers = [(rectangle(180, 180), 170.0)]
    for i in range(5):
        layers.append((rectangle(18, 14, -60 + 30 * i, -72), 230.0))
        layers.append((rectangle(18, 14, -60 + 30 * i, 72), 230.0))
    for cy in (-25.0, 25.0):
        layers.append((rectangle(14, 18, -72, cy), 230.0))
    layers.append((rectangle(56, 26, 20, 10), 100.0))
    layers.append((circle(8, 55, -40), 240.0))
    return layers


def template(layers: Layers, canvas: int = 220, blur: float = 0.8) -> np.ndarray:
    """The die at angle 0 centred on a ``canvas`` px square (origin = canvas centre)."""
    c = (canvas - 1) / 2.0
    img = render((canvas, canvas), [(place(p, c, c, 0.0), v) for p, v in layers], BACKGROUND)
    return _to_uint8(_blur(img, blur))


def occluder(x: float, y: float, angle: float, corner: int) -> tuple[np.ndarray, float]:
    """A grey block hiding one quarter (a 90x90 corner) of a die at pose (x, y, angle)."""
    sx, sy = [(-1, -1), (1, -1), (1, 1), (-1, 1)][corner % 4]
    return place(rectangle(92, 92, 45 * sx, 45 * sy), x, y, angle), 70.0


def scene(
    shape: tuple[int, int],
    dies: Sequence[tuple[float, float, float]],
    layers: Layers,
    rng: np.random.Generator,
    *,
    blur: float = 0.8,
    noise: float = 0.0,
    gain: float = 1.0,
    gradient: float = 0.0,
    occluders: Sequence[tuple[np.ndarray, float]] = (),
) -> np.ndarray:
    """Dies at poses (x, y, angle), occluders, blur, gain and x-ramp, noise; uint8."""
    all_layers: Layers = [(place(p, x, y, a), v) for x, y, a in dies for p, v in layers]
    all_layers.extend(occluders)
    img = _blur(render(shape, all_layers, BACKGROUND), blur)
    w = shape[1]
    ramp = 1.0 + gradient * (np.arange(w) / max(w - 1, 1) - 0.5)
    img = img * gain * ramp[None, :]
    if noise > 0:
        img = img + rng.normal(0.0, noise, img.shape)
    return _to_uint8(img)


def _blur(image: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0:
        return image
    return cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma,
                            borderType=cv2.BORDER_REPLICATE)


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)
