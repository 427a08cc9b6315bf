"""Edge points from a support along the contour: a blurred circular-arc step fitted to a band.

The single-point fit (:mod:`vision.edge_fit`) uses the pixels within 4 px of the point: about
8 px of edge. Its noise error is close to the Cramer-Rao bound of that support, and the bound
itself is about 0.007-0.011 px at noise sigma 1 on a 120 grey step (blur 0.7-1.2 px). A
point's estimate may use more data along the edge: the pixels of the same contour on either
side, as sub-pixel contour methods do. Here each point's local curve is fitted to the band

    |d(q)| <= HALF_WIDTH,   |arc(q)| <= T

(``d`` the signed distance of pixel ``q`` to the current arc, ``arc`` its arc length from the
point) with the model ``I(q) = b + k Phi((d(q) - c s^2 / 2) / s)``, where the edge is a circular
arc of curvature ``c`` through ``p + l n`` (exact distance to a circle, so a 12 px disc is
followed over +-70 degrees; c = 0 is a straight line), ``s`` the blur, ``b`` and ``k`` the
background and step; the ``c s^2 / 2`` term is the blurred contour's shift as in
:mod:`vision.edge_fit`. The unknowns are the same six (offset, angle, curvature, blur,
background, step). The support grows in stages (``STAGES``: T = 8, 14, then 24 px), each
seeded by the one before and laid along the arc it found; pixels within ``EDGE_GAP`` px of the
image border are left out (filters pad the image there).

The same contour only: after each stage the band is cut, on either side, at the first arc
position (1 px bins) whose pixels do not fit the step (mean squared residual above
(1.5 noise)^2 + (2 % of the step)^2: the edge ended, bent into a corner, met another
structure, or its profile changed along a photographed edge), backed off by ``BACKOFF`` px
(the blurred end of the edge), and refitted on what is left. A stage that fails (too little
support, a residual above that of a blurred step, a point further from the single-point estimate
than 1 px or than that estimate's noise explains: ``MAX_SHIFT`` + ``SHIFT_SIGMAS`` x
:func:`point_sd`) keeps the previous stage's point, so the single-point estimate is the
fallback. The last test matters on photographs: a band that fits the step bin by bin can
still take in a neighbouring structure or a changed profile, and without the test 3 % of the
real-texture suite's camera pairs (development seeds, noise 1) differed by more than 0.05 px,
up to 0.35 px. The corpus's synthetic edge figures, up to noise sigma 3, do not change.

Shading. Light is never quite even: a gain that changes by a fraction ``a`` per px across the
edge moves every blurred-step estimate (the single-point fit, the Zernike moments, the
gradient's peak) by about 3-4 ``a`` px, 0.01 px at 0.3 % per px. Each stage's fit is therefore
also tried under a light whose gain is planar over the band, ``(1 + gu u + gt t) (b + k Phi)``
(``u``, ``t`` across and along the edge as the stage's first, evenly lit fit found it, about
the point), which holds a gain ramp in any direction exactly to first order: eight unknowns.

The shaded fit is kept where it lowers the residual sum of squares by more than
``SHADING_GAIN`` noise variances and then fits to within ``MAX_RESIDUAL`` noise sigmas rms.
Two more unknowns lower the sum by about 2 on an evenly lit edge, so an evenly lit edge keeps
the six-unknown fit; a profile filtered after sampling, as the own renderer draws, is taken
for shading only at blur 0.5 (that renderer's worst bias over phase 0.024 -> 0.029 px). The
band is still cut on the evenly lit fit's residuals, so that the shading cannot take in a
neighbouring edge. A curved illumination (vignetting near its centre) is not held by it: a
radial curvature term as in :mod:`vision.corner_fit` (nine unknowns) took the second renderer's
straight edges under 10 % vignetting from 0.0052 to 0.0020 px and discs under 30 % from 0.014 to
0.0013 (evaluation seeds, noise-free), but read texture as curved light (straight edges on
photo-textured surfaces at 1 %: 0.0057 -> 0.0062), and tried only on top of a kept planar gain
it lost most of the vignetting's gain; it is not used. On
the corpus's straight edges with the gain 10 % higher on one side of the frame (0.2 % per px,
noise-free) the mean error falls 0.015 -> 0.003 px (``tests/unit/vision/test_uneven_light.py``).
A background and a step planar each (ten unknowns) did less (0.0035 px) and took a profile
filtered after sampling for shading: the own renderer's worst bias went 0.024 -> 0.039 px.

Texture. A textured surface adds noise correlated over a few px, which an unweighted fit
reads as a shifted edge. The last stage is therefore fitted again, where the residual shows a
texture worth it, weighted by the texture's covariance estimated from that residual, block by
block along the edge (:mod:`vision.edge_texture`, :mod:`vision.texture_noise`). On edges drawn
on photo-textured surfaces at 1 % (development seeds, noise-free) straight edges went 0.0060
-> 0.0036 px and curved ones 0.0055 -> 0.0034; the band's bound there is 0.0027.

The Cramer-Rao bound for this support (six unknowns, a straight edge, full band) is
:func:`benchmarks.vision_corpus.crb_edge_contour`; on the corpus's edges (noise 1, step 120)
the measured mean is 1.1-1.25x of it (``python -m benchmarks.vision_corpus --only edges``).
"""

