"""Sub-pixel edge points from Zernike moments: Ghosal's 5x5 method and the improved 7x7 method.

Edge model (paper §5.2, Fig. 2): inside the unit disc of the window the grey level is ``h`` on
one side of a straight edge and ``h + k`` on the other; the edge is at distance ``l`` (in disc
radii) from the window centre along the normal at angle ``phi`` (pointing to the brighter side,
x right, y down). With unnormalised moments A_nm (the paper's eqs. 23-25, see
:mod:`vision.zernike_masks` for the masks) rotated to the edge frame:

    A'11 = 2k(1 - l^2)^(3/2) / 3,   A20 = 2kl(1 - l^2)^(3/2) / 3   =>   l = A20 / A'11.

The edge point is ``centre + R * l * (cos phi, sin phi)`` with R = size / 2 pixels.

* ``"ghosal5"`` is Ghosal and Mehrotra's method as published: one 5x5 evaluation at the pixel.
* ``"zernike7"`` is the improved method: 7x7 masks, and then the window is re-centred on the
  estimate and the estimate repeated (3 times). The re-centred masks are integrated over the
  pixels for a disc at a sub-pixel centre and treat the grey level as linear inside each pixel
  (central-difference gradient), see :class:`vision.zernike_masks.ShiftedMasks`.

Why re-centring rather than closed forms from A31 and A40: the paper gives A'31 and A40
(eqs. 28, 29, which check out by direct integration) but no formula for ``l`` from them. The
obvious ones, l^2 = (5 A'31 / A'11 + 1) / 6 and l^2 = (5 A40 / A20 + 3) / 8, are ill-conditioned
near l = 0 (dl/d(ratio) ~ 1/l) and, with per-pixel masks on a sharp edge, A'31 is 15 % off when
the edge crosses the centre pixel (the odd masks are zero on the centre column): tenths of a
pixel of error. The blur and window-truncation biases of A20 / A'11 are odd in l and vanish when
the edge passes through the disc centre (mirror symmetry), so driving l to 0 by re-centring
removes them: < 0.003 px mean on blurred straight edges (tests, ``python -m
benchmarks.vision_subpixel``). What is left is the pixel-model error at the pixels the edge
crosses;
it is larger (up to 0.013 px, axis-aligned edges) when an image was blurred *after* pixel
sampling, which keeps a sharp sub-pixel step inside each pixel. A'31 and A40 are used by the
intersection test (:mod:`vision.zernike_corners`).

Curvature term (improved method only). The step model is straight, so a curved edge through
the centre still gives A20 != 0 (a 30 px circle: 0.046 px bias). For an edge
x' = l + c y'^2 (disc units), to first order in c and l, integrating the removed sliver along
the edge: A20 = (2/3) k l - (2/15) k c and A'22 = (2/3) k l + (2/5) k c, where A'22 is the
m = 2 moment rotated by 2 phi (for a straight edge A'22 = A20 exactly). Eliminating c:
``l = A20 / A'11 + (A'22 - A20) / (4 A'11)``. With it the 30 px circle's bias drops to
< 0.001 px and straight edges are unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from vision.edge_fit import FIT_PIXELS, UNKNOWNS, EdgeFit
from vision.errors import VisionInputError
from vision.preprocess import as_grey
from vision.zernike_masks import GHOSAL_KERNELS, IMPROVED_KERNELS, masks, shifted_masks

Method = Literal["ghosal5", "zernike7"]
METHODS: dict[str, tuple[int, tuple[str, ...]]] = {
    "ghosal5": (5, GHOSAL_KERNELS),
    "zernike7": (7, IMPROVED_KERNELS),
}
RECENTRE_KERNELS = ("11x", "11y", "20", "22x", "22y")
# windows whose step k is below this (grey levels) hold no edge: the point is returned unchanged
MIN_STEP = 1e-6
# residual of the blurred-step fit beyond the noise, as a share of the step: below MISMATCH_FIT
# the fit's point is kept, from MISMATCH_PEAK the gradient peak's (vision.edge_gradient)
MISMATCH_FIT = 0.0075
MISMATCH_PEAK = 0.015


class PointArrayError(VisionInputError):
    """``points`` is not an (N, 2) array of finite (x, y) values."""


class PointOutsideImageError(VisionInputError):
    """A point lies outside the image."""


class PointNearBorderError(VisionInputError):
    """A point is too close to the image border for the method's mask."""


