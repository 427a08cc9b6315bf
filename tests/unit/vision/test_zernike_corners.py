"""Edge intersections: the paper's lattice (Fig. 8, Table 6) and the intersection test."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from tests.unit.vision import subpixel_scenes as ss
from vision.zernike_corners import intersection_measures, refine_intersections


def _nearest_errors(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|dx|, |dy| (N, 2) from each found point to its nearest true corner."""
    d = found[:, None, :] - truth[None, :, :]
    idx = np.argmin(np.hypot(d[..., 0], d[..., 1]), axis=1)
    return np.abs(found - truth[idx])


@pytest.mark.parametrize("angle", [0.0, 17.0])
def test_lattice_intersections_table6(angle: float) -> None:
    image, truth = ss.lattice(angle, seed=int(angle))
    corners = vision.harris_corners(image, border=4)
    assert len(corners) == len(truth)
    refined = refine_intersections(image, corners)
    err = _nearest_errors(refined, truth)
    assert err.mean(axis=0).max() <= 0.015
    assert err.max() <= 0.03
    # side by side: the paper's Ghosal treatment of corners as edge points is far worse
    ghosal = _nearest_errors(vision.refine_edge_points(image, corners, "ghosal5"), truth)
    assert ghosal.mean() > 10 * err.mean()


def test_intersection_test_tells_corners_from_edge_points() -> None:
    image, truth = ss.lattice(0.0)
    corners = vision.harris_corners(image, border=4)
    assert intersection_measures(image, corners).is_intersection().all()
    # points on the straight sides of the squares, pixel-level, away from the corners
    sides = np.array([[truth[0, 0] + 30.0, np.floor(truth[0, 1] + 0.5)],
                      [np.floor(truth[0, 0] + 0.5), truth[0, 1] + 25.0]])
    m = intersection_measures(image, sides)
    assert not m.is_intersection().any()
    assert np.all(np.abs(m.corner) < 0.05)


def test_moments_refinement_runs_and_stays_near_the_corner() -> None:
    """The paper's moment-based refinement (eq. 39, as Newton): bounded, but not accurate."""
    image, _ = ss.lattice(0.0)
    corners = vision.harris_corners(image, border=4)[:4]
    refined = refine_intersections(image, corners, method="moments")
    assert np.all(np.hypot(*(refined - corners).T) <= 2.0 + 1e-9)
