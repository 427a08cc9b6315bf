"""Calibration fitting math: pixel -> stage mappings and circles (numpy; OpenCV resamples a
frame on the ideal pixel grid).

Pixel convention as everywhere in :mod:`vision`: pixel (0, 0)'s centre is (0.0, 0.0), x right,
y down. Stage coordinates are mm in whatever frame the caller measured the targets in (for the
station: the frame of the axis readings).

Pixel -> stage model (:class:`PixelToStage`), with ``c`` the distortion centre (px) and ``n`` a
fixed normalisation radius (px, so k1 and k2 are dimensionless)::

    d  = (uv - c) / n
    d' = d * (1 + k1 |d|^2 + k2 |d|^4)          # radial distortion, observed -> ideal
    xy = A @ (n d') + t                          # A: 2x2 mm/px, t: stage position of pixel c

``A`` holds rotation, scale per axis and shear; it is read out as ``A = R(rotation) @ U`` with
``U = [[scale_x, h], [0, scale_y]]`` (QR decomposition): ``rotation`` is the stage angle (deg,
CCW) of the image x axis, ``scale_y`` is negative when the image is mirrored (image y along
stage -y, as for a down-looking camera), and ``shear_deg`` is how far the image y axis is off
perpendicular to the image x axis in the stage frame.

Every transform has ``apply``, ``inverse`` and the ``residuals`` of its fit (stage - model, mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from vision.errors import VisionInputError


class PointSetError(VisionInputError):
    """Point arrays that cannot be fitted: wrong shape, non-finite, too few or degenerate."""


class FitDidNotConvergeError(VisionInputError):
    """An iterative fit found no finite solution (the points do not fit the model at all)."""


def _points(value: Any, name: str, min_count: int = 1) -> np.ndarray:
    """``value`` as a float64 (N, 2) array of finite values, N >= min_count."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PointSetError(f"{name} must be an (N, 2) array of numbers") from exc
    if arr.ndim == 1 and arr.shape[0] == 2:
        arr = arr.reshape(1, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise PointSetError(f"{name} must have shape (N, 2), got {arr.shape}")
    if arr.shape[0] < min_count:
        raise PointSetError(f"{name} needs at least {min_count} points, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise PointSetError(f"{name} contains NaN or infinite values")
    return arr


def _rot(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class PixelToStage:
    """Pixel (px) -> stage (mm) mapping with radial distortion; see the module docstring.

    ``matrix`` (2, 2) mm/px, ``offset`` (2,) mm, ``centre`` (2,) px, ``norm_px`` px, ``k1``,
    ``k2`` dimensionless; ``residuals`` (N, 2) mm are the fit residuals (stage - model) of the
    points it was fitted on (empty for a transform built by hand).
    """

    matrix: np.ndarray
    offset: np.ndarray
    centre: np.ndarray
    norm_px: float = 400.0
    k1: float = 0.0
    k2: float = 0.0
    residuals: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def __post_init__(self) -> None:
        m = np.asarray(self.matrix, dtype=np.float64).reshape(2, 2)
        if not np.all(np.isfinite(m)) or abs(np.linalg.det(m)) < 1e-30:
            raise PointSetError(f"matrix must be a finite invertible 2x2, got {m.tolist()}")
        object.__setattr__(self, "matrix", m)
        object.__setattr__(self, "offset", np.asarray(self.offset, dtype=np.float64).reshape(2))
        object.__setattr__(self, "centre", np.asarray(self.centre, dtype=np.float64).reshape(2))
        object.__setattr__(
            self, "residuals", np.asarray(self.residuals, dtype=np.float64).reshape(-1, 2)
        )
        if not (self.norm_px > 0 and math.isfinite(self.norm_px)):
            raise PointSetError(f"norm_px must be > 0, got {self.norm_px}")

    # --- mapping -----------------------------------------------------------------------------
    def undistort(self, uv: Any) -> np.ndarray:
        """Ideal (distortion-free) pixel coordinates (N, 2) of observed pixels ``uv``."""
        p = _points(uv, "uv")
        d = (p - self.centre) / self.norm_px
        r2 = np.sum(d * d, axis=1, keepdims=True)
        return self.centre + self.norm_px * d * (1.0 + self.k1 * r2 + self.k2 * r2 * r2)

    def distort(self, uv_ideal: Any, iterations: int = 20) -> np.ndarray:
        """Observed pixels (N, 2) whose ideal coordinates are ``uv_ideal`` (Newton iteration)."""
        q = (_points(uv_ideal, "uv_ideal") - self.centre) / self.norm_px
        rq = np.linalg.norm(q, axis=1)
        r = rq.copy()
        # solve r (1 + k1 r^2 + k2 r^4) = rq for r >= 0, per point
        for _ in range(iterations):
            f = r * (1.0 + self.k1 * r**2 + self.k2 * r**4) - rq
            df = 1.0 + 3.0 * self.k1 * r**2 + 5.0 * self.k2 * r**4
            step = f / np.where(np.abs(df) < 1e-12, 1e-12, df)
            r = r - step
            if np.max(np.abs(step)) < 1e-15:
                break
        scale = np.where(rq > 0, r / np.where(rq > 0, rq, 1.0), 1.0)
        return self.centre + self.norm_px * q * scale[:, None]

    def straightened(self, image: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
        """The ``box`` (x0, y0, width, height, px) of a grey ``image`` resampled on the ideal,
        distortion-free pixel grid: pixel (j, i) of the result shows ideal pixel (x0 + i,
        y0 + j). Lanczos (8 x 8) resampling, of the image's dtype (rounded for uint8): bicubic
        moved sharp edges by up to 0.03 px. A straight edge is straight in the result, so a
        locator that fits straight lines is not biased by the lens; :meth:`distort` takes what
        it finds back to the observed image."""
        x0, y0, w, h = (int(v) for v in box)
        if w <= 0 or h <= 0:
            raise PointSetError(f"box width and height must be > 0, got {w} x {h}")
        grey = np.asarray(image)
        if grey.ndim != 2:
            raise PointSetError(f"image must be 2-D grey, got shape {grey.shape}")
        ys, xs = np.mgrid[y0:y0 + h, x0:x0 + w].astype(np.float64)
        source = self.distort(np.column_stack([xs.ravel(), ys.ravel()]), iterations=8)
        source = source.reshape(h, w, 2).astype(np.float32)
        out = cv2.remap(grey.astype(np.float32), source[..., 0], source[..., 1],
                        cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REPLICATE)
        if grey.dtype == np.uint8:
            return np.clip(np.rint(out), 0, 255).astype(np.uint8)
        return out.astype(grey.dtype) if np.issubdtype(grey.dtype, np.floating) else out

    def apply(self, uv: Any) -> np.ndarray:
        """Stage positions (N, 2) mm of pixels ``uv`` (N, 2) or (2,)."""
        ideal = self.undistort(uv)
        return (ideal - self.centre) @ self.matrix.T + self.offset

    def inverse(self, xy: Any) -> np.ndarray:
        """Pixels (N, 2) imaging stage positions ``xy`` (N, 2) or (2,) mm."""
        p = _points(xy, "xy")
        ideal = (p - self.offset) @ np.linalg.inv(self.matrix).T + self.centre
        return self.distort(ideal)

    def jacobian(self, uv: Any) -> np.ndarray:
        """Local derivative d(xy)/d(uv) (2, 2) mm/px at one pixel (numerical, distortion incl.)."""
        p = _points(uv, "uv", 1)[0]
        h = 0.5
        cols = []
        for e in (np.array([h, 0.0]), np.array([0.0, h])):
            cols.append((self.apply(p + e)[0] - self.apply(p - e)[0]) / (2 * h))
        return np.stack(cols, axis=1)

    # --- readouts ----------------------------------------------------------------------------
    @property
    def rotation_deg(self) -> float:
        """Stage angle (deg, CCW) of the image x axis."""
        return math.degrees(math.atan2(self.matrix[1, 0], self.matrix[0, 0]))

    def _upper(self) -> np.ndarray:
        return _rot(-math.radians(self.rotation_deg)) @ self.matrix

    @property
    def scale_x(self) -> float:
        """Pixel size along the image x axis, mm/px (> 0)."""
        return float(self._upper()[0, 0])

    @property
    def scale_y(self) -> float:
        """Pixel size along the image y axis, mm/px; negative if the image is mirrored."""
        return float(self._upper()[1, 1])

    @property
    def shear_deg(self) -> float:
        """Deviation (deg) of the image y axis from perpendicular to the image x axis."""
        u = self._upper()
        return math.degrees(math.atan2(u[0, 1], abs(u[1, 1]))) * (1.0 if u[1, 1] > 0 else -1.0)

    @property
    def rms_mm(self) -> float:
        """RMS of the fit residual vector lengths, mm (0 if there are none)."""
        if self.residuals.shape[0] == 0:
            return 0.0
        return float(np.sqrt(np.mean(np.sum(self.residuals**2, axis=1))))

    @property
    def max_mm(self) -> float:
        """Largest fit residual vector length, mm (0 if there are none)."""
        if self.residuals.shape[0] == 0:
            return 0.0
        return float(np.max(np.linalg.norm(self.residuals, axis=1)))

    def with_offset(self, offset: Any) -> PixelToStage:
        """The same mapping with its offset (stage position of the centre pixel) replaced."""
        return PixelToStage(
            self.matrix, np.asarray(offset, dtype=np.float64), self.centre, self.norm_px,
            self.k1, self.k2, self.residuals,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; readouts (rotation, scales, shear, residual rms) are informational."""
        return {
            "matrix_mm_per_px": self.matrix.tolist(),
            "offset_mm": self.offset.tolist(),
            "centre_px": self.centre.tolist(),
            "norm_px": float(self.norm_px),
            "k1": float(self.k1),
            "k2": float(self.k2),
            "residuals_mm": self.residuals.tolist(),
            "rotation_deg": self.rotation_deg,
            "scale_x_um": self.scale_x * 1000.0,
            "scale_y_um": self.scale_y * 1000.0,
            "shear_deg": self.shear_deg,
            "rms_um": self.rms_mm * 1000.0,
            "max_um": self.max_mm * 1000.0,
        }

    @classmethod
    def from_dict(cls, d: Any) -> PixelToStage:
        """Inverse of :meth:`to_dict`; raises :class:`PointSetError` naming a bad key."""
        if not isinstance(d, dict):
            raise PointSetError(f"PixelToStage dict expected, got {type(d).__name__}")
        try:
            matrix = np.asarray(d["matrix_mm_per_px"], dtype=np.float64)
            offset = np.asarray(d["offset_mm"], dtype=np.float64)
            centre = np.asarray(d["centre_px"], dtype=np.float64)
            norm_px, k1, k2 = float(d["norm_px"]), float(d["k1"]), float(d["k2"])
            residuals = np.asarray(d.get("residuals_mm", []), dtype=np.float64).reshape(-1, 2)
        except KeyError as exc:
            raise PointSetError(f"PixelToStage dict lacks key {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise PointSetError(f"PixelToStage dict has a bad value: {exc}") from exc
        for name, arr, shape in (
            ("matrix_mm_per_px", matrix, (2, 2)), ("offset_mm", offset, (2,)),
            ("centre_px", centre, (2,)),
        ):
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise PointSetError(f"PixelToStage {name} must be finite with shape {shape}")
        if not all(math.isfinite(v) for v in (norm_px, k1, k2)):
            raise PointSetError("PixelToStage norm_px, k1, k2 must be finite")
        return cls(matrix, offset, centre, norm_px, k1, k2, residuals)

    @classmethod
    def from_parameters(
        cls,
        rotation_deg: float,
        scale_x: float,
        scale_y: float,
        offset: Any,
        centre: Any,
        shear_deg: float = 0.0,
        k1: float = 0.0,
        k2: float = 0.0,
        norm_px: float = 400.0,
    ) -> PixelToStage:
        """Build from readouts (scales mm/px, ``scale_y`` < 0 for a mirrored image)."""
        h = math.tan(math.radians(shear_deg)) * abs(scale_y) * (1.0 if scale_y > 0 else -1.0)
        upper = np.array([[scale_x, h], [0.0, scale_y]])
        return cls(_rot(math.radians(rotation_deg)) @ upper, offset, centre, norm_px, k1, k2)


def _design_affine(uv: np.ndarray) -> np.ndarray:
    return np.column_stack([uv, np.ones(len(uv))])


def fit_pixel_to_stage(
    uv: Any,
    xy: Any,
    centre: Any = None,
    norm_px: float | None = None,
    distortion: bool = True,
    max_iterations: int = 50,
    radial_terms: int = 2,
) -> PixelToStage:
    """Least-squares fit of a :class:`PixelToStage` to matched pixels ``uv`` and stage ``xy``.

    ``uv`` (N, 2) px and ``xy`` (N, 2) mm. ``centre`` is the distortion centre (px): given, or
    ``None`` to fit it too (needs clear distortion to be well determined; pass the image centre
    when in doubt). ``norm_px`` defaults to the largest distance of a point from the centre.
    ``distortion=False`` fits the affine part only; ``radial_terms`` (1 or 2) fits k1 only or
    k1 and k2 (k2 is poorly determined by few points and grows errors outside them). Needs
    >= 3 non-collinear points for the affine part, more with distortion or a fitted centre.
    Gauss-Newton with Levenberg damping, started from the affine fit.
    """
    p_uv = _points(uv, "uv", 3)
    p_xy = _points(xy, "xy", 3)
    if p_uv.shape != p_xy.shape:
        raise PointSetError(f"uv and xy must match, got {p_uv.shape} and {p_xy.shape}")
    spread = p_uv - p_uv.mean(axis=0)
    sv = np.linalg.svd(spread, compute_uv=False)
    if sv[-1] < 1e-6 * max(sv[0], 1e-12) or sv[0] == 0:
        raise PointSetError("uv points are collinear or coincident: the mapping is undetermined")
    if radial_terms not in (1, 2):
        raise PointSetError(f"radial_terms must be 1 or 2, got {radial_terms!r}")
    fit_centre = centre is None and distortion
    n_params = 6 + (radial_terms if distortion else 0) + (2 if fit_centre else 0)
    if 2 * len(p_uv) < n_params + 1:
        raise PointSetError(
            f"{len(p_uv)} points are too few to fit {n_params} parameters (need "
            f"{n_params // 2 + 1})"
        )
    c0 = p_uv.mean(axis=0) if centre is None else np.asarray(centre, dtype=np.float64).reshape(2)
    if not np.all(np.isfinite(c0)):
        raise PointSetError(f"centre must be finite (x, y), got {centre!r}")
    if norm_px is None:
        norm = float(np.max(np.linalg.norm(p_uv - c0, axis=1)))
        norm = norm if norm > 0 else 1.0
    else:
        norm = float(norm_px)
        if not (norm > 0 and math.isfinite(norm)):
            raise PointSetError(f"norm_px must be > 0, got {norm_px!r}")

    # affine start: xy = A (uv - c0) + t
    sol, *_ = np.linalg.lstsq(_design_affine(p_uv - c0), p_xy, rcond=None)
    matrix, offset = sol[:2].T.copy(), sol[2].copy()
    if not distortion:
        model = PixelToStage(matrix, offset, c0, norm, 0.0, 0.0)
        return PixelToStage(matrix, offset, c0, norm, 0.0, 0.0, p_xy - model.apply(p_uv))

    # parameters: A (4), t (2), k1[, k2], [cx, cy]; scaled so steps are comparable
    nk = radial_terms
    xy0 = p_xy.mean(axis=0)
    params = np.concatenate(
        [matrix.ravel(), offset - xy0, np.zeros(nk), c0 if fit_centre else []]
    )

    def unpack(q: np.ndarray) -> PixelToStage:
        c = q[6 + nk:8 + nk] if fit_centre else c0
        k2 = q[7] if nk == 2 else 0.0
        return PixelToStage(q[:4].reshape(2, 2), q[4:6] + xy0, c, norm, q[6], k2)

    def residual(q: np.ndarray) -> np.ndarray:
        return (p_xy - unpack(q).apply(p_uv)).ravel()

    scale = np.concatenate([
        np.full(4, max(float(np.max(np.abs(matrix))), 1e-12)), np.full(2, 1.0),
        np.full(nk, 1e-3), np.full(2, 1.0) if fit_centre else [],
    ])
    lam = 1e-3
    done = False
    r = residual(params)
    cost = float(r @ r)
    for _ in range(max_iterations):
        jac = np.empty((r.size, params.size))
        for j in range(params.size):
            step = np.zeros_like(params)
            step[j] = scale[j] * 1e-4
            jac[:, j] = -(residual(params + step) - residual(params - step)) / (2 * step[j])
        js = jac * scale
        jtj = js.T @ js
        g = js.T @ r
        improved = False
        for _ in range(20):
            delta = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-30), g) * scale
            trial = params + delta
            if not np.all(np.isfinite(trial)):
                lam *= 10.0
                continue
            r_trial = residual(trial)
            c_trial = float(r_trial @ r_trial)
            if c_trial <= cost:
                improved = True
                params, r, lam = trial, r_trial, max(lam / 10.0, 1e-12)
                done = cost - c_trial <= 1e-14 * max(cost, 1e-30) or c_trial == 0.0
                cost = c_trial
                break
            lam *= 10.0
        if not improved or done:
            break
    if not math.isfinite(cost):
        raise FitDidNotConvergeError("pixel -> stage fit did not converge")
    model = unpack(params)
    return PixelToStage(
        model.matrix, model.offset, model.centre, norm, model.k1, model.k2,
        p_xy - model.apply(p_uv),
    )


def fit_circle(points: Any) -> tuple[float, float, float, np.ndarray]:
    """Circle through ``points`` (N, 2), N >= 3: ``(cx, cy, r, residuals)``.

    Algebraic (Kasa) start, refined by Gauss-Newton on the geometric distances; ``residuals``
    (N,) are the signed radial distances |p - c| - r, in the units of the points.
    """
    p = _points(points, "points", 3)
    mean = p.mean(axis=0)
    q = p - mean
    spread = np.linalg.svd(q, compute_uv=False)
    if spread[-1] < 1e-9 * max(spread[0], 1e-300) or spread[0] == 0:
        raise PointSetError("circle points are collinear or coincident")
    # Kasa: x^2 + y^2 + D x + E y + F = 0
    a = np.column_stack([q, np.ones(len(q))])
    b = -np.sum(q * q, axis=1)
    (d, e, f), *_ = np.linalg.lstsq(a, b, rcond=None)
    centre = np.array([-d / 2.0, -e / 2.0])
    radius = math.sqrt(max(float(centre @ centre - f), 0.0))
    for _ in range(50):
        diff = q - centre
        dist = np.linalg.norm(diff, axis=1)
        dist = np.where(dist < 1e-300, 1e-300, dist)
        res = dist - radius
        jac = np.column_stack([-diff / dist[:, None], -np.ones(len(q))])
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        centre = centre + step[:2]
        radius = radius + float(step[2])
        if np.max(np.abs(step)) < 1e-13 * max(radius, 1e-300):
            break
    if not (np.all(np.isfinite(centre)) and math.isfinite(radius)):
        raise FitDidNotConvergeError("circle fit did not converge")
    residuals = np.linalg.norm(q - centre, axis=1) - abs(radius)
    cx, cy = (centre + mean).tolist()
    return float(cx), float(cy), abs(radius), residuals


@dataclass(frozen=True)
class Rigid:
    """Rotation + translation (optionally with one uniform scale): ``xy = s R p + t``.

    ``angle_deg`` CCW, ``scale`` (1.0 for a rigid fit), ``offset`` (2,); ``residuals`` (N, 2).
    """

    angle_deg: float
    offset: np.ndarray
    scale: float = 1.0
    residuals: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def apply(self, points: Any) -> np.ndarray:
        """Map points (N, 2)."""
        p = _points(points, "points")
        return self.scale * p @ _rot(math.radians(self.angle_deg)).T + np.asarray(self.offset)

    def inverse(self, points: Any) -> np.ndarray:
        """Inverse map of points (N, 2)."""
        p = _points(points, "points") - np.asarray(self.offset)
        return (p @ _rot(math.radians(self.angle_deg))) / self.scale


def fit_rigid(src: Any, dst: Any, with_scale: bool = False) -> Rigid:
    """Least-squares rotation + translation (+ uniform scale) from ``src`` to ``dst`` (Umeyama)."""
    a = _points(src, "src", 2)
    b = _points(dst, "dst", 2)
    if a.shape != b.shape:
        raise PointSetError(f"src and dst must match, got {a.shape} and {b.shape}")
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    qa, qb = a - ma, b - mb
    var_a = float(np.sum(qa * qa))
    if var_a == 0:
        raise PointSetError("src points are coincident")
    cross = np.sum(qa[:, 0] * qb[:, 1] - qa[:, 1] * qb[:, 0])
    dot = np.sum(qa * qb)
    angle = math.atan2(cross, dot)
    s = math.hypot(cross, dot) / var_a if with_scale else 1.0
    t = mb - s * _rot(angle) @ ma
    model = Rigid(math.degrees(angle), t, s)
    return Rigid(model.angle_deg, t, s, b - model.apply(a))