class UnknownMethodError(VisionInputError):
    """``method`` is not one of ``"ghosal5"``, ``"zernike7"``."""


@dataclass(frozen=True)
class EdgeEstimate:
    """Per-point results of :func:`estimate_edges`; all arrays have length N.

    points: (N, 2) sub-pixel edge points (x, y) in pixels.
    normal: normal angle in radians (atan2(y, x), y down) pointing to the brighter side.
    step: grey step k (>= 0); background: grey level h on the darker side.
    moments: dict kernel name -> (N,) unnormalised moments of the window centred on the
        input pixel (used by the intersection test).
    """

    points: np.ndarray
    normal: np.ndarray
    step: np.ndarray
    background: np.ndarray
    moments: dict[str, np.ndarray]


def check_points(points: object, shape: tuple[int, int], margin: int) -> np.ndarray:
    """(N, 2) float64 points whose nearest pixels are >= ``margin`` pixels inside the image."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim == 1 and pts.shape == (2,):
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise PointArrayError(f"points must be an (N, 2) array of (x, y), got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(pts), axis=1))[0])
        raise PointArrayError(f"point {bad} is not finite: {tuple(pts[bad])}")
    h, w = shape
    base = np.floor(pts + 0.5).astype(np.int64)
    outside = (base[:, 0] < 0) | (base[:, 0] >= w) | (base[:, 1] < 0) | (base[:, 1] >= h)
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise PointOutsideImageError(
            f"point {i} ({pts[i, 0]:.3f}, {pts[i, 1]:.3f}) lies outside the {w}x{h} image"
        )
    near = (
        (base[:, 0] < margin)
        | (base[:, 0] > w - 1 - margin)
        | (base[:, 1] < margin)
        | (base[:, 1] > h - 1 - margin)
    )
    if near.any():
        i = int(np.flatnonzero(near)[0])
        size = 2 * margin + 1
        raise PointNearBorderError(
            f"point {i} ({pts[i, 0]:.3f}, {pts[i, 1]:.3f}) is closer than {margin} px to the "
            f"border of the {w}x{h} image: a {size}x{size} mask does not fit"
        )
    return pts


def windows(image: np.ndarray, centres: np.ndarray, size: int) -> np.ndarray:
    """Pixel blocks (N, size, size) of ``image`` centred on integer ``centres`` (N, 2) (x, y)."""
    half = size // 2
    off = np.arange(-half, half + 1)
    rows = centres[:, 1, None, None] + off[None, :, None]
    cols = centres[:, 0, None, None] + off[None, None, :]
    return image[rows, cols]


def centred_moments(
    image: np.ndarray, centres: np.ndarray, size: int, kernels: tuple[str, ...]
) -> dict[str, np.ndarray]:
    """Unnormalised moments (N,) per kernel of ``size`` windows on integer ``centres``."""
    block = windows(image, centres, size).reshape(len(centres), size * size)
    table = masks(size)
    stacked = np.stack([table[name].ravel() for name in kernels], axis=1)  # (size^2, K)
    values = block @ stacked
    return {name: values[:, i] for i, name in enumerate(kernels)}


def edge_from_moments(
    moments: dict[str, np.ndarray], size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(offset (N, 2) px from the window centre to the edge, normal angle, k, h) per window."""
    radius = size / 2.0
    gx, gy = moments["11x"], moments["11y"]
    phi = np.arctan2(gy, gx)
    a11 = np.hypot(gx, gy)
    with np.errstate(divide="ignore", invalid="ignore"):
        ell = np.where(a11 > 0, moments["20"] / a11, 0.0)
        if "22x" in moments:  # curvature term, see the module docstring
            a22 = np.cos(2 * phi) * moments["22x"] + np.sin(2 * phi) * moments["22y"]
            ell = ell + np.where(a11 > 0, 0.25 * (a22 - moments["20"]) / a11, 0.0)
    ell = np.clip(ell, -0.95, 0.95)
    k = 1.5 * a11 / (1.0 - ell**2) ** 1.5
    if "00" in moments:
        h = (moments["00"] - k * (np.pi / 2 - np.arcsin(ell) - ell * np.sqrt(1 - ell**2))) / np.pi
    else:
        h = np.full_like(k, np.nan)
    offset = radius * ell[:, None] * np.stack([np.cos(phi), np.sin(phi)], axis=1)
    return offset, phi, k, h


