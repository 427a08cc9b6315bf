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

One peak uses the pixels within about 2.5 px: its noise error is near the Cramer-Rao bound
of the 4 px step fit. The estimate uses more of the edge the same way the contour fit does:
the peak is found again along the same normal from ``ALONG_SAMPLES`` starts either side, 1 px
apart along the edge (each start on the line through the two samples before it), and the
offsets ``u(t)`` of those peaks are fitted, weighted by a Gaussian of ``ALONG_WEIGHT`` px in
``t``, with the circle through them, ``u = a + b t + c t^2 / 2 + c^3 t^4 / 8``. The point is
the fitted curve's crossing of the normal, ``a``. Every sample is the same smooth functional
of the image, so the estimate still moves with the scene.

For a blurred curved edge of curvature ``c`` (positive when it bends towards the bright side),
the smoothed gradient's peak lies ``c S^2 / 2`` off the edge towards the centre of curvature
(``S^2 = s^2 + SIGMA^2``, ``s`` the edge's blur; as the mid-level contour in
:mod:`vision.edge_fit`). ``c`` is the samples' fitted curvature and ``S^2 = -J_n / J_nnn`` at
the centre peak, so no parameter of the step fit enters.

Its price is noise: about 2-3x the error of the contour fit at noise sigma 1 on the corpus's
ideal steps (0.008-0.011 px against 0.004-0.005; one peak alone 0.010-0.013), because a
second derivative weighs the pixels away from the peak; noise-free on the corpus's ideal
edges it is within 0.003 px. So :func:`vision.zernike.refine_edge_points` uses it only where
the step model does not fit.

