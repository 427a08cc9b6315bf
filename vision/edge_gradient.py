"""Edge points at the peak of the Gaussian-smoothed gradient along the edge normal.

The blurred-step fit (:mod:`vision.edge_fit`, :mod:`vision.edge_contour`) is efficient when
the edge is a blurred step, but a photographed edge is not one: its plateaus slope, it carries
texture, its profile changes along the edge. Where the model does not fit, the fitted offset
depends on where the pixel grid cuts the profile, so the estimate does not move with the
scene: on the real-texture suite (``python -m benchmarks.vision_corpus --only texture``) the
same edge measured in two sub-pixel positions disagreed by 0.013-0.08 px.

This estimator is a smooth functional of the image at a continuous position ``x``::

    J(x) = sum_q I(q) G(q - x),   G a Gaussian of SIGMA px,

and the edge point is where the second derivative of ``J`` along the normal ``n`` is zero (the
gradient's peak), found by Newton steps along ``n``, with the weights evaluated at ``x`` itself
(no image is resampled). A linear background does not move it (its second derivative is zero),
and the Gaussian passes ``exp(-2 pi^2 SIGMA^2 f^2)`` (< 3e-4 at the Nyquist frequency) of the
image's aliased content, so a sub-pixel shift of the scene shifts the estimate with it.

For a blurred curved edge of curvature ``c`` (positive when it bends towards the bright side),
the smoothed gradient's peak lies ``c S^2 / 2`` off the edge towards the centre of curvature
(``S^2 = s^2 + SIGMA^2``, ``s`` the edge's blur; as the mid-level contour in
:mod:`vision.edge_fit`). Both come from the same smooth sums at the peak: ``c = -J_tt / J_n``
(the level line's curvature) and ``S^2 = -J_n / J_nnn``, so the shift is ``J_tt / (2 J_nnn)``
and no fitted parameter enters.

Its price is noise: about 2-2.5x the error of the contour fit at noise sigma 1 on an ideal
step (0.006-0.011 px against 0.003-0.006), because a second derivative weighs the pixels
away from the peak; noise-free on the corpus's ideal edges it is within 0.003 px. So
:func:`vision.zernike.refine_edge_points` uses it only where the step model does not fit.
"""

from __future__ import annotations

import numpy as np

from vision.edge_contour import _box

SIGMA = 1.3  # px
ALONG = 2.0  # px of smoothing along the edge for its curvature (3: 0.012 px bias at r 14 px)
STEPS = 5  # Newton steps
MAX_STEP = 0.5  # px per Newton step
MAX_MOVE = 1.0  # px from the start: further is another structure, not this edge


def _window(sigma: float) -> tuple[int, np.ndarray]:
    """(half width px, (M, 2) pixel offsets) of the square holding 4 ``sigma`` either side."""
    r = int(np.ceil(4.0 * sigma))
    return r, _box(r)


def _sums(grey: np.ndarray, x: np.ndarray, n_vec: np.ndarray, sigma: float, along: float
          ) -> tuple[np.ndarray, ...]:
    """(u, t, weighted values) of the pixels round ``x`` (N, 2), for a Gaussian of ``sigma`` px
    across and ``along`` px along the edge."""
    h, w = grey.shape
    _r, off = _window(max(sigma, along))
    base = np.floor(x + 0.5).astype(np.int64)
    qx = np.clip(base[:, 0:1] + off[None, :, 0], 0, w - 1)
    qy = np.clip(base[:, 1:2] + off[None, :, 1], 0, h - 1)
    dx, dy = qx - x[:, 0:1], qy - x[:, 1:2]
    u = dx * n_vec[:, 0:1] + dy * n_vec[:, 1:2]
    t = -dx * n_vec[:, 1:2] + dy * n_vec[:, 0:1]
    g = grey[qy, qx] * np.exp(-u * u / (2.0 * sigma * sigma) - t * t / (2.0 * along * along))
    return u, t, g


def _normal_derivatives(grey: np.ndarray, x: np.ndarray, n_vec: np.ndarray, sigma: float
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """dJ/dn, d^2J/dn^2, d^3J/dn^3 at ``x``, up to one positive factor."""
    s2 = sigma * sigma
    u, _t, g = _sums(grey, x, n_vec, sigma, sigma)
    d1 = (g * u).sum(axis=1)
    d2 = (g * (u * u / s2 - 1.0)).sum(axis=1)
    d3 = (g * (u * u / s2 - 3.0) * u).sum(axis=1) / s2
    return d1, d2, d3


def _curvature(grey: np.ndarray, x: np.ndarray, n_vec: np.ndarray, sigma: float,
               along: float) -> np.ndarray:
    """The level line's curvature -J_tt / J_n (1/px) with ``along`` px of smoothing along it."""
    u, t, g = _sums(grey, x, n_vec, sigma, along)
    jn = (g * u).sum(axis=1) / (sigma * sigma)
    jtt = (g * (t * t / (along * along) - 1.0)).sum(axis=1) / (along * along)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(jn > 0, -jtt / jn, 0.0)


def gradient_peaks(grey: np.ndarray, points: np.ndarray, normals: np.ndarray,
                   sigma: float = SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """(edge points (N, 2) px, ok (N,)) from start ``points`` (N, 2) (x, y) and ``normals``
    (N,) rad towards the bright side; see the module docstring.

    ``ok`` is False, and the start point is returned, where the window does not fit inside the
    image, the profile has no gradient peak there, or the peak is more than ``MAX_MOVE`` px
    away.
    """
    h, w = grey.shape
    r, _off = _window(max(sigma, ALONG))
    start = np.asarray(points, dtype=np.float64)
    n_vec = np.stack([np.cos(normals), np.sin(normals)], axis=1)
    x = start.copy()
    peak = np.zeros(len(start), bool)
    for _ in range(STEPS):
        _d1, d2, d3 = _normal_derivatives(grey, x, n_vec, sigma)
        peak = d3 < 0  # a maximum of the gradient along n
        step = np.where(peak, np.clip(-d2 / np.where(peak, d3, -1.0), -MAX_STEP, MAX_STEP), 0.0)
        x = x + step[:, None] * n_vec
    # the peak lies c S^2 / 2 towards the centre of curvature: S^2 = -J_n / J_nnn at the peak
    d1, _d2, d3 = _normal_derivatives(grey, x, n_vec, sigma)
    peak &= (d3 < 0) & (d1 > 0)
    total = np.where(peak, -d1 / np.where(peak, d3, -1.0), 0.0)
    x = x - (0.5 * _curvature(grey, x, n_vec, sigma, ALONG) * total)[:, None] * n_vec
    base = np.floor(x + 0.5).astype(np.int64)
    inside = (base[:, 0] >= r) & (base[:, 0] < w - r) & (base[:, 1] >= r) & (base[:, 1] < h - r)
    moved = np.hypot(*(x - start).T)
    ok = peak & inside & (moved <= MAX_MOVE) & np.all(np.isfinite(x), axis=1)
    return np.where(ok[:, None], x, start), ok
