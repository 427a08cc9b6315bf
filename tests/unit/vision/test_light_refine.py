"""Batched refinement of LI-GHT candidates (vision._align, vision._poses): a pose's result
does not depend on the poses refined with it, and a fit stuck in a false minimum restarts."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from benchmarks import vision_scenes as own_die
from vision import _align, _poses, _pyramid
from vision import _refine as refine

TRUTH = [(210.4, 205.7, 33.0), (590.2, 214.9, -121.0), (402.6, 601.3, 77.5)]


@pytest.fixture(scope="module")
def model() -> vision.LIGHT:
    return vision.LIGHT.from_template(own_die.template(own_die.die_layers()))


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    return own_die.scene((800, 800), TRUTH, own_die.die_layers(), np.random.default_rng(4),
                         noise=2.0)


def test_batched_alignment_equals_one_pose_at_a_time(
    model: vision.LIGHT, frame: np.ndarray
) -> None:
    image = refine.presmooth(frame.astype(np.float32), model.align_smoothing)
    starts = np.array(TRUTH) + np.array([[0.4, -0.3, 0.2], [-0.2, 0.5, -0.3], [0.3, 0.3, 0.1]])
    together = _align.align(image, model.align_models[0], starts, tolerance=4e-3)
    for k, start in enumerate(starts):
        alone = _align.align(image, model.align_models[0], start[None], tolerance=4e-3)
        assert np.allclose(alone.pose[0], together.pose[k], atol=1e-9)
        assert alone.iterations[0] == together.iterations[k]
        assert abs(alone.residual[0] - together.residual[k]) < 1e-9
    assert np.all(np.hypot(*(together.pose[:, :2] - np.array(TRUTH)[:, :2]).T) < 0.01)


def test_a_fit_above_its_residual_limit_restarts_nearby(
    model: vision.LIGHT, frame: np.ndarray
) -> None:
    pyr = _pyramid.build(frame, model.level)
    fits = _poses.Fits.start(np.array(TRUTH) + np.array([0.8, -0.6, 0.0]))
    fits.residual[:] = [50.0, 0.5, 50.0]  # rows 0 and 2 "ended in a false minimum"
    fits.limit[:] = 3.0
    fits.photo[:] = [1.0, 0.0, 0.0, 0.0, 0.0]
    _poses._restart_false_minima(model, pyr[0], fits)
    err = np.hypot(*(fits.pose[:, :2] - np.array(TRUTH)[:, :2]).T)
    assert err[0] < 0.01 and err[2] < 0.01
    assert err[1] == pytest.approx(1.0)  # within its limit: left alone
    assert fits.residual[0] < 3.0 and fits.residual[2] < 3.0


def test_alignment_neighbourhoods_are_symmetric(model: vision.LIGHT) -> None:
    """The damage spread scatters a rejection to the rejected pixel's neighbours; that equals
    rejecting every pixel with a rejected neighbour only when j neighbours i exactly when i
    neighbours j."""
    nb = model.align_models[0].neighbours
    assert nb is not None and nb.shape[1] > 1
    rows = np.repeat(np.arange(len(nb)), nb.shape[1])
    pairs = set(zip(rows.tolist(), nb.reshape(-1).tolist(), strict=True))
    assert all((j, i) in pairs for i, j in pairs)
