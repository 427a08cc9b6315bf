"""Cramér–Rao bounds on photo-textured surfaces (the ``surfaces`` section): a corner's apex
(:func:`apex_bound`) and a straight edge's offset on the contour fit's band (:func:`edge_bound`).

The texture of :mod:`benchmarks.corpus.surfaces` is taken as Gaussian noise with its own
measured autocovariance: a photo's normalised crops, blurred and area-sampled as the surface
renderer does, averaged over many crops (:func:`texture_autocovariance`). Each region's texture
scales with its grey, the two regions' textures are independent, and the sensor's white noise
(shot and read noise, PRNU, rounding) adds to it:

    C = contrast^2 (G_in G_in^T + G_out G_out^T) * R(x_i - x_j) + diag(white)

over the pixels within 4 px of either line (the wedge fit's band). The bound is that of the
apex under the wedge model with every unknown free (two angles, two offsets, blur, background,
step and the light's two gain slopes): ``cov = D (J^T C^-1 J)^-1 D^T``, ``D`` the apex's
derivative by the lines, reported as the mean |error| of that 2-D Gaussian. The lines, blur
and step come from the wedge fit to the untextured, noise-free scene of the same seed. An
estimator that knew C exactly could reach it; :mod:`vision.texture_noise` estimates C.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.special import ndtr

from benchmarks.corpus import optics
from benchmarks.corpus import scenes as cs
from benchmarks.corpus import surfaces as surf
from benchmarks.corpus import texture as tx
from vision.corner_fit import bivariate_cdf
from vision.intersections import fit_intersections

BAND = 4.0  # px either side of a line
GAP = 3  # px: the frame's rim the fit leaves out
SIZE = 64  # px: the corpus's corner frames
CROPS = 40  # crops averaged per photo
FIELD = 2 * SIZE  # px: each crop's side, twice the frames' so the long lags are estimated
UNKNOWNS = 9


def texture_autocovariance(photo: str, rng: np.random.Generator, blur: float = 0.8,
                           crops: int = CROPS) -> np.ndarray:
    """R (2 FIELD, 2 FIELD), R[dy % 2 FIELD, dx % 2 FIELD]: the relative texture's
    autocovariance in output pixels (R[0, 0] is its variance after the blur and the area
    sampling), from ``crops`` fields of FIELD px. The estimate divides by the field's size, not
    by each lag's overlap, so that it stays positive semi-definite (an unbiased estimate at
    long lags is not, and gave negative apex variances); at the bands' lags (up to about 60 px)
    that shrinks it by at most half."""
    up = surf.UP
    pad = 2 * FIELD
    acc = np.zeros((pad, pad))
    for _ in range(crops):
        crop = surf.texture_crop(photo, (FIELD * up, FIELD * up), rng)
        crop = cv2.GaussianBlur(crop, (0, 0), blur * up, borderType=cv2.BORDER_REPLICATE)
        field = np.zeros((pad, pad))
        field[:FIELD, :FIELD] = cv2.resize(crop, (FIELD, FIELD), interpolation=cv2.INTER_AREA)
        acc += np.abs(np.fft.fft2(field)) ** 2
    return np.real(np.fft.ifft2(acc)) / (crops * FIELD * FIELD)


def _wedge(px: np.ndarray, py: np.ndarray, p: np.ndarray, cross: bool) -> np.ndarray:
    """Grey levels of the shaded blurred wedge, p = (a1, r1, a2, r2, s, b, k, gx, gy)."""
    a1, r1, a2, r2, s, b, k, gx, gy = p
    rho = float(np.clip(np.cos(a1 - a2), -0.95, 0.95))
    z1 = (px * np.cos(a1) + py * np.sin(a1) - r1) / s
    z2 = (px * np.cos(a2) + py * np.sin(a2) - r2) / s
    shape = bivariate_cdf(z1, z2, rho)
    if cross:
        shape = shape + bivariate_cdf(-z1, -z2, rho)
    return (1.0 + gx * px + gy * py) * (b + k * shape)


def _information(px: np.ndarray, py: np.ndarray, model: np.ndarray, grey_in: np.ndarray,
                 grey_out: np.ndarray, jac: np.ndarray, photo_cov: np.ndarray, contrast: float,
                 sensor: optics.Optics) -> np.ndarray:
    """Fisher information ``J^T C^-1 J`` of the pixels at (px, py) px: C the regions' texture
    (relative std ``contrast``, autocovariance ``photo_cov``, scaled by each pixel's grey from
    the bright region and from the dark one) plus the sensor's white noise at the model's grey
    (shot and read noise, PRNU, rounding)."""
    white = np.array([sensor.noise_at(float(g)) ** 2 for g in model])
    white += (sensor.prnu * model) ** 2 + 1.0 / 12.0
    n = photo_cov.shape[0]
    dx = np.rint(px[:, None] - px[None, :]).astype(np.int64) % n
    dy = np.rint(py[:, None] - py[None, :]).astype(np.int64) % n
    cov = contrast**2 * (np.outer(grey_in, grey_in) + np.outer(grey_out, grey_out))
    cov = cov * photo_cov[dy, dx] + np.diag(white)
    info: np.ndarray = jac.T @ np.linalg.solve(cov, jac)
    return info


def _apex(p: np.ndarray) -> np.ndarray:
    m = np.array([[np.cos(p[0]), np.sin(p[0])], [np.cos(p[2]), np.sin(p[2])]])
    return np.linalg.solve(m, np.array([p[1], p[3]]))


def apex_bound(kind: str, seed: int, photo_cov: np.ndarray, contrast: float,
               noise: float) -> float:
    """Mean |apex error| (px) bound of one corpus corner (``kind`` "L" or "X", ``seed``) on a
    surface of relative texture ``contrast`` with autocovariance ``photo_cov``, under the
    second renderer's sensor at ``noise``."""
    scene = cs.corners(surf.Surface(tx.PHOTOS[0], 0.0), [seed],
                       cs.Condition(0.8, 0.0), kind)[0]
    apex = scene.truth["point"]
    found = fit_intersections(scene.image, apex[None, :])[0]
    if found is None or found[1] is None:
        return float("nan")
    fit = found[1]
    ys, xs = np.mgrid[GAP:SIZE - GAP, GAP:SIZE - GAP]
    px, py = xs.ravel() - apex[0], ys.ravel() - apex[1]
    a1, a2 = fit.angles
    r1 = fit.rhos[0] - np.cos(a1) * apex[0] - np.sin(a1) * apex[1]
    r2 = fit.rhos[1] - np.cos(a2) * apex[0] - np.sin(a2) * apex[1]
    u1 = px * np.cos(a1) + py * np.sin(a1) - r1
    u2 = px * np.cos(a2) + py * np.sin(a2) - r2
    band = np.minimum(np.abs(u1), np.abs(u2)) <= BAND
    px, py = px[band], py[band]
    low, high = cs.EDGE_LOW, cs.EDGE_HIGH
    p = np.array([a1, r1, a2, r2, fit.blur, low, high - low, 0.0, 0.0])
    cross = kind == "X"
    model = _wedge(px, py, p, cross)
    jac = np.empty((len(px), UNKNOWNS))
    for i in range(UNKNOWNS):
        h = 1e-5 * max(1.0, abs(p[i]))
        up, down = p.copy(), p.copy()
        up[i] += h
        down[i] -= h
        jac[:, i] = (_wedge(px, py, up, cross) - _wedge(px, py, down, cross)) / (2 * h)
    inside = (model - low) / (high - low)
    info = _information(px, py, model, high * inside, low * (1.0 - inside), jac, photo_cov,
                        contrast, cs.second_optics(cs.Condition(0.8, noise)))
    base = _apex(p)
    deriv = np.zeros((2, UNKNOWNS))
    for i in range(4):
        q = p.copy()
        q[i] += 1e-6
        deriv[:, i] = (_apex(q) - base) / 1e-6
    apex_cov = deriv @ np.linalg.solve(info, deriv.T)
    # the 2-D Gaussian's mean |error|, drawn along its principal axes (eigh: rounding cannot
    # make a variance negative)
    variances, axes = np.linalg.eigh(0.5 * (apex_cov + apex_cov.T))
    unit = np.random.default_rng(0).standard_normal((20000, 2))
    draws = (unit * np.sqrt(np.maximum(variances, 0.0))) @ axes.T
    return float(np.mean(np.hypot(draws[:, 0], draws[:, 1])))


