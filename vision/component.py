"""Offset and deflection of a component against its reference (standard) image (paper §6).

Two methods. The default, ``method="register"``, registers the whole image against the
reference (:mod:`vision.component_register`): it works for the whole component library of
``benchmarks/corpus`` (QFP 3-12 px leads, SOIC, QFN, BGA, bare dies; either polarity). The
paper's edge pipeline (``"zernike7"``, ``"ghosal5"``, ``"pixel"``) is kept for comparison; it
needs a component brighter than its background with straight outline edges well over 8 px
long (it fails on fine-pitch leads, see the corpus benchmark). The edge pipeline, the same for
``image`` and ``reference``:

1. preprocess (grey closing, Otsu, 2x2 opening) to find the component's regions; none with
   enough area and contrast -> :class:`NoComponentError`;
2. pixel edge points in a band around the region outlines (:mod:`vision.zernike_candidates`);
3. drop points near Harris corners (:func:`vision.harris.harris_corners`) and points the
   intersection test (:mod:`vision.zernike_corners`) flags, whose windows see two edges;
4. sub-pixel refinement, ``method`` = ``"zernike7"`` (improved, default), ``"ghosal5"`` or
   ``"pixel"`` (none, the paper's pixel-level Harris column).

The reference's points are classified into edge lines (four normal directions, 90 degrees
apart, then clusters of equal offset) and each line fitted by least squares. The image's points
are matched to those lines and the rigid motion (angle, dx, dy) found by Gauss-Newton on the
point-to-line distances, re-matching at each step. This is the least-squares form of the
paper's "fit the lines, average their angles" (deflection) and "register against the standard
image" (offset), using every sub-pixel edge point rather than only corners.

Pose convention: ``image`` shows the reference component rotated by ``angle`` degrees
(counter-clockwise on screen) about its centre C and then moved by (dx, dy) px:
``p_image = R(angle) (p_reference - C) + C + (dx, dy)``. C is the centre of the reference
outline: the midpoint between the outermost fitted lines in each of the two edge directions
(for a symmetric component, its centroid and its centre of symmetry). So (dx, dy) is the
displacement of the component's centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from vision import component_register
from vision.component_register import NoComponentError
from vision.errors import VisionInputError
from vision.harris import harris_corners
from vision.leads import label_regions
from vision.lines import fit_line
from vision.preprocess import ImageSizeMismatchError, as_grey, preprocess
from vision.zernike import estimate_edges
from vision.zernike_candidates import edge_pixels, gradient, noise_sigma
from vision.zernike_corners import T_CORNER, intersection_measures

EdgeMethod = Literal["zernike7", "ghosal5", "pixel"]
PoseMethod = Literal["register", "zernike7", "ghosal5", "pixel"]
METHODS: tuple[str, ...] = ("register", "zernike7", "ghosal5", "pixel")
MIN_AREA = 20  # px: smaller foreground regions are noise
CORNER_RADIUS = 6.0  # px: edge points this close to a Harris corner are not used
CLASS_TOLERANCE = np.deg2rad(20.0)
CLUSTER_GAP = 0.8  # px between offsets of distinct parallel lines
MIN_LINE_POINTS = 6


@dataclass(frozen=True)
class ComponentPose:
    """Component pose in ``image`` relative to ``reference``: offset (dx, dy) px, angle deg.

    ``angle`` is counter-clockwise on screen, in (-45, 45]; see the module docstring for the
    exact meaning of (dx, dy).
    """

    dx: float
    dy: float
    angle: float


@dataclass(frozen=True)
class Outline:
    """Sub-pixel outline points (N, 2), their normal angles (N,) rad, the foreground centroid."""

    points: np.ndarray
    normals: np.ndarray
    centroid: np.ndarray


@dataclass(frozen=True)
class _LineSet:
    cls: np.ndarray  # (L,) direction class 0..3
    normal: np.ndarray  # (L, 2)
    rho: np.ndarray  # (L,)
    t_lo: np.ndarray  # (L,) extent along the direction (-n_y, n_x)
    t_hi: np.ndarray
    count: np.ndarray


def find_outline(image: np.ndarray, method: EdgeMethod = "zernike7") -> Outline:
    """Sub-pixel outline points of the (brighter than background) component in ``image``."""
    grey = as_grey(image)
    binary = preprocess(grey)
    regions = label_regions(binary, MIN_AREA)
    if not regions or binary.all():
        raise NoComponentError("no component found: no foreground region after thresholding")
    inside = grey[binary > 0].mean()
    outside = grey[binary == 0].mean()
    if inside - outside < max(6.0 * noise_sigma(grey), 5.0):
        raise NoComponentError(
            f"no component found: foreground contrast {inside - outside:.1f} grey levels is at "
            "noise level"
        )
    kernel = np.ones((5, 5), np.uint8)
    band = cv2.dilate(binary, kernel) > cv2.erode(binary, kernel)
    px = edge_pixels(grey, margin=5, relative=0.15, mask=band)
    corners = harris_corners(grey, 0.05, border=4)
    if len(corners) and len(px):
        d2 = ((px[:, None, :] - corners[None, :, :]) ** 2).sum(axis=2).min(axis=1)
        px = px[d2 > CORNER_RADIUS**2]
    if len(px):
        px = px[np.abs(intersection_measures(grey, px).corner) < T_CORNER]
    if len(px) < 2 * MIN_LINE_POINTS:
        raise NoComponentError(f"no component found: only {len(px)} usable edge points")
    if method == "pixel":
        gx, gy = gradient(grey)
        idx = px.astype(np.int64)
        normals = np.arctan2(gy[idx[:, 1], idx[:, 0]], gx[idx[:, 1], idx[:, 0]])
        points = px
    else:
        est = estimate_edges(grey, px, method)
        moved = np.hypot(*(est.points - px).T)
        ok = (est.step > 0) & (moved < 1.5)
        points, normals = est.points[ok], est.normal[ok]
    ys, xs = np.nonzero(binary)
    return Outline(points=points, normals=normals, centroid=np.array([xs.mean(), ys.mean()]))


def _dominant(normals: np.ndarray) -> float:
    """Normal direction (rad) modulo 90 degrees that most outline normals share."""
    return float(np.angle(np.exp(4j * normals).sum()) / 4.0)


def _classes(normals: np.ndarray, theta0: float) -> tuple[np.ndarray, np.ndarray]:
    rel = normals - theta0
    q = np.rint(rel / (np.pi / 2))
    resid = rel - q * np.pi / 2
    return q.astype(np.int64) % 4, np.abs(resid) < CLASS_TOLERANCE


def _reference_lines(outline: Outline) -> tuple[_LineSet, float]:
    theta0 = _dominant(outline.normals)
    cls, ok = _classes(outline.normals, theta0)
    rows: list[tuple[int, np.ndarray, float, float, float, int]] = []
    for q in range(4):
        a = theta0 + q * np.pi / 2
        n = np.array([np.cos(a), np.sin(a)])
        pts = outline.points[ok & (cls == q)]
        if len(pts) < MIN_LINE_POINTS:
            continue
        rho = pts @ n
        order = np.argsort(rho)
        splits = np.flatnonzero(np.diff(rho[order]) > CLUSTER_GAP) + 1
        for group in np.split(order, splits):
            if len(group) < MIN_LINE_POINTS:
                continue
            sel = pts[group]
            line = fit_line(sel)
            keep = np.abs(line.distance(sel)) < 0.3
            if keep.sum() < MIN_LINE_POINTS:
                continue
            line = fit_line(sel[keep])
            normal = line.normal if line.normal @ n > 0 else -line.normal
            t = sel[keep] @ np.array([-normal[1], normal[0]])
            rows.append((q, normal, float(sel[keep].mean(axis=0) @ normal), t.min(), t.max(),
                         int(keep.sum())))
    if len(rows) < 2:
        raise NoComponentError("no component found: fewer than two straight outline edges")
    return (
        _LineSet(
            cls=np.array([r[0] for r in rows]),
            normal=np.array([r[1] for r in rows]),
            rho=np.array([r[2] for r in rows]),
            t_lo=np.array([r[3] for r in rows]),
            t_hi=np.array([r[4] for r in rows]),
            count=np.array([r[5] for r in rows]),
        ),
        theta0,
    )


def _centre(lines: _LineSet, theta0: float) -> np.ndarray:
    """Midpoint between the outermost lines of each direction family (see module doc)."""
    mids = []
    axes = []
    for fam in (0, 1):
        a = theta0 + fam * np.pi / 2
        u = np.array([np.cos(a), np.sin(a)])
        sel = ((lines.cls % 2) == fam) & (lines.count >= 2 * MIN_LINE_POINTS)
        if not sel.any():
            sel = (lines.cls % 2) == fam
        if not sel.any():
            raise NoComponentError("no component found: outline edges in one direction only")
        # offset of each line along u (normals of classes q and q + 2 are opposite)
        off = lines.rho[sel] * np.sign(lines.normal[sel] @ u)
        mids.append(0.5 * (off.min() + off.max()))
        axes.append(u)
    return np.linalg.solve(np.stack(axes), np.array(mids))


def _rot(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, s], [-s, c]])


def _wrap_quarter(a: float) -> float:
    """Angle (rad) wrapped into (-pi/4, pi/4]."""
    a = (a + np.pi / 4) % (np.pi / 2) - np.pi / 4
    return a if a > -np.pi / 4 + 1e-15 else a + np.pi / 2


def _fit_pose(
    lines: _LineSet, theta0: float, centre: np.ndarray, outline: Outline, a: float, d: np.ndarray
) -> tuple[float, np.ndarray]:
    """Gauss-Newton on point-to-line distances, image points mapped into the reference."""
    pts, normals = outline.points, outline.normals
    spread = 0.0  # median |distance| of the matched points at the previous step
    for gate in (3.0, 1.5, 0.8, 0.5, 0.4, 0.4, 0.4, 0.4):
        rt = _rot(a).T
        q = (pts - centre - d) @ rt.T + centre
        cls, ok = _classes(normals + a, theta0)
        dist = q @ lines.normal.T - lines.rho[None, :]  # (N, L)
        t = q @ np.stack([-lines.normal[:, 1], lines.normal[:, 0]], axis=1).T
        valid = (
            (cls[:, None] == lines.cls[None, :])
            & ok[:, None]
            & (t >= lines.t_lo[None, :] - 3.0)
            & (t <= lines.t_hi[None, :] + 3.0)
        )
        cost = np.where(valid, np.abs(dist), np.inf)
        best = np.argmin(cost, axis=1)
        resid = cost[np.arange(len(pts)), best]
        use = resid < max(gate, 3.0 * spread)
        if use.sum() < 3:
            raise NoComponentError("component outline does not match the reference outline")
        n = lines.normal[best[use]]
        r = dist[use, best[use]]
        spread = float(np.median(np.abs(r)))
        rel = pts[use] - centre - d
        drt = np.array([[-np.sin(a), -np.cos(a)], [np.cos(a), -np.sin(a)]])
        j_a = np.einsum("ni,ij,nj->n", n, drt, rel)
        j_d = -(n @ rt)
        jac = np.column_stack([j_a, j_d])
        step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        a += float(step[0])
        d = d + step[1:]
    return a, d


def measure_component(
    image: np.ndarray, reference: np.ndarray, method: PoseMethod = "register"
) -> ComponentPose:
    """Offset (dx, dy) px and deflection (deg) of the component in ``image`` vs ``reference``.

    Both are grey images of the same size showing the same component (e.g. a die or a lead
    package on the nozzle, seen by the up-looking camera), either polarity; see the module
    docstring for the convention. ``method``: ``"register"`` (default; whole-image
    registration, :mod:`vision.component_register`: every lead, ball, pad and the body
    outline count) or the paper's edge pipeline ``"zernike7"`` / ``"ghosal5"`` / ``"pixel"``
    (bright components whose straight outline edges are >= ~8 px long).

    Raises :class:`ImageSizeMismatchError` for different sizes, :class:`NoComponentError`
    when either image shows no component (or not the reference's), and
    :class:`vision.VisionInputError` for an unknown ``method``.
    """
    img = as_grey(image, "image")
    ref = as_grey(reference, "reference")
    if img.shape != ref.shape:
        raise ImageSizeMismatchError(
            f"image {img.shape[1]}x{img.shape[0]} and reference {ref.shape[1]}x{ref.shape[0]} "
            "differ in size"
        )
    if method not in METHODS:
        raise VisionInputError(f"method must be one of {METHODS}, got {method!r}")
    if method == "register":
        angle, d, _ = component_register.register(img, ref)
        return ComponentPose(dx=float(d[0]), dy=float(d[1]), angle=angle)
    edge_method: EdgeMethod = method
    ref_outline = find_outline(ref, edge_method)
    img_outline = find_outline(img, edge_method)
    lines, theta0 = _reference_lines(ref_outline)
    centre = _centre(lines, theta0)
    a0 = -_wrap_quarter(_dominant(img_outline.normals) - theta0)
    d0 = img_outline.centroid - centre - _rot(a0) @ (ref_outline.centroid - centre)
    a, d = _fit_pose(lines, theta0, centre, img_outline, a0, d0)
    return ComponentPose(dx=float(d[0]), dy=float(d[1]), angle=float(np.degrees(a)))
