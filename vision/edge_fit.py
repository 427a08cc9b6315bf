"""Blur-aware refinement of sub-pixel edge points: a local blurred, curved step fitted to pixels.

The improved Zernike estimate (:mod:`vision.zernike`) is biased by the pixel model (up to a few
hundredths of a pixel on axis-aligned edges, depending on the sub-pixel phase and the blur, see
``python -m benchmarks.vision_corpus --only bias``) and, with noise, uses its 7 x 7 window
inefficiently (about 2.5 x its Cramer-Rao bound). This stage starts from it and fits, per
point, to every pixel within ``RADIUS`` px::

    I(q) = b + k Phi((n . (q - p) - l - c (t^2 + s^2) / 2) / s),   t = (q - p) . tangent

(offset ``l`` along the normal ``n`` at angle ``phi``, curvature ``c``, blur ``s`` of PSF and
pixel together, background ``b``, step ``k``; the ``c s^2 / 2`` term is the shift of a
blurred curved edge's mid-level contour towards its centre of curvature) by six vectorised
Gauss-Newton steps. The blur is fitted, so the model holds whatever the optics; the profile
is symmetric about the edge, so a PSF applied before sampling gives no phase-dependent bias
(an image blurred after sampling is not symmetric about the edge: a few hundredths of a pixel
remain on axis-aligned edges there). The point returned is ``p + l n``. A fit that
does not converge to a plausible edge (|l| > 1 px, non-positive step, blur outside 0.3-4 px,
a residual well above the noise) leaves the Zernike point unchanged.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from vision.cross_fit import _cdf, _phi

RADIUS = 4.0  # px
STEPS = 6
MAX_RESIDUAL = 2.0  # noise sigmas


@functools.lru_cache(maxsize=4)
def _offsets(radius: float) -> np.ndarray:
    r = int(np.ceil(radius))
    ys, xs = np.mgrid[-r:r + 1, -r:r + 1]
    keep = xs**2 + ys**2 <= radius * radius
    return np.stack([xs[keep], ys[keep]], axis=1).astype(np.int64)


FIT_PIXELS = len(_offsets(RADIUS))  # pixels in the default window (49)
UNKNOWNS = 6  # offset, angle, curvature, blur, background, step


@dataclass(frozen=True)
class EdgeFit:
    """Per-point results (N,) of :func:`fit_edge_states`: ``points`` (N, 2) px (the Zernike
    point where ``ok`` is False), normal angle ``phi`` rad, curvature ``curv`` 1/px (positive
    when the edge bends towards the bright side), blur ``s`` px, background ``b`` and step
    ``k`` grey levels, ``ok`` the fit was accepted, ``rms`` its residual (grey levels)."""

    points: np.ndarray
    phi: np.ndarray
    curv: np.ndarray
    s: np.ndarray
    b: np.ndarray
    k: np.ndarray
    ok: np.ndarray
    rms: np.ndarray


def fit_edges(grey: np.ndarray, points: np.ndarray, normals: np.ndarray, step: np.ndarray,
              background: np.ndarray, radius: float = RADIUS,
              noise: float | None = None) -> np.ndarray:
    """Refined edge points (N, 2) from Zernike ``points`` (N, 2), ``normals`` (N,) rad,
    ``step`` and ``background`` (N,) grey levels; see the module docstring. With ``noise``
    (grey levels rms), a fit whose residual exceeds ``MAX_RESIDUAL`` noise sigmas plus 2 %
    of its step (the window is not a blurred step: a thin line, texture, a corner) keeps the
    Zernike point."""
    return fit_edge_states(grey, points, normals, step, background, radius, noise).points


def fit_edge_states(grey: np.ndarray, points: np.ndarray, normals: np.ndarray,
                    step: np.ndarray, background: np.ndarray, radius: float = RADIUS,
                    noise: float | None = None) -> EdgeFit:
    """As :func:`fit_edges`, with every fitted parameter (:class:`EdgeFit`)."""
    n_pts = len(points)
    if n_pts == 0:
        z0 = np.zeros(0)
        return EdgeFit(points.copy(), z0, z0, z0, z0, z0, np.zeros(0, bool), z0)
    off = _offsets(radius)
    h, w = grey.shape
    base = np.floor(points + 0.5).astype(np.int64)
    qx = base[:, 0:1] + off[None, :, 0]
    qy = base[:, 1:2] + off[None, :, 1]
    valid = (qx >= 0) & (qx < w) & (qy >= 0) & (qy < h)
    vals = grey[np.clip(qy, 0, h - 1), np.clip(qx, 0, w - 1)]
    wgt = valid.astype(np.float64)
    dx = qx - points[:, 0:1]
    dy = qy - points[:, 1:2]
    phi = normals.astype(np.float64).copy()
    ell = np.zeros(n_pts)
    curv = np.zeros(n_pts)
    s = np.full(n_pts, 1.0)
    b = background.astype(np.float64).copy()
    k = np.maximum(step.astype(np.float64), 1e-6)
    for _ in range(STEPS):
        c, sn = np.cos(phi)[:, None], np.sin(phi)[:, None]
        u = dx * c + dy * sn  # along the normal
        t = -dx * sn + dy * c  # along the edge
        # a blurred curved edge's mid-level contour lies c s^2 / 2 towards the centre of
        # curvature (second order in the blur): the model includes that shift
        z = (u - ell[:, None] - 0.5 * curv[:, None] * (t * t + s[:, None] ** 2)) / s[:, None]
        f = _cdf(z)
        g = _phi(z)
        r = (vals - (b[:, None] + k[:, None] * f)) * wgt
        kg = k[:, None] * g / s[:, None]
        jac = np.stack([
            -kg,                          # l
            kg * t,                       # phi (rotation about p)
            -0.5 * kg * (t * t + s[:, None] ** 2),  # curvature
            -kg * (z + curv[:, None] * s[:, None]),  # s
            np.ones_like(z),              # b
            f,                            # k
        ], axis=2) * wgt[:, :, None]
        a = np.einsum("nwi,nwj->nij", jac, jac)
        rhs = np.einsum("nwi,nw->ni", jac, r)
        a += np.eye(6)[None] * (1e-6 * np.trace(a, axis1=1, axis2=2)[:, None, None] + 1e-12)
        try:
            delta = np.linalg.solve(a, rhs[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            break
        ell += np.clip(delta[:, 0], -0.5, 0.5)
        phi += np.clip(delta[:, 1], -0.1, 0.1)
        curv += np.clip(delta[:, 2], -0.1, 0.1)
        s = np.clip(s + np.clip(delta[:, 3], -0.3, 0.3), 0.25, 5.0)
        b += delta[:, 4]
        k += delta[:, 5]
    ok = (np.abs(ell) <= 1.0) & (k > 0) & (s > 0.3) & (s < 4.0) & np.isfinite(ell)
    ok &= np.abs(curv) < 0.5
    c, sn = np.cos(phi)[:, None], np.sin(phi)[:, None]
    u = dx * c + dy * sn
    t = -dx * sn + dy * c
    z = (u - ell[:, None] - 0.5 * curv[:, None] * (t * t + s[:, None] ** 2)) / s[:, None]
    res = (vals - (b[:, None] + k[:, None] * _cdf(z))) * wgt
    rms = np.sqrt((res * res).sum(axis=1) / np.maximum(wgt.sum(axis=1), 1.0))
    if noise is not None:  # the window must look like a blurred step: residual ~ noise
        ok &= rms <= MAX_RESIDUAL * max(float(noise), 0.5) + 0.02 * np.abs(k)
    out = points.copy()
    n_vec = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    out[ok] = points[ok] + ell[ok, None] * n_vec[ok]
    return EdgeFit(out, phi, curv, s, b, k, ok, rms)
