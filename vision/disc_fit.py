"""Blur-aware photometric fit of a disc: centre, radius, blur, light ramp.

Model: ``I(p) = b0 + bx (x - x0) + by (y - y0) + k Phi((r - |p - c| - s^2 / (2 r)) / s)``
(``k`` > 0 bright disc; ``s`` the blur of PSF and pixel together; ``s^2 / (2 r)`` the shift
of a blurred circle's mid-level contour towards its centre), on every pixel of the annulus
``| |p - c| - r | < 3 s + 2``, by Gauss-Newton with Huber weights (2.5 robust sigmas). It
uses the whole annulus at once, so at noise sigma 5 the centre is a few thousandths of a pixel
from the bound of that many pixels, where a ray-by-ray boundary estimate is noisier.
"""

from __future__ import annotations

import numpy as np

from vision.cross_fit import _cdf, _phi


def fit_disc(grey: np.ndarray, centre: tuple[float, float], radius: float,
             iterations: int = 12) -> tuple[float, float, float] | None:
    """Refined (x, y, r) px from a start within ~1 px, or None if the fit fails."""
    h, w = grey.shape
    cx, cy, r = float(centre[0]), float(centre[1]), float(radius)
    reach = r + 8.0
    x0, x1 = int(max(np.floor(cx - reach), 0)), int(min(np.ceil(cx + reach) + 1, w))
    y0, y1 = int(max(np.floor(cy - reach), 0)), int(min(np.ceil(cy + reach) + 1, h))
    ys, xs = np.mgrid[y0:y1, x0:x1]
    px, py = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
    vals = grey[y0:y1, x0:x1].ravel().astype(np.float64)
    rho = np.hypot(px - cx, py - cy)
    inner, outer = vals[rho < r - 3], vals[(rho > r + 3) & (rho < r + 7)]
    if len(inner) < 5 or len(outer) < 5:
        return None
    b0 = float(np.median(outer))
    k = float(np.median(inner)) - b0
    bx = by = 0.0
    s = 1.0
    mx, my = cx, cy
    for _ in range(iterations):
        dx, dy = px - cx, py - cy
        rho = np.maximum(np.hypot(dx, dy), 1e-9)
        sel = np.abs(rho - r) < 3 * s + 2
        if sel.sum() < 30:
            return None
        d, ux, uy = rho[sel], dx[sel] / rho[sel], dy[sel] / rho[sel]
        z = (r - d - s * s / (2 * r)) / s
        f, g = _cdf(z), _phi(z)
        res = vals[sel] - (b0 + bx * (px[sel] - mx) + by * (py[sel] - my) + k * f)
        sigma = max(1.4826 * float(np.median(np.abs(res - np.median(res)))), 1e-3)
        wgt = np.minimum(1.0, 2.5 * sigma / np.maximum(np.abs(res), 1e-12))
        kg = k * g / s
        jac = np.column_stack([
            kg * ux, kg * uy,                     # d/dcx, d/dcy (d rho / dc = -u)
            kg * (1 + s * s / (2 * r * r)),       # d/dr
            -kg * (z + s / r),                    # d/ds
            np.ones_like(d), px[sel] - mx, py[sel] - my, f,
        ])
        jw = jac * wgt[:, None]
        a = jw.T @ jac
        try:
            step = np.linalg.solve(a + 1e-9 * np.diag(np.diag(a) + 1e-12), jw.T @ res)
        except np.linalg.LinAlgError:
            return None
        step[:3] = np.clip(step[:3], -0.5, 0.5)
        cx, cy, r = cx + step[0], cy + step[1], r + step[2]
        s = float(np.clip(s + step[3], 0.3, 5.0))
        b0, bx, by, k = b0 + step[4], bx + step[5], by + step[6], k + step[7]
        if np.all(np.abs(step[:3]) < 1e-6):
            break
    if not (np.isfinite(cx) and np.isfinite(cy) and r > 1.0):
        return None
    if np.hypot(cx - centre[0], cy - centre[1]) > 1.5 or abs(r - radius) > 1.5 or k <= 0:
        return None
    return float(cx), float(cy), float(r)