def estimate_edges(
    image: np.ndarray, points: object, method: Method = "zernike7", iterations: int = 3
) -> EdgeEstimate:
    """Sub-pixel edge estimates near pixel-level edge ``points`` (N, 2) (x, y); see module doc.

    Raises :class:`PointOutsideImageError` / :class:`PointNearBorderError` naming the first bad
    point, :class:`UnknownMethodError` for a bad ``method``.
    """
    if method not in METHODS:
        raise UnknownMethodError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    grey = as_grey(image)
    size, kernels = METHODS[method]
    pts = check_points(points, grey.shape, size // 2)
    base = np.floor(pts + 0.5).astype(np.int64)
    moments = centred_moments(grey, base, size, kernels)
    offset, phi, k, h = edge_from_moments(moments, size)
    flat = k <= MIN_STEP
    est = base + offset
    if method == "zernike7" and len(pts):
        est, phi, k, h = _recentre(grey, est, phi, k, h, size, iterations)
    est = np.where(flat[:, None], pts, est)
    return EdgeEstimate(points=est, normal=phi, step=k, background=h, moments=moments)


def _recentre(
    grey: np.ndarray,
    est: np.ndarray,
    phi: np.ndarray,
    k: np.ndarray,
    h: np.ndarray,
    size: int,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Repeat the estimate with the disc centred on the previous estimate (sub-pixel masks)."""
    shifted = shifted_masks(size, RECENTRE_KERNELS)
    pad = size // 2 + 3
    padded = np.pad(grey, pad, mode="edge")
    hgt, wid = grey.shape
    for _ in range(iterations):
        centre = np.floor(est + 0.5).astype(np.int64)
        centre[:, 0] = np.clip(centre[:, 0], -1, wid)
        centre[:, 1] = np.clip(centre[:, 1], -1, hgt)
        snapped, table = shifted.snapped(est - centre)  # table (N, K, 3, size + 2, size + 2)
        block = windows(padded, centre + pad, size + 4)
        mid = block[:, 1:-1, 1:-1]
        gx = 0.5 * (block[:, 1:-1, 2:] - block[:, 1:-1, :-2])
        gy = 0.5 * (block[:, 2:, 1:-1] - block[:, :-2, 1:-1])
        values = (
            np.einsum("nij,nkij->nk", mid, table[:, :, 0])
            + np.einsum("nij,nkij->nk", gx, table[:, :, 1])
            + np.einsum("nij,nkij->nk", gy, table[:, :, 2])
        )
        moments = {name: values[:, i] for i, name in enumerate(RECENTRE_KERNELS)}
        offset, phi_new, k_new, _ = edge_from_moments(moments, size)
        ok = (k_new > MIN_STEP) & (np.hypot(offset[:, 0], offset[:, 1]) < 1.5)
        est = np.where(ok[:, None], centre + snapped + offset, est)
        phi = np.where(ok, phi_new, phi)
        k = np.where(ok, k_new, k)
    return est, phi, k, h


Support = Literal["contour", "point"]


def refine_edge_points(
    image: np.ndarray, points: object, method: Method = "zernike7", *, blur_model: bool = True,
    support: Support = "contour",
) -> np.ndarray:
    """Sub-pixel edge points (N, 2) (x, y) for pixel-level edge ``points`` (N, 2).

    ``method`` is ``"zernike7"`` (improved: 7x7 masks and re-centring, the default) or
    ``"ghosal5"`` (Ghosal's 5x5 masks, one evaluation). Points must lie >= 3 px (zernike7) or
    >= 2 px (ghosal5) inside the image. A window with no grey step returns its point unchanged.

    ``blur_model`` (zernike7 only, default True): finish with the blur-aware local step fit of
    :mod:`vision.edge_fit` (removes the pixel-phase bias, nearer the Cramer-Rao bound); False
    gives the moment estimate alone.

    ``support`` (with ``blur_model``): ``"contour"`` (default) fits each point's edge on a band
    along its own contour, up to 24 px either side, cut where the edge ends or bends into a
    corner, and not used where its point leaves the single-point estimate by more than that
    estimate's noise explains (:mod:`vision.edge_contour`): the point's estimate uses its
    neighbours' pixels, about 1.5-2x less noise error on ideal steps, about the single point's
    on photographed edges. ``"point"`` uses only the pixels within 4 px of the point.

    Where the single-point fit leaves a residual beyond the noise (read in the image's
    flattest blocks, :func:`vision.zernike_candidates.flat_noise_sigma`, so that a photo's
    texture does not count as noise) of more than 0.75 % of the step (``MISMATCH_FIT``: the
    edge is not a blurred step, as photographed edges are not),
    the point moves towards the peak of the Gaussian-smoothed gradient
    (:mod:`vision.edge_gradient`: peaks traced up to 10 px along the edge either side, a
    circle through them), all the way from 1.5 % (``MISMATCH_PEAK``). That estimate moves
    with the scene where the fit does not, and costs about 2-3x the contour fit's noise error,
    which is why ideal steps keep the fit.
    """
    if support not in ("contour", "point"):
        raise UnknownMethodError(f"support must be 'contour' or 'point', got {support!r}")
    est = estimate_edges(image, points, method)
    if method != "zernike7" or not blur_model or len(est.points) == 0:
        return est.points
    from vision.edge_contour import contour_fit
    from vision.edge_fit import fit_edge_states
    from vision.edge_gradient import gradient_peaks
    from vision.zernike_candidates import flat_noise_sigma

    grey = as_grey(image)
    moving = np.flatnonzero(est.step > MIN_STEP)
    out = est.points.copy()
    noise = flat_noise_sigma(grey)
    seed = fit_edge_states(grey, est.points[moving], est.normal[moving], est.step[moving],
                           est.background[moving], noise=noise)
    fit = seed if support == "point" else contour_fit(grey, seed, noise)
    out[moving] = fit.points
    # where the blurred step does not fit (a photographed edge), the gradient's peak
    share = mismatch_share(seed, noise)
    sel = np.flatnonzero(share > 0)
    if len(sel):
        normal = np.where(seed.ok, fit.phi, est.normal[moving])[sel]
        peaks, ok = gradient_peaks(grey, fit.points[sel], normal)
        wgt = (share[sel] * ok)[:, None]
        out[moving[sel]] = fit.points[sel] + wgt * (peaks - fit.points[sel])
    return out


def mismatch_share(seed: EdgeFit, noise: float) -> np.ndarray:
    """Weight (N,) 0-1 of the gradient-peak estimate per point: 0 where the single-point
    blurred-step fit explains its window to within the noise plus ``MISMATCH_FIT`` of the
    step, 1 from ``MISMATCH_PEAK`` (and where the fit found no step), linear between.

    The noise's share of the fit's mean squared residual is ``noise^2 (M - 6) / M`` for the
    window's ``M`` pixels and the fit's six unknowns; the rest is the model's mismatch."""
    noise_share = noise**2 * (FIT_PIXELS - UNKNOWNS) / FIT_PIXELS
    with np.errstate(invalid="ignore", divide="ignore"):
        excess = np.sqrt(np.maximum(seed.rms**2 - noise_share, 0.0)) / seed.k
    excess = np.where((seed.k > 0) & np.isfinite(excess), excess, np.inf)
    return np.clip((excess - MISMATCH_FIT) / (MISMATCH_PEAK - MISMATCH_FIT), 0.0, 1.0)
