"""The contour support of refine_edge_points: the band stops where the edge does."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import library as lib
from benchmarks.corpus import scenes as cs
from vision.zernike import UnknownMethodError
from vision.zernike_candidates import edge_pixels


def _segment_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    out = []
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        t = np.clip(((points - a) @ (b - a)) / ((b - a) @ (b - a)), 0.0, 1.0)
        out.append(np.hypot(*(points - (a + t[:, None] * (b - a))).T))
    return np.min(out, axis=0)


def _near_corner_errors(support: str) -> np.ndarray:
    errs = []
    for seed in DEV_SEEDS[:6]:
        rng = np.random.default_rng(seed)
        c = 40.0 + rng.uniform(-1.0, 1.0, 2)
        poly = lib.place_shape(lib.rect(36.0, 30.0), c[0], c[1], float(rng.uniform(-45, 45)))
        assert isinstance(poly, np.ndarray)
        img = cs.render("second", (80, 80), [(poly, 180.0)], 60.0, cs.Condition(1.0, 0.0), rng)
        px = edge_pixels(img, margin=5, relative=0.3)
        to_vertex = np.min([np.hypot(*(px - v).T) for v in poly], axis=0)
        sel = (_segment_distance(px, poly) < 1.0) & (to_vertex >= 6.0) & (to_vertex < 16.0)
        out = vision.refine_edge_points(img, px[sel], support=support)  # type: ignore[arg-type]
        errs.append(_segment_distance(out, poly))
    return np.concatenate(errs)


def test_edge_points_near_a_corner_do_not_take_in_the_other_edge() -> None:
    # 6-16 px from a rectangle's corner the band along the edge is cut before the corner's
    # blurred end: 0.0023 mean, 0.022 max (not cut at all: 0.008 mean, 0.061 max); the 4 px
    # fit: 0.003 mean, 0.013 max
    contour = _near_corner_errors("contour")
    point = _near_corner_errors("point")
    assert contour.mean() <= 0.004 and contour.max() <= 0.03, (contour.mean(), contour.max())
    assert contour.mean() <= point.mean() * 1.1


def test_bad_support_is_refused() -> None:
    img = np.zeros((20, 20), np.uint8)
    with pytest.raises(UnknownMethodError, match="support"):
        vision.refine_edge_points(img, [[10.0, 10.0]], support="line")  # type: ignore[arg-type]


@pytest.mark.parametrize("blur", [0.7, 1.0, 1.2])
def test_the_shift_allowance_follows_the_single_point_bound(blur: float) -> None:
    # a contour stage may not leave the single-point estimate by more than that estimate's
    # noise explains: point_sd is the bound of the single-point fit (six unknowns, r 4 px)
    from benchmarks.vision_corpus import crb_edge_unknowns
    from vision.edge_contour import point_sd

    bound_sd = crb_edge_unknowns(120.0, blur, 1.0) / np.sqrt(2.0 / np.pi)
    got = float(point_sd(1.0, np.array([blur]), np.array([120.0]))[0])
    assert abs(got - bound_sd) <= 0.05 * bound_sd, (got, bound_sd)
    # half the step, twice the error; the 8-bit floor where the frame reads no noise
    assert point_sd(1.0, np.array([blur]), np.array([60.0]))[0] == pytest.approx(2 * got)
    assert point_sd(0.0, np.array([blur]), np.array([120.0]))[0] == pytest.approx(
        got / np.sqrt(12.0))