from __future__ import annotations

import functools

import numpy as np

from vision.cross_fit import _cdf, _phi
from vision.edge_fit import MAX_RESIDUAL, EdgeFit
from vision.edge_texture import BandWhitening, band_whitening
from vision.texture_noise import QUANTISATION, texture_rows

HALF_WIDTH = 5.0  # px across the edge
STAGES = (8.0, 14.0, 24.0)  # px half lengths along the edge
STEPS = 5  # Gauss-Newton steps per fit
CHUNK = 256  # points per vectorised block
BIN_RESIDUAL = 1.5  # noise sigmas: an arc bin whose pixels fit worse ends the contour
BIN_STEP = 0.02  # ... plus this fraction of the step
MIN_PIXELS = 24
BACKOFF = 3.0  # px: the band ends this far before the first bin that does not fit
EDGE_GAP = 3  # px: pixels this near the image border are left out (filters pad them there)
MAX_SHIFT = 0.03  # px a stage may leave the single-point estimate by, beyond its noise ...
SHIFT_SIGMAS = 4.0  # ... of this many of the single-point fit's standard deviations
SHADING_GAIN = 100.0  # noise variances the shaded fit must take off the residual sum of squares
TEXTURE_CHUNK = 32  # points weighted by the texture at a time (bounds the blocks' memory)


@functools.lru_cache(maxsize=4)
def _box(half: int) -> np.ndarray:
    ys, xs = np.mgrid[-half:half + 1, -half:half + 1]
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int64)


def _arc_geometry(dx: np.ndarray, dy: np.ndarray, ell: np.ndarray, phi: np.ndarray,
                  curv: np.ndarray) -> tuple[np.ndarray, ...]:
    """Signed distance ``d`` (to the bright side), arc length, and dd/dl, dd/dphi, dd/dc."""
    c, sn = np.cos(phi)[:, None], np.sin(phi)[:, None]
    u = dx * c + dy * sn
    t = -dx * sn + dy * c
    cv = curv[:, None]
    w = u - ell[:, None]
    m = w * w + t * t
    root = np.sqrt(np.maximum((1.0 - cv * w) ** 2 + (cv * t) ** 2, 1e-12))
    d = (2.0 * w - cv * m) / (1.0 + root)
    dd_dl = -(1.0 - cv * w) / root
    dd_dphi = t * (1.0 + cv * ell[:, None]) / root
    dr_dc = (-w + cv * m) / root
    dd_dc = (-m * (1.0 + root) - (2.0 * w - cv * m) * dr_dc) / (1.0 + root) ** 2
    small = np.abs(cv) < 1e-9
    arc = np.where(small, t, np.arctan2(cv * t, 1.0 - cv * w) / np.where(small, 1.0, cv))
    return d, arc, dd_dl, dd_dphi, dd_dc


