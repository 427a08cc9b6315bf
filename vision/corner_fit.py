"""Photometric fit of an L-corner or X-junction: both edge lines at once, over their arms.

Two lines ``u_i(q) = n_i . q - rho_i`` (i = 1, 2; normals pointing into the bright side) meet
at the apex. With a Gaussian blur ``s`` (PSF and pixel together) the grey level is

    L-corner:    I = b + k Phi2(u1 / s, u2 / s; n1 . n2)
    X-junction:  I = b + k (Phi2(u1 / s, u2 / s; n1 . n2) + Phi2(-u1 / s, -u2 / s; n1 . n2))

with Phi2 the bivariate normal distribution function: the exact blurred wedge at any angle
(for perpendicular edges Phi2 is the product Phi(u1 / s) Phi(u2 / s)). Seven unknowns
(two angles, two offsets, blur, background, step) are fitted by Gauss-Newton to every pixel
within ``BAND`` px of either line and ``reach`` px of the apex: each arm over its visible
length, the pixels round the apex included. Where an arm ends before ``reach`` (the edge
stops, bends, or meets another structure) its band is cut at the first 1 px bin along the arm
whose pixels do not fit (mean squared residual above (3 noise)^2 + (5 % of the step)^2), and
the fit is repeated on what is left.

Shading. Light is never quite even. Each fit is therefore also tried under a light whose gain
is planar in the image, ``(1 + gx x + gy y) (b + k Phi2 ...)`` (x, y about the start apex),
nine unknowns. The shaded model is kept when it lowers the residual sum of squares by more
than ``SHADING_GAIN`` noise variances (two more unknowns lower it by about 2 on an evenly lit
scene, by more than 13.8 one time in a thousand), so an evenly lit corner keeps the
seven-unknown fit and its noise error. Under a gain 10 % higher on one side of the frame
(``python -m benchmarks.vision_corpus --only shading``) L-corners and X-junctions come back to
about their evenly lit error, and on surfaces textured with real photographs at 1 %
(``--only surfaces``) X-junctions' error halves. A background and a step planar each (eleven
unknowns) did as well on ramps and better on textured L-corners, but took a neighbouring
edge 5 px away for shading (0.0055 -> 0.012 px) and the own renderer's profile, filtered after
sampling, too. The arms are cut on the fit kept in the first round.

Curved light. A lens's vignetting falls off as r^2 about the optical axis, and a planar gain
cannot follow it where the corner sits near the axis (the gain's slope vanishes there, its
curvature does not). After the shaded fit, the fit is tried once more with the gain
``1 + gx x + gy y + g2 (x^2 + y^2)`` (ten unknowns, ``CornerFit.curved``), kept by the same
``SHADING_GAIN`` test against the fit kept so far. Under the second renderer's vignetting,
10 % and 30 % at the 64 px frame's corner (``--only shading``, development seeds, noise 1),
L-corners went 0.025 -> 0.0076 px and 0.043 -> 0.0098; evenly lit corners and the own
renderer's planar ramp never keep it. The Gauss-Newton damping is per unknown (a fraction of
each diagonal term): damped by the trace, which the curvature's column (r^2 up to ~800 px^2)
dominates, the curved fit had not converged after 10 steps (0.028 px off on a noise-free
corner, 0.007 after 30).

Texture. A textured surface adds correlated noise that an unweighted fit reads as a shifted
edge. After the second round, the texture's covariance is estimated from that fit's residual
(:mod:`vision.texture_noise`) and, where the texture is not negligible against the white noise,
the fit is repeated weighted by its inverse (``CornerFit.textured``). On photo-textured surfaces
at 1 % (``--only surfaces``, evaluation seeds) L-corners went 0.015 -> 0.0076 px noise-free and
0.018 -> 0.013 at noise 1, X-junctions 0.0051 -> 0.0026 and 0.0068 -> 0.0050; under the
corpus's vignetting, whose curved light leaves a correlated residual too, L-corners went
0.087 -> 0.020 px.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular
from scipy.ndimage import distance_transform_edt

from vision.cross_fit import _cdf, _phi
from vision.texture_noise import texture_whitening

BAND = 4.0  # px either side of a line
STEPS = 10
BIN_RESIDUAL = 3.0  # noise sigmas
BIN_STEP = 0.05  # fraction of the step
MIN_PIXELS = 40
FOREIGN_CLEARANCE = 3.0  # px: pixels this near another structure's edge pixel are left out
GAP = 3  # px: pixels this near the image border are left out
START_RADIUS = 8.0  # px round the apex: the starting background and step come from here
SHADING_GAIN = 30.0  # noise variances the shaded model must take off the residual sum
FLAT_UNKNOWNS = 7  # two angles, two offsets, blur, background, step
SHADED_UNKNOWNS = 9  # ... and the light's gain slopes in x and y
CURVED_UNKNOWNS = 10  # ... and its radial curvature


@dataclass(frozen=True)
class CornerFit:
    """Fitted lines (normal angles rad, offsets px), apex (2,) px, residual rms (grey
    levels), pixels used, blur (px), step (grey levels at the apex, negative for a dark
    wedge), whether the X-junction model was fitted, whether the shaded model (the light's
    gain planar in the image) was kept, whether the last round weighted its pixels by the
    surface texture's estimated covariance (:mod:`vision.texture_noise`), and whether the
    gain's radial curvature was kept too (``curved``)."""

    angles: tuple[float, float]
    rhos: tuple[float, float]
    apex: np.ndarray
    rms: float
    count: int
    blur: float = 0.0
    step: float = 0.0
    cross: bool = False
    shaded: bool = False
    textured: bool = False
    curved: bool = False


