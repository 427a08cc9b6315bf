"""The corpus's second renderer: exact coverage on a fine grid, optics, then a sensor.

Built independently of ``sim/raster.py`` (which accumulates signed trapezoid areas per pixel
and blurs, if at all, after sampling). Here:

1. **Coverage on a fine grid** (``FINE`` = 8 cells per pixel and axis). A shape is a convex
   polygon or an exact disc. Each fine cell's coverage by a half-plane is the closed-form
   CDF of ``n . p`` for ``p`` uniform in the cell (the trapezoid law of two uniform variables),
   so a cell cut by one straight edge is exact. Cells cut by two edges (near a vertex) are
   point-sampled at 16 x 16 positions inside the cell (error <= 1/256 of a fine cell there).
   A disc uses the same formula with the tangent at the nearest circle point (the sagitta
   across a 1/8 px cell of an r >= 3 px disc is < 7e-4 fine cells).
2. **Painting**: shapes in order, ``img = img (1 - c) + grey c`` on the fine grid.
3. **Optics before sampling**: a Gaussian PSF of ``psf_sigma`` px applied on the fine grid.
4. **Area sampling**: the mean of each 8 x 8 block is the pixel (pixel (i, j)'s centre is
   (i, j); it covers [i - 0.5, i + 0.5]). Frames are processed in strips of rows, with a PSF
   halo, so an 800 x 800 frame needs ~0.1 GB at most.
5. **Sensor**: a vignetting ramp (relative illumination ``1 - vignetting (r / r_corner)^2``),
   PRNU (a fixed per-pixel gain pattern, 1 + N(0, prnu), from ``sensor_seed``), shot noise
   (Poisson in electrons, ``full_well`` electrons at grey 255), read noise (Gaussian, grey
   levels), rounding to uint8.

Conventions as in :mod:`vision`: (x, y) px, x right, y down.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

FINE = 8  # fine cells per pixel and axis
_VERTEX_SAMPLES = 16  # point samples per fine-cell side where two edges cut a cell
_STRIP = 96  # output rows per strip


class ShapeError(ValueError):
    """A corpus shape is not a convex polygon (N >= 3, 2) or a disc with a positive radius."""


@dataclass(frozen=True)
class Disc:
    """An exact disc: centre (cx, cy) px, radius r px."""

    cx: float
    cy: float
    r: float


Shape = np.ndarray | Disc
Layer = tuple[Shape, float]


@dataclass(frozen=True)
class Optics:
    """Optics and sensor of the second renderer.

    psf_sigma: Gaussian PSF sigma, px (applied before sampling); full_well: electrons at grey
    255 (shot noise; 0 = none); read_noise: grey levels rms; prnu: relative gain rms;
    vignetting: relative illumination drop at the frame corner; sensor_seed: seeds the PRNU
    pattern (a property of the camera, the same in every frame).
    """

    psf_sigma: float = 0.8
    full_well: float = 0.0
    read_noise: float = 0.0
    prnu: float = 0.0
    vignetting: float = 0.0
    sensor_seed: int = 1234

    def noise_at(self, grey: float) -> float:
        """Expected temporal noise rms (grey levels) at a mean grey level."""
        shot = 0.0 if self.full_well <= 0 else grey * 255.0 / self.full_well
        return float(np.sqrt(shot + self.read_noise**2))


def _cdf_square(s: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """P(n . q <= s) for q uniform in the unit square centred on 0, |n_x| = u, |n_y| = v."""
    a = 0.5 * (u + v)
    b = 0.5 * np.abs(u - v)
    uv = u * v
    small = uv < 1e-6

    def r2(t: np.ndarray) -> np.ndarray:
        return np.square(np.maximum(t, 0.0))

    with np.errstate(divide="ignore", invalid="ignore"):
        full = (r2(s + a) - r2(s + b) - r2(s - b) + r2(s - a)) / (2.0 * np.where(small, 1.0, uv))
    lin = np.clip(s / np.maximum(np.maximum(u, v), 1e-12) + 0.5, 0.0, 1.0)
    return np.clip(np.where(small, lin, full), 0.0, 1.0)


def _check_convex(poly: np.ndarray) -> np.ndarray:
    pts = np.asarray(poly, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3 or not np.all(np.isfinite(pts)):
        raise ShapeError(f"a polygon must be a finite (N >= 3, 2) array, got shape {pts.shape}")
    d = np.roll(pts, -1, axis=0) - pts
    cross = d[:, 0] * np.roll(d, -1, axis=0)[:, 1] - d[:, 1] * np.roll(d, -1, axis=0)[:, 0]
    if np.all(cross >= -1e-9):
        return pts
    if np.all(cross <= 1e-9):
        return pts[::-1].copy()
    raise ShapeError("polygon is not convex: split it into convex parts")


@functools.lru_cache(maxsize=1)
def _sub_offsets() -> np.ndarray:
    t = (np.arange(_VERTEX_SAMPLES) + 0.5) / _VERTEX_SAMPLES - 0.5
    xx, yy = np.meshgrid(t, t)
    return np.stack([xx.ravel(), yy.ravel()], axis=1)


def _cells_coverage(n: np.ndarray, c: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Coverage (M,) of fine cells centred at (gx, gy) (M,) by the half-planes n . p <= c."""
    dist = c[:, None] - (n[:, 0:1] * gx[None, :] + n[:, 1:2] * gy[None, :])  # (E, M)
    half = 0.5 * (np.abs(n[:, 0]) + np.abs(n[:, 1]))  # reach of each edge's band, fine cells
    band = np.abs(dist) < half[:, None]  # the edge line crosses the cell
    cover = (dist.min(axis=0) > 0).astype(np.float64)  # cells no edge line crosses
    cut = band.sum(axis=0)
    one = np.flatnonzero(cut == 1)
    if len(one):
        k = np.argmax(band[:, one], axis=0)
        s = dist[k, one]
        inside_others = np.all((dist[:, one] > 0) | band[:, one], axis=0)
        a = _cdf_square(s, np.abs(n[k, 0]), np.abs(n[k, 1]))
        cover[one] = np.where(inside_others, a, 0.0)
    multi = np.flatnonzero(cut >= 2)
    if len(multi):
        sub = _sub_offsets()
        px = gx[multi][:, None] + sub[None, :, 0]
        py = gy[multi][:, None] + sub[None, :, 1]
        inside = np.ones(px.shape, bool)
        for k in range(len(n)):
            inside &= n[k, 0] * px + n[k, 1] * py <= c[k]
        cover[multi] = inside.mean(axis=1)
    return cover