def _fit_block(vals: np.ndarray, dx: np.ndarray, dy: np.ndarray, wgt: np.ndarray,
               state: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Gauss-Newton on (l, phi, c, s, b, k) over the weighted pixels (fixed support)."""
    return _gauss_newton(vals, dx, dy, wgt, state, None)[0]


def _gauss_newton(vals: np.ndarray, dx: np.ndarray, dy: np.ndarray, wgt: np.ndarray,
                  state: tuple[np.ndarray, ...], frame: np.ndarray | None,
                  whitening: BandWhitening | None = None, shade0: np.ndarray | None = None
                  ) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """STEPS Gauss-Newton steps on (l, phi, c, s, b, k) over the weighted pixels; with
    ``frame`` (2, n, m: the pixels' u across and t along the edge) also on the light's gain
    slopes (gu, gt) (n, 2), from ``shade0`` (default an even light); with ``whitening``
    weighted by the texture's covariance. Returns the six and the slopes (zero without
    ``frame``)."""
    ell, phi, curv, s, b, k = (a.copy() for a in state)
    shade = np.zeros((len(ell), 2)) if shade0 is None else shade0.copy()
    # the flat fit is damped by its trace; the shaded and the weighted ones lightly, since
    # their coordinates run to 24 px and a damping that large would hold back the background
    # and step
    damping = 1e-6 if frame is None and whitening is None else 1e-9
    for _ in range(STEPS):
        d, _arc, dl, dphi, dc = _arc_geometry(dx, dy, ell, phi, curv)
        sv, cv = s[:, None], curv[:, None]
        z = (d - 0.5 * cv * sv * sv) / sv
        f = _cdf(z)
        plain = b[:, None] + k[:, None] * f
        gain = np.ones_like(z) if frame is None else _gain(shade, frame)
        kg = gain * k[:, None] * _phi(z) / sv
        columns = [kg * dl, kg * dphi, kg * (dc - 0.5 * sv * sv), -kg * (z + cv * sv),
                   gain, gain * f]
        if frame is not None:
            columns += [frame[0] * plain, frame[1] * plain]
        jac = np.stack(columns, axis=2) * wgt[:, :, None]
        r = (vals - gain * plain) * wgt
        if whitening is not None:
            jac, r = whitening.apply(jac, r)
        a = np.matmul(jac.transpose(0, 2, 1), jac)
        rhs = np.matmul(jac.transpose(0, 2, 1), r[:, :, None])[:, :, 0]
        a += np.eye(len(columns))[None] * (damping * np.trace(a, axis1=1, axis2=2)[:, None, None]
                                           + 1e-12)
        delta = np.linalg.solve(a, rhs[:, :, None])[:, :, 0]
        ell += np.clip(delta[:, 0], -0.5, 0.5)
        phi += np.clip(delta[:, 1], -0.1, 0.1)
        curv += np.clip(delta[:, 2], -0.05, 0.05)
        s = np.clip(s + np.clip(delta[:, 3], -0.3, 0.3), 0.25, 5.0)
        b += delta[:, 4]
        k += delta[:, 5]
        if frame is not None:
            shade += delta[:, 6:]
    return (ell, phi, curv, s, b, k), shade


def _gain(shade: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """The light's relative gain (n, m) at the band's pixels: ``1 + gu u + gt t``."""
    u0, t0 = frame
    return 1.0 + shade[:, 0:1] * u0 + shade[:, 1:2] * t0


def _frame(dx: np.ndarray, dy: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """(2, n, m): the pixels' coordinates across (u) and along (t) the normal ``phi`` (n,)."""
    c, sn = np.cos(phi)[:, None], np.sin(phi)[:, None]
    return np.stack([dx * c + dy * sn, -dx * sn + dy * c])


def _fit(vals: np.ndarray, dx: np.ndarray, dy: np.ndarray, frame: np.ndarray,
         wgt: np.ndarray, state: tuple[np.ndarray, ...], noise: float
         ) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """Per point the six-unknown fit, or the shaded fit started from it where that lowers the
    residual sum of squares by more than ``SHADING_GAIN`` noise variances and leaves no more
    than ``MAX_RESIDUAL`` noise sigmas rms; and the gain slopes (n, 2), zero where the fit is
    flat."""
    flat = _fit_block(vals, dx, dy, wgt, state)
    shaded, shade = _gauss_newton(vals, dx, dy, wgt, flat, frame)
    none = np.zeros_like(shade)
    r_flat, _ = _residuals(vals, dx, dy, flat)
    r_shaded, _ = _residuals(vals, dx, dy, shaded, frame, shade)
    drop = ((r_flat * r_flat - r_shaded * r_shaded) * wgt).sum(axis=1)
    floor = max(noise, 0.5)
    rms = np.sqrt((r_shaded * r_shaded * wgt).sum(axis=1) / np.maximum(wgt.sum(axis=1), 1.0))
    use = (drop > SHADING_GAIN * floor ** 2) & (rms <= MAX_RESIDUAL * floor)
    chosen = tuple(np.where(use, new, old) for new, old in zip(shaded, flat, strict=True))
    return chosen, np.where(use[:, None], shade, none)


def _fit_textured(vals: np.ndarray, dx: np.ndarray, dy: np.ndarray, frame: np.ndarray,
                  wgt: np.ndarray, state: tuple[np.ndarray, ...], shade: np.ndarray,
                  half: float, alive: np.ndarray) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """The fit again, weighted by the texture's block-diagonal covariance
    (:mod:`vision.edge_texture`), on the ``alive`` points whose residual shows a texture worth
    weighting; the others, and any whose blocks do not factorise, keep ``state`` and
    ``shade``."""
    res, arc = _residuals(vals, dx, dy, state, frame, shade)
    b, k = state[4][:, None], state[5][:, None]
    gain = _gain(shade, frame)
    step = np.clip(((vals - res) / gain - b) / np.where(np.abs(k) > 1e-9, k, 1e-9), 0.0, 1.0)
    grey_in = gain * (b + k) * step
    grey_out = gain * b * (1.0 - step)
    white, texture, weighted = texture_rows(dx, dy, wgt, res, grey_in, grey_out)
    out = tuple(a.copy() for a in state)
    out_shade = shade.copy()
    shaded = np.any(shade != 0.0, axis=1)
    for kind in (False, True):
        rows = np.flatnonzero(alive & weighted & (shaded == kind))
        for start in range(0, len(rows), TEXTURE_CHUNK):
            sel = rows[start:start + TEXTURE_CHUNK]
            whitening = band_whitening(dx[sel], dy[sel], wgt[sel], arc[sel], grey_in[sel],
                                       grey_out[sel], white[sel], texture[sel], half)
            if whitening is None:
                continue
            fitted, slopes = _gauss_newton(vals[sel], dx[sel], dy[sel], wgt[sel],
                                           tuple(a[sel] for a in state),
                                           frame[:, sel] if kind else None, whitening,
                                           shade[sel] if kind else None)
            for a, new in zip(out, fitted, strict=True):
                a[sel] = new
            out_shade[sel] = slopes
    return out, out_shade


def _residuals(vals: np.ndarray, dx: np.ndarray, dy: np.ndarray,
               state: tuple[np.ndarray, ...], frame: np.ndarray | None = None,
               shade: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (n, m) of the fitted step (under the gain slopes ``shade`` over ``frame``
    when given) and the pixels' arc lengths."""
    ell, phi, curv, s, b, k = state
    d, arc, *_ = _arc_geometry(dx, dy, ell, phi, curv)
    sv = s[:, None]
    z = (d - 0.5 * curv[:, None] * sv * sv) / sv
    if frame is None or shade is None:
        return vals - (b[:, None] + k[:, None] * _cdf(z)), arc
    return vals - _gain(shade, frame) * (b[:, None] + k[:, None] * _cdf(z)), arc


def _select(dx: np.ndarray, dy: np.ndarray, valid: np.ndarray, state: tuple[np.ndarray, ...],
            lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Support mask (n, m): pixels within HALF_WIDTH of the arc, arc length in [lo, hi]."""
    d, arc, *_ = _arc_geometry(dx, dy, state[0], state[1], state[2])
    return valid & (np.abs(d) <= HALF_WIDTH) & (arc >= lo[:, None]) & (arc <= hi[:, None])


def _compact(keep: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """The kept columns of each (n, m) array first, cut to the largest count; and the mask."""
    width = max(int(keep.sum(axis=1).max()), 1)
    order = np.argsort(~keep, axis=1, kind="stable")[:, :width]
    return (np.take_along_axis(keep, order, axis=1),
            *(np.take_along_axis(a, order, axis=1) for a in arrays))


def _trim(res: np.ndarray, arc: np.ndarray, wgt: np.ndarray, half: float, k: np.ndarray,
          noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Arc interval [lo, hi] (n,) round 0 over which every 1 px bin fits the step."""
    n_bins = int(2 * half) + 1
    idx = np.clip(np.floor(arc + half + 0.5).astype(np.int64), 0, n_bins - 1)
    flat = (np.arange(len(res))[:, None] * n_bins + idx).ravel()
    size = len(res) * n_bins
    sq = np.bincount(flat, (res * res * wgt).ravel(), size).reshape(len(res), n_bins)
    cnt = np.bincount(flat, wgt.ravel(), size).reshape(len(res), n_bins)
    limit = (BIN_RESIDUAL * max(noise, 0.5)) ** 2 + (BIN_STEP * k[:, None]) ** 2
    bad = (cnt > 0) & (sq > limit * cnt)
    centre = n_bins // 2
    pos = np.arange(n_bins)
    big = n_bins + 1
    right = np.where(bad & (pos >= centre), pos, big).min(axis=1)
    left = np.where(bad & (pos <= centre), pos, -1).max(axis=1)
    # the bins just before a bad one hold the blurred end of the edge: back off from it
    hi = np.minimum(right - centre - 0.5 - BACKOFF, half)
    lo = np.maximum(left - centre + 0.5 + BACKOFF, -half)
    return lo, hi


def point_sd(noise: float, blur: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Standard deviation (px) of the single-point fit's offset, ``1.45 s noise / k``: its
    Cramer-Rao bound (six unknowns, the pixels within 4 px) to within 5 % for blur ``s``
    0.7-1.2 px; ``noise`` grey levels rms (at least the 8-bit floor), ``step`` grey levels."""
    return 1.45 * max(noise, QUANTISATION) * np.maximum(blur, 0.5) / np.maximum(np.abs(step),
                                                                                1e-9)


def contour_fit(grey: np.ndarray, seed: EdgeFit, noise: float,
                stages: tuple[float, ...] = STAGES) -> EdgeFit:
    """Edge states refined on a band along each point's contour; see the module doc.

    ``seed`` is the single-point fit (:func:`vision.edge_fit.fit_edge_states`); points whose
    seed fit failed, or whose every stage fails, keep the seed's point and parameters.
    ``noise`` is the image noise sigma (grey levels). ``ok`` is the seed's; ``rms`` is the
    residual of the last accepted stage (the seed's where none was).
    """
    out = {name: getattr(seed, name).copy() for name in ("points", "phi", "curv", "s", "b", "k",
                                                         "rms")}
    todo = np.flatnonzero(seed.ok)
    for start in range(0, len(todo), CHUNK):
        sel = todo[start:start + CHUNK]
        for name, value in _contour_block(grey, seed, sel, noise, stages).items():
            out[name][sel] = value
    return EdgeFit(ok=seed.ok.copy(), **out)


def _contour_block(grey: np.ndarray, seed: EdgeFit, sel: np.ndarray, noise: float,
                   stages: tuple[float, ...]) -> dict[str, np.ndarray]:
    p = seed.points[sel]
    n = len(sel)
    state: tuple[np.ndarray, ...] = (np.zeros(n), seed.phi[sel].copy(), seed.curv[sel].copy(),
                                     seed.s[sel].copy(), seed.b[sel].copy(), seed.k[sel].copy())
    best = p.copy()
    best_rms = seed.rms[sel].copy()
    alive = np.ones(n, bool)
    h, w = grey.shape
    limit_rms = MAX_RESIDUAL * max(noise, 0.5)
    for half in stages:
        box = _box(int(np.ceil(half + HALF_WIDTH)))
        base = np.floor(p + 0.5).astype(np.int64)
        qx = base[:, 0:1] + box[None, :, 0]
        qy = base[:, 1:2] + box[None, :, 1]
        valid = (qx >= EDGE_GAP) & (qx < w - EDGE_GAP) & (qy >= EDGE_GAP) & (qy < h - EDGE_GAP)
        vals = grey[np.clip(qy, 0, h - 1), np.clip(qx, 0, w - 1)]
        dx, dy = qx - p[:, 0:1], qy - p[:, 1:2]
        lo, hi = np.full(n, -half), np.full(n, half)
        keep, vals_c, dx_c, dy_c = _compact(_select(dx, dy, valid, state, lo, hi), vals, dx, dy)
        wgt = keep.astype(np.float64)
        fitted = _fit_block(vals_c, dx_c, dy_c, wgt, state)
        res, arc = _residuals(vals_c, dx_c, dy_c, fitted)
        # the band is cut on the evenly lit fit: a shaded one would take in a little of a
        # neighbouring edge, and not cut the band before it
        lo, hi = _trim(res, arc, wgt, half, fitted[5], noise)
        frame = _frame(dx_c, dy_c, fitted[1])
        wgt = _select(dx_c, dy_c, keep, fitted, lo, hi).astype(np.float64)
        fitted, shade = _fit(vals_c, dx_c, dy_c, frame, wgt, fitted, noise)
        if half == stages[-1]:
            fitted, shade = _fit_textured(vals_c, dx_c, dy_c, frame, wgt, fitted, shade, half,
                                          alive)
        res, _ = _residuals(vals_c, dx_c, dy_c, fitted, frame, shade)
        count = wgt.sum(axis=1)
        rms = np.sqrt((res * res * wgt).sum(axis=1) / np.maximum(count, 1.0))
        ell, phi, curv, s, _b, k = fitted
        shift = np.minimum(1.0, MAX_SHIFT + SHIFT_SIGMAS * point_sd(noise, s, k))
        ok = alive & (count >= MIN_PIXELS) & (np.abs(ell) <= shift) & (k > 0)
        ok &= (s > 0.3) & (s < 4.0) & (np.abs(curv) < 0.5) & np.isfinite(ell)
        ok &= rms <= limit_rms + 0.02 * np.abs(k)
        nvec = np.stack([np.cos(phi), np.sin(phi)], axis=1)
        best = np.where(ok[:, None], p + ell[:, None] * nvec, best)
        best_rms = np.where(ok, rms, best_rms)
        state = tuple(np.where(ok, new, old) for new, old in zip(fitted, state, strict=True))
        alive = ok
    _ell, phi, curv, s, b, k = state
    return {"points": best, "phi": phi, "curv": curv, "s": s, "b": b, "k": k, "rms": best_rms}