_GL_X, _GL_W = np.polynomial.legendre.leggauss(16)


def bivariate_cdf(h: np.ndarray, k: np.ndarray, rho: float) -> np.ndarray:
    """P(Y1 <= h, Y2 <= k) for standard normals of correlation ``rho`` (|rho| < 0.95):
    Phi(h) Phi(k) + (1 / 2 pi) int_0^asin(rho) exp(-(h^2 + k^2 - 2 h k sin t) / (2 cos^2 t)) dt,
    by 16-point Gauss-Legendre quadrature."""
    base = _cdf(h) * _cdf(k)
    if abs(rho) < 1e-12:
        return base
    top = float(np.arcsin(rho))
    t = 0.5 * top * (_GL_X + 1.0)
    st, c2 = np.sin(t), np.cos(t) ** 2
    hh, kk = h[..., None], k[..., None]
    f = np.exp(-(hh * hh + kk * kk - 2.0 * hh * kk * st) / (2.0 * c2))
    return base + (0.5 * top / (2.0 * np.pi)) * (f @ _GL_W)


def _bvn_terms(h: np.ndarray, k: np.ndarray, rho: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Phi2(h, k; rho) and its derivatives by h, k and rho."""
    q = np.sqrt(1.0 - rho * rho)
    val = bivariate_cdf(h, k, rho)
    dh = _phi(h) * _cdf((k - rho * h) / q)
    dk = _phi(k) * _cdf((h - rho * k) / q)
    drho = np.exp(-(h * h - 2 * rho * h * k + k * k) / (2 * q * q)) / (2 * np.pi * q)
    return val, dh, dk, drho


def _model(px: np.ndarray, py: np.ndarray, p: np.ndarray, cross: bool
           ) -> tuple[np.ndarray, np.ndarray]:
    """Model grey levels and the Jacobian (m, len(p)) for parameters p = (a1, r1, a2, r2, s,
    b, k), or with the shading (..., gx, gy): the light's gain ``1 + gx x + gy y`` at pixel
    (x, y) times the evenly lit model.

    The bright wedge {u1 >= 0, u2 >= 0} blurred by a Gaussian of sigma s is the bivariate
    normal probability Phi2(u1 / s, u2 / s; n1 . n2); an X-junction adds the opposite wedge,
    Phi2(-u1 / s, -u2 / s; n1 . n2)."""
    a1, r1, a2, r2, s, b, k = p[:FLAT_UNKNOWNS]
    terms = _gain_terms(px, py, len(p))
    gain = _gain(terms, p)
    rho = float(np.clip(np.cos(a1 - a2), -0.95, 0.95))
    u1 = px * np.cos(a1) + py * np.sin(a1) - r1
    u2 = px * np.cos(a2) + py * np.sin(a2) - r2
    z1, z2 = u1 / s, u2 / s
    shape, d1, d2, dr = _bvn_terms(z1, z2, rho)
    if cross:
        opp, e1, e2, er = _bvn_terms(-z1, -z2, rho)
        shape, d1, d2, dr = shape + opp, d1 - e1, d2 - e2, dr + er
    drho_da1 = -np.sin(a1 - a2)
    du1_da = -px * np.sin(a1) + py * np.cos(a1)
    du2_da = -px * np.sin(a2) + py * np.cos(a2)
    kg = gain * k
    columns = [
        kg * (d1 * du1_da / s + dr * drho_da1), -kg * d1 / s,
        kg * (d2 * du2_da / s - dr * drho_da1), -kg * d2 / s,
        -kg * (d1 * z1 + d2 * z2) / s,
        gain * np.ones_like(px), gain * shape,
    ]
    plain = b + k * shape
    columns += [term * plain for term in terms]
    return gain * plain, np.stack(columns, axis=1)


def _gain_terms(px: np.ndarray, py: np.ndarray, unknowns: int) -> list[np.ndarray]:
    """The light's gain terms for a fit of ``unknowns`` unknowns: none (flat), x and y
    (shaded), and x^2 + y^2 (curved)."""
    return [px, py, px * px + py * py][:unknowns - FLAT_UNKNOWNS]


def _gain(terms: list[np.ndarray], p: np.ndarray) -> np.ndarray | float:
    """The light's relative gain under the fit ``p``, from its gain ``terms`` at the pixels
    (:func:`_gain_terms`); 1.0 for a flat fit."""
    gain: np.ndarray | float = 1.0
    for coef, term in zip(p[FLAT_UNKNOWNS:], terms, strict=True):
        gain = gain + coef * term
    return gain


def _band(px: np.ndarray, py: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Pixels within BAND of either line."""
    u1 = px * np.cos(p[0]) + py * np.sin(p[0]) - p[1]
    u2 = px * np.cos(p[2]) + py * np.sin(p[2]) - p[3]
    return np.minimum(np.abs(u1), np.abs(u2)) <= BAND


def _arms(px: np.ndarray, py: np.ndarray, p: np.ndarray, apex: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel: which line's band it is nearest (0/1), and its signed position along it."""
    a1, r1, a2, r2 = p[:4]
    u1 = px * np.cos(a1) + py * np.sin(a1) - r1
    u2 = px * np.cos(a2) + py * np.sin(a2) - r2
    which = (np.abs(u2) < np.abs(u1)).astype(np.int64)
    a = np.where(which == 0, a1, a2)
    along = -(px - apex[0]) * np.sin(a) + (py - apex[1]) * np.cos(a)
    return which, along


def _apex(p: np.ndarray) -> np.ndarray | None:
    m = np.array([[np.cos(p[0]), np.sin(p[0])], [np.cos(p[2]), np.sin(p[2])]])
    if abs(np.linalg.det(m)) < 0.2:  # lines within ~12 degrees of parallel
        return None
    return np.linalg.solve(m, np.array([p[1], p[3]]))


def _gauss_newton(px: np.ndarray, py: np.ndarray, vals: np.ndarray, p: np.ndarray,
                  cross: bool, whitening: np.ndarray | None = None) -> np.ndarray | None:
    """Least squares from ``p``; with ``whitening`` (the lower Cholesky factor of the pixels'
    noise covariance) weighted by that covariance's inverse."""
    p = p.copy()
    for _ in range(STEPS):
        model, jac = _model(px, py, p, cross)
        res = vals - model
        if whitening is not None:
            jac = solve_triangular(whitening, jac, lower=True, check_finite=False)
            res = solve_triangular(whitening, res, lower=True, check_finite=False)
        a = jac.T @ jac
        a[np.diag_indices_from(a)] += 1e-9 * np.diag(a) + 1e-12
        try:
            delta = np.linalg.solve(a, jac.T @ res)
        except np.linalg.LinAlgError:
            return None
        delta[[0, 2]] = np.clip(delta[[0, 2]], -0.05, 0.05)
        delta[[1, 3]] = np.clip(delta[[1, 3]], -0.5, 0.5)
        p += delta
        p[4] = float(np.clip(p[4], 0.3, 5.0))
        if np.all(np.abs(delta[:4]) < 1e-7):
            break
    return p


def _fit_shading(px: np.ndarray, py: np.ndarray, vals: np.ndarray, p: np.ndarray,
                 cross: bool, noise: float) -> np.ndarray | None:
    """The flat fit from ``p``'s first seven unknowns; then the shaded and the curved ones, each
    started from the fit kept so far (and ``p``'s own gain terms where it has them) and kept
    when it lowers the residual sum of squares by more than ``SHADING_GAIN`` noise variances."""
    kept = _gauss_newton(px, py, vals, p[:FLAT_UNKNOWNS], cross)
    if kept is None or _apex(kept) is None:
        return None
    kept_sum = _sum_squares(px, py, vals, kept, cross)
    for unknowns in (SHADED_UNKNOWNS, CURVED_UNKNOWNS):
        start = np.zeros(unknowns)
        start[:len(kept)] = kept
        prior = p[len(kept):unknowns]
        start[len(kept):len(kept) + len(prior)] = prior
        fitted = _gauss_newton(px, py, vals, start, cross)
        if fitted is None or _apex(fitted) is None:
            continue
        fitted_sum = _sum_squares(px, py, vals, fitted, cross)
        if kept_sum - fitted_sum > SHADING_GAIN * max(noise, 0.5) ** 2:
            kept, kept_sum = fitted, fitted_sum
    return kept


def _sum_squares(px: np.ndarray, py: np.ndarray, vals: np.ndarray, p: np.ndarray,
                 cross: bool) -> float:
    model, _ = _model(px, py, p, cross)
    return float(np.sum((vals - model) ** 2))


def fit_corner(grey: np.ndarray, angles: tuple[float, float], rhos: tuple[float, float],
               cross: bool, reach: float, noise: float,
               foreign: np.ndarray | None = None) -> CornerFit | None:
    """Fit the corner model starting from two lines (normal angles rad, offsets px, normals
    into the bright side); None when the fit fails or the lines come out near parallel.
    ``foreign`` (M, 2) px are edge pixels of other structures: pixels within
    ``FOREIGN_CLEARANCE`` px of one are left out of the fit."""
    p = np.array([angles[0], rhos[0], angles[1], rhos[1], 1.0, 0.0, 0.0])
    apex = _apex(p)
    if apex is None:
        return None
    h, w = grey.shape
    r = int(np.ceil(reach + BAND))
    x0, x1 = max(int(apex[0]) - r, GAP), min(int(apex[0]) + r + 1, w - GAP)
    y0, y1 = max(int(apex[1]) - r, GAP), min(int(apex[1]) + r + 1, h - GAP)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    ys, xs = np.mgrid[y0:y1, x0:x1]
    # coordinates about the start apex keep the angle and offset well conditioned
    px_all = xs.ravel() - apex[0]
    py_all = ys.ravel() - apex[1]
    vals_all = grey[y0:y1, x0:x1].ravel().astype(np.float64)
    clear = _clear_of(foreign, (x0, y0, x1, y1))
    p[1] -= np.cos(p[0]) * apex[0] + np.sin(p[0]) * apex[1]
    p[3] -= np.cos(p[2]) * apex[0] + np.sin(p[2]) * apex[1]
    origin = apex.copy()
    u1 = px_all * np.cos(p[0]) + py_all * np.sin(p[0]) - p[1]
    u2 = px_all * np.cos(p[2]) + py_all * np.sin(p[2]) - p[3]
    close = np.hypot(px_all, py_all) <= START_RADIUS
    inner = close & (u1 > 2.0) & (u2 > 2.0)
    outer = close & (u1 > 2.0 if cross else u1 < -2.0) & (u2 < -2.0)  # a dark quadrant
    if inner.sum() < 3 or outer.sum() < 3:
        return None
    p[5] = float(np.median(vals_all[outer]))
    p[6] = float(np.median(vals_all[inner])) - p[5]
    lo, hi = np.full(2, -reach), np.full(2, reach)
    which, along = _arms(px_all, py_all, p, np.zeros(2))
    near = _band(px_all, py_all, p) & (along >= lo[which]) & (along <= hi[which]) & clear
    model, _ = _model(px_all[near], py_all[near], p, cross)
    lo, hi = _trim(vals_all[near] - model, which[near], along[near], reach, abs(p[6]), noise)
    for _round in range(2):
        local = _apex(p)
        which, along = _arms(px_all, py_all, p, np.zeros(2) if local is None else local)
        near = _band(px_all, py_all, p) & (along >= lo[which]) & (along <= hi[which]) & clear
        if near.sum() < MIN_PIXELS:
            return None
        fitted = _fit_shading(px_all[near], py_all[near], vals_all[near], p, cross, noise)
        if fitted is None:
            return None
        p = fitted
        model, _ = _model(px_all[near], py_all[near], p, cross)
        res = vals_all[near] - model
        if _round == 0:
            lo2, hi2 = _trim(res, which[near], along[near], reach, abs(p[6]), noise)
            lo, hi = np.maximum(lo, lo2), np.minimum(hi, hi2)
    weighted = _fit_textured(px_all[near], py_all[near], vals_all[near], p, cross, model)
    if weighted is not None:
        p = weighted
        model, _ = _model(px_all[near], py_all[near], p, cross)
        res = vals_all[near] - model
    apex_local = _apex(p)
    if apex_local is None:
        return None
    rms = float(np.sqrt(np.mean(res * res)))
    rho1 = p[1] + np.cos(p[0]) * origin[0] + np.sin(p[0]) * origin[1]
    rho2 = p[3] + np.cos(p[2]) * origin[0] + np.sin(p[2]) * origin[1]
    return CornerFit((float(p[0]), float(p[2])), (float(rho1), float(rho2)),
                     apex_local + origin, rms, int(near.sum()), float(p[4]),
                     _step_at(p, apex_local), cross, len(p) > FLAT_UNKNOWNS,
                     weighted is not None, len(p) == CURVED_UNKNOWNS)


def _clear_of(foreign: np.ndarray | None, box: tuple[int, int, int, int]) -> np.ndarray:
    """Per pixel of ``box`` (x0, y0, x1, y1), raveled: farther than ``FOREIGN_CLEARANCE`` px
    from every ``foreign`` edge pixel."""
    x0, y0, x1, y1 = box
    if foreign is None or len(foreign) == 0:
        return np.ones((y1 - y0) * (x1 - x0), dtype=bool)
    free = np.ones((y1 - y0, x1 - x0), dtype=bool)
    ix = np.rint(foreign[:, 0]).astype(np.int64) - x0
    iy = np.rint(foreign[:, 1]).astype(np.int64) - y0
    inside = (ix >= 0) & (ix < x1 - x0) & (iy >= 0) & (iy < y1 - y0)
    free[iy[inside], ix[inside]] = False
    if free.all():
        return free.ravel()
    return (distance_transform_edt(free) > FOREIGN_CLEARANCE).ravel()


def _fit_textured(px: np.ndarray, py: np.ndarray, vals: np.ndarray, p: np.ndarray,
                  cross: bool, model: np.ndarray) -> np.ndarray | None:
    """The fit ``p`` (its grey levels ``model``) again, weighted by the surface texture's
    covariance estimated from its residual; None where the texture is too weak to weight or the
    fit fails."""
    if abs(p[6]) < 1e-6:
        return None
    res = vals - model
    gain = _gain(_gain_terms(px, py, len(p)), p)
    shape = np.clip((model / gain - p[5]) / p[6], 0.0, 1.0)
    whitening = texture_whitening(px, py, res, gain * (p[5] + p[6]) * shape,
                                  gain * p[5] * (1.0 - shape))
    if whitening is None:
        return None
    fitted = _gauss_newton(px, py, vals, p, cross, whitening)
    return fitted if fitted is not None and _apex(fitted) is not None else None


def _step_at(p: np.ndarray, point: np.ndarray) -> float:
    """The fitted step (grey levels) at ``point`` (px about the start apex)."""
    terms = _gain_terms(np.asarray(point[0]), np.asarray(point[1]), len(p))
    return float(p[6] * _gain(terms, p))


def _trim(res: np.ndarray, which: np.ndarray, along: np.ndarray, reach: float, k: float,
          noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Per line, the interval along it round the apex over which every 1 px bin fits."""
    limit = (BIN_RESIDUAL * max(noise, 0.5)) ** 2 + (BIN_STEP * k) ** 2
    lo, hi = np.full(2, -reach), np.full(2, reach)
    n_bins = int(2 * reach) + 1
    for line in (0, 1):
        sel = which == line
        idx = np.clip(np.floor(along[sel] + reach + 0.5).astype(np.int64), 0, n_bins - 1)
        sq = np.bincount(idx, res[sel] ** 2, n_bins)
        cnt = np.bincount(idx, None, n_bins)
        bad = (cnt > 0) & (sq > limit * cnt)
        centre = n_bins // 2
        pos = np.arange(n_bins)
        # the apex region is where the two bands overlap: only cut beyond BAND from it
        right = pos[bad & (pos > centre + BAND)]
        left = pos[bad & (pos < centre - BAND)]
        if len(right):
            hi[line] = right.min() - centre - 0.5
        if len(left):
            lo[line] = left.max() - centre + 0.5
    return lo, hi