Where the traced curve runs into another structure (a junction, the edge's end), the samples
past it are not used: tracing stops at the first sample whose peak is not found or lies more
than ``MAX_BEND`` px off the line through the two before it. An edge traced by fewer than
``MIN_SIDE`` peaks on either side keeps its centre peak, with the level line's curvature from
a Gaussian of ``ALONG`` px along it.
"""

from __future__ import annotations

import numpy as np

from vision.edge_contour import _box

SIGMA = 1.3  # px
STEPS = 5  # Newton steps
SAMPLE_STEPS = 2  # ... from a start on the traced curve
MAX_STEP = 0.5  # px per Newton step
MAX_MOVE = 1.0  # px from the start: further is another structure, not this edge
ALONG = 2.0  # px of smoothing along a short edge for its curvature (3: 0.012 px bias at r 14)
ALONG_SAMPLES = 10  # peaks found this many px either side along the edge, 1 px apart
ALONG_WEIGHT = 3.5  # px: Gaussian weight of a sample in the fit of the curve through them
MIN_SIDE = 3  # samples on either side of the centre for the traced curve; fewer: one peak
MAX_BEND = 0.3  # px a sample's peak may leave the line through the two before: further, it ends
FIT_ROUNDS = 2  # fits of the curve (the t^4 term takes the previous round's curvature)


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
    """dJ/dn, d^2J/dn^2, d^3J/dn^3 at ``x``, up to one positive factor. The isotropic
    Gaussian is separable: the square's rows and columns are weighted apart."""
    h, w = grey.shape
    r, _off = _window(sigma)
    steps = np.arange(-r, r + 1)
    base = np.floor(x + 0.5).astype(np.int64)
    qx = np.clip(base[:, 0:1] + steps[None], 0, w - 1)
    qy = np.clip(base[:, 1:2] + steps[None], 0, h - 1)
    dx, dy = qx - x[:, 0:1], qy - x[:, 1:2]
    s2 = sigma * sigma
    weight = np.exp(-dy * dy / (2.0 * s2))[:, :, None] * np.exp(-dx * dx / (2.0 * s2))[:, None]
    g = grey[qy[:, :, None], qx[:, None, :]] * weight
    u = dx[:, None, :] * n_vec[:, 0, None, None] + dy[:, :, None] * n_vec[:, 1, None, None]
    uu = u * u / s2
    d1 = (g * u).sum(axis=(1, 2))
    d2 = (g * (uu - 1.0)).sum(axis=(1, 2))
    d3 = (g * (uu - 3.0) * u).sum(axis=(1, 2)) / s2
    return d1, d2, d3


def _curvature(grey: np.ndarray, x: np.ndarray, n_vec: np.ndarray, sigma: float,
               along: float) -> np.ndarray:
    """The level line's curvature -J_tt / J_n (1/px) with ``along`` px of smoothing along it."""
    u, t, g = _sums(grey, x, n_vec, sigma, along)
    jn = (g * u).sum(axis=1) / (sigma * sigma)
    jtt = (g * (t * t / (along * along) - 1.0)).sum(axis=1) / (along * along)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(jn > 0, -jtt / jn, 0.0)


def _peaks_along(grey: np.ndarray, start: np.ndarray, n_vec: np.ndarray, sigma: float,
                 steps: int = STEPS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(peaks (N, 2), found (N,), S^2 = -J_n / J_nnn (N,) px^2) of the smoothed gradient along
    ``n_vec`` from ``start``: Newton steps on J_nn = 0; not found where the window leaves the
    image, there is no maximum, or it lies more than ``MAX_MOVE`` px from the start."""
    h, w = grey.shape
    r, _off = _window(max(sigma, ALONG))
    x = start.copy()
    for _ in range(steps):
        _d1, d2, d3 = _normal_derivatives(grey, x, n_vec, sigma)
        step = np.where(d3 < 0, np.clip(-d2 / np.where(d3 < 0, d3, -1.0), -MAX_STEP, MAX_STEP),
                        0.0)
        x = x + step[:, None] * n_vec
    d1, _d2, d3 = _normal_derivatives(grey, x, n_vec, sigma)
    peak = (d3 < 0) & (d1 > 0)
    total = np.where(peak, -d1 / np.where(peak, d3, -1.0), 0.0)
    base = np.floor(x + 0.5).astype(np.int64)
    inside = (base[:, 0] >= r) & (base[:, 0] < w - r) & (base[:, 1] >= r) & (base[:, 1] < h - r)
    moved = np.hypot(*(x - start).T)
    found = peak & inside & (moved <= MAX_MOVE) & np.all(np.isfinite(x), axis=1)
    return x, found, total


def _trace(grey: np.ndarray, centre: np.ndarray, n_vec: np.ndarray, sigma: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (N, K), u (N, K), found (N, K)): the peaks along ``n_vec`` from starts 1 px apart
    along the edge either side of the ``centre`` peaks, ``u`` their offsets along the normal;
    each start continues the line through the two samples before it."""
    tau = np.stack([-n_vec[:, 1], n_vec[:, 0]], axis=1)
    k = 2 * ALONG_SAMPLES + 1
    t = np.zeros((len(centre), k))
    u = np.zeros_like(t)
    found = np.zeros(t.shape, bool)
    found[:, ALONG_SAMPLES] = True
    for side in (1, -1):
        prev, before = np.zeros(len(centre)), np.zeros(len(centre))
        alive = np.ones(len(centre), bool)
        for j in range(1, ALONG_SAMPLES + 1):
            guess = 2.0 * prev - before if j > 1 else prev
            start = centre + (side * j) * tau + guess[:, None] * n_vec
            x, ok, _total = _peaks_along(grey, start, n_vec, sigma, SAMPLE_STEPS)
            col = ALONG_SAMPLES + side * j
            rel = x - centre
            u[:, col] = np.einsum("ij,ij->i", rel, n_vec)
            t[:, col] = np.einsum("ij,ij->i", rel, tau)
            ok &= alive & (np.abs(u[:, col] - guess) <= MAX_BEND)
            found[:, col] = ok
            before, prev = prev, np.where(ok, u[:, col], prev)
            alive = ok  # the curve ends at the first sample not found
    return t, u, found


def _fit_curve(t: np.ndarray, u: np.ndarray, wgt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(offset a, curvature c) (N,) of ``u = a + b t + c t^2 / 2 + c^3 t^4 / 8`` fitted to the
    weighted samples: linear in (a, b, c) with the t^4 term from the round before."""
    curv = np.zeros(len(t))
    a = np.zeros(len(t))
    basis = np.stack([np.ones_like(t), t, 0.5 * t * t], axis=2) * wgt[:, :, None]
    normal = np.einsum("nji,njk->nik", basis, basis) + 1e-9 * np.eye(3)
    for _ in range(FIT_ROUNDS):
        rhs = np.einsum("nji,nj->ni", basis, (u - (curv**3 / 8.0)[:, None] * t**4) * wgt)
        coef = np.linalg.solve(normal, rhs[:, :, None])[:, :, 0]
        a, curv = coef[:, 0], coef[:, 2]
    return a, curv


def gradient_peaks(grey: np.ndarray, points: np.ndarray, normals: np.ndarray,
                   sigma: float = SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """(edge points (N, 2) px, ok (N,)) from start ``points`` (N, 2) (x, y) and ``normals``
    (N,) rad towards the bright side; see the module docstring.

    ``ok`` is False, and the start point is returned, where the window does not fit inside the
    image, or the profile has no gradient peak there or it is more than ``MAX_MOVE`` px away.
    Where fewer than ``MIN_SIDE`` peaks are traced on either side, the centre peak is the
    estimate, with the level line's local curvature.
    """
    grey = np.asarray(grey, dtype=np.float64)
    start = np.asarray(points, dtype=np.float64)
    n_vec = np.stack([np.cos(normals), np.sin(normals)], axis=1)
    centre, ok, total = _peaks_along(grey, start, n_vec, sigma)
    t, u, found = _trace(grey, centre, n_vec, sigma)
    found &= ok[:, None]
    side = found[:, :ALONG_SAMPLES].sum(axis=1), found[:, ALONG_SAMPLES + 1:].sum(axis=1)
    traced = (side[0] >= MIN_SIDE) & (side[1] >= MIN_SIDE)
    wgt = found * np.exp(-0.5 * (t / ALONG_WEIGHT) ** 2)
    a, curv = _fit_curve(np.where(found, t, 0.0), np.where(found, u, 0.0), wgt)
    # too short to trace: the centre peak, with the level line's curvature there
    short = np.flatnonzero(~traced)
    a[short] = 0.0
    curv[short] = _curvature(grey, centre[short], n_vec[short], sigma, ALONG)
    # the peak lies c S^2 / 2 towards the centre of curvature
    x = centre + (a - 0.5 * curv * total)[:, None] * n_vec
    ok &= (np.hypot(*(x - start).T) <= MAX_MOVE) & np.all(np.isfinite(x), axis=1)
    return np.where(ok[:, None], x, start), ok