EDGE_HALF_WIDTH = 5.0  # px across: the contour fit's band (vision.edge_contour.HALF_WIDTH)
EDGE_HALF_LENGTH = 24.0  # px along: its last stage


def edge_bound(photo_cov: np.ndarray, contrast: float, noise: float, blur: float = 0.8
               ) -> float:
    """Mean |offset error| (px) bound of a straight 120-grey edge (60 | 180) on a surface of
    relative texture ``contrast`` with autocovariance ``photo_cov``, under the second
    renderer's sensor at ``noise``: the pixels of the contour fit's full band, eight unknowns
    (offset, angle, curvature, blur, background, step and the light's two gain slopes),
    averaged over three angles and two sub-pixel phases."""
    low, high = cs.EDGE_LOW, cs.EDGE_HIGH
    s = float(np.hypot(blur, np.sqrt(1.0 / 12.0)))  # the PSF and the pixel's box
    sensor = cs.second_optics(cs.Condition(blur, noise))
    reach = int(EDGE_HALF_LENGTH + EDGE_HALF_WIDTH) + 1
    variances = []
    for ang in np.deg2rad([7.0, 25.0, 50.0]):
        for phase in (0.0, 0.3):
            ys, xs = np.mgrid[-reach:reach + 1, -reach:reach + 1]
            px, py = xs.ravel() + phase, ys.ravel().astype(np.float64)
            u = px * np.cos(ang) + py * np.sin(ang)
            t = -px * np.sin(ang) + py * np.cos(ang)
            keep = (np.abs(u) <= EDGE_HALF_WIDTH) & (np.abs(t) <= EDGE_HALF_LENGTH)
            px, py, u, t = px[keep], py[keep], u[keep], t[keep]
            z = u / s
            step = ndtr(z)
            model = low + (high - low) * step
            kg = (high - low) * np.exp(-0.5 * z * z) / (np.sqrt(2 * np.pi) * s)
            jac = np.stack([-kg, kg * t, -0.5 * kg * (t * t + s * s), -kg * z,
                            np.ones_like(z), step, u * model, t * model], axis=1)
            info = _information(px, py, model, high * step, low * (1.0 - step), jac,
                                photo_cov, contrast, sensor)
            variances.append(float(np.linalg.inv(info)[0, 0]))
    return float(np.sqrt(2.0 / np.pi) * np.sqrt(np.mean(variances)))