_BLOCK = 8  # fine cells per block side in the inside / outside / boundary pre-pass


def _polygon_coverage(fine_poly: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Coverage (len(ys), len(xs)) of fine cells centred at (xs, ys) by a convex polygon.

    Blocks of 8 x 8 cells wholly inside or outside every edge's half-plane are filled at
    once; only blocks an edge line passes through are computed cell by cell.
    """
    p0 = fine_poly
    p1 = np.roll(fine_poly, -1, axis=0)
    d = p1 - p0
    length = np.hypot(d[:, 0], d[:, 1])
    keep = length > 1e-12
    p0, d, length = p0[keep], d[keep], length[keep]
    # counter-clockwise in (x, y-down) after _check_convex: inside is to the left in math
    # terms with y down, i.e. the outward normal is (d_y, -d_x) / |d|
    n = np.stack([d[:, 1], -d[:, 0]], axis=1) / length[:, None]
    c = np.einsum("ij,ij->i", n, p0)
    ny_, nx_ = len(ys), len(xs)
    by, bx = -(-ny_ // _BLOCK), -(-nx_ // _BLOCK)
    cy = ys[0] + (np.arange(by) * _BLOCK + (_BLOCK - 1) / 2.0)
    cx = xs[0] + (np.arange(bx) * _BLOCK + (_BLOCK - 1) / 2.0)
    gx, gy = np.meshgrid(cx, cy)
    dist = c[:, None] - (n[:, 0:1] * gx.ravel()[None, :] + n[:, 1:2] * gy.ravel()[None, :])
    reach = 0.5 * _BLOCK * (np.abs(n[:, 0]) + np.abs(n[:, 1]))
    inside = np.all(dist >= reach[:, None], axis=0).reshape(by, bx)
    outside = np.any(dist <= -reach[:, None], axis=0).reshape(by, bx)
    cover_b = np.repeat(np.repeat(inside.astype(np.float64), _BLOCK, 0), _BLOCK, 1)
    cover = cover_b[:ny_, :nx_].copy()
    edge_blocks = np.argwhere(~inside & ~outside)
    if len(edge_blocks):
        off = np.arange(_BLOCK)
        rows = (edge_blocks[:, 0:1] * _BLOCK + off[None, :])  # (K, B)
        cols = (edge_blocks[:, 1:2] * _BLOCK + off[None, :])
        rr = np.repeat(rows, _BLOCK, axis=1)  # (K, B*B) row index of each cell
        cc = np.tile(cols, (1, _BLOCK))
        ok = (rr < ny_) & (cc < nx_)
        rr, cc = rr[ok], cc[ok]
        cover[rr, cc] = _cells_coverage(n, c, xs[cc].astype(np.float64),
                                        ys[rr].astype(np.float64))
    return cover


def _disc_coverage(cx: float, cy: float, r: float, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    gx, gy = np.meshgrid(xs - cx, ys - cy)
    dist = np.hypot(gx, gy)
    safe = np.maximum(dist, 1e-12)
    return _cdf_square(r - dist, np.abs(gx) / safe, np.abs(gy) / safe)


def _prepare(layers: Sequence[Layer]) -> list[tuple[str, object, tuple[float, float, float, float],
                                                    float]]:
    out: list[tuple[str, object, tuple[float, float, float, float], float]] = []
    for shape, grey in layers:
        if isinstance(shape, Disc):
            if not shape.r > 0:
                raise ShapeError(f"disc radius must be > 0, got {shape.r}")
            box = (shape.cx - shape.r, shape.cy - shape.r, shape.cx + shape.r, shape.cy + shape.r)
            out.append(("disc", shape, box, float(grey)))
        else:
            pts = _check_convex(shape)
            box = (pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max())
            out.append(("poly", pts, box, float(grey)))
    return out


def _to_fine(v: float) -> float:
    """Pixel coordinate -> fine-cell coordinate (fine cell k's centre is at k)."""
    return (v + 0.5) * FINE - 0.5


def render_fine(
    shape: tuple[int, int], layers: Sequence[Layer], background: float, psf_sigma: float
) -> np.ndarray:
    """Noise-free float64 image (h, w): exact fine coverage, PSF, area sampling."""
    h, w = shape
    prepared = _prepare(layers)
    sig_f = max(float(psf_sigma), 0.0) * FINE
    halo_px = int(np.ceil(4.0 * max(psf_sigma, 0.0))) + 1
    out = np.empty((h, w), np.float64)
    for r0 in range(0, h, _STRIP):
        r1 = min(r0 + _STRIP, h)
        a0, a1 = max(r0 - halo_px, 0), min(r1 + halo_px, h)  # strip rows with halo
        c0, c1 = 0, w
        fy0, fy1 = a0 * FINE, a1 * FINE
        fine: np.ndarray = np.full((fy1 - fy0, (c1 - c0) * FINE), background, np.float32)
        for kind, obj, box, grey in prepared:
            bx0 = max(int(np.floor(_to_fine(box[0]))) - 1, 0)
            bx1 = min(int(np.ceil(_to_fine(box[2]))) + 2, w * FINE)
            by0 = max(int(np.floor(_to_fine(box[1]))) - 1, fy0)
            by1 = min(int(np.ceil(_to_fine(box[3]))) + 2, fy1)
            if bx1 <= bx0 or by1 <= by0:
                continue
            xs = np.arange(bx0, bx1, dtype=np.float64)
            ys = np.arange(by0, by1, dtype=np.float64)
            if kind == "disc":
                d = obj
                assert isinstance(d, Disc)
                cov = _disc_coverage(_to_fine(d.cx), _to_fine(d.cy), d.r * FINE, xs, ys)
            else:
                pts = np.asarray(obj)
                fp = (pts + 0.5) * FINE - 0.5
                cov = _polygon_coverage(fp, xs, ys)
            view = fine[by0 - fy0:by1 - fy0, bx0:bx1]
            view += (cov * (grey - view)).astype(np.float32)
        if sig_f > 0:
            fine = cv2.GaussianBlur(fine, (0, 0), sigmaX=sig_f, sigmaY=sig_f,
                                    borderType=cv2.BORDER_REPLICATE)
        # INTER_AREA with an integer factor is the exact block mean
        coarse = cv2.resize(fine, (w, a1 - a0), interpolation=cv2.INTER_AREA).astype(np.float64)
        out[r0:r1] = coarse[r0 - a0:r1 - a0]
    return out


def sensor(image: np.ndarray, optics: Optics, rng: np.random.Generator) -> np.ndarray:
    """Vignetting, PRNU, shot and read noise on a float image; rounded to uint8."""
    h, w = image.shape
    img = np.asarray(image, dtype=np.float64)
    if optics.vignetting:
        yy, xx = np.mgrid[0:h, 0:w]
        r2 = ((xx - (w - 1) / 2.0) ** 2 + (yy - (h - 1) / 2.0) ** 2)
        img = img * (1.0 - optics.vignetting * r2 / r2.max())
    if optics.prnu:
        pattern = np.random.default_rng(optics.sensor_seed).normal(0.0, optics.prnu, (h, w))
        img = img * (1.0 + pattern)
    if optics.full_well > 0:
        electrons = np.clip(img, 0.0, None) * (optics.full_well / 255.0)
        img = rng.poisson(electrons).astype(np.float64) * (255.0 / optics.full_well)
    if optics.read_noise > 0:
        img = img + rng.normal(0.0, optics.read_noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render(
    shape: tuple[int, int],
    layers: Sequence[Layer],
    background: float,
    optics: Optics,
    rng: np.random.Generator,
) -> np.ndarray:
    """A uint8 frame of ``shape`` (h, w) through the optics and sensor of ``optics``."""
    return sensor(render_fine(shape, layers, background, optics.psf_sigma), optics, rng)
