"""LI-GHT's per-candidate fits done for all candidates at once (vision._refine): each row's
result is the one it gets alone, and the eq. (9) climb reuses the cells it already holds."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from benchmarks import vision_scenes as own_die
from vision import _pyramid, edges, light_tables
from vision import _refine as refine
from vision import _similarity as sim

TRUTH = [(210.4, 205.7, 33.0), (590.2, 214.9, -121.0), (402.6, 601.3, 77.5)]


def _quadric_values(peak: np.ndarray, scale: float) -> np.ndarray:
    """Similarities on the 3x3x3 grid of a concave quadric with its maximum at ``peak``."""
    d = refine._GRID - peak
    return 0.9 - scale * (d[:, 0] ** 2 + 0.5 * d[:, 1] ** 2 + 0.8 * d[:, 2] ** 2
                          + 0.2 * d[:, 0] * d[:, 2])


def test_quadratic_peaks_rows_fit_or_fall_back_as_one_row_does() -> None:
    rows = np.stack([
        _quadric_values(np.array([0.3, -0.2, 0.1]), 0.05),  # inside: fitted
        _quadric_values(np.array([1.8, 0.0, 0.0]), 0.05),  # outside: the best cell
        -_quadric_values(np.array([0.0, 0.0, 0.0]), 0.05),  # convex: the best cell
        np.linspace(0.1, 0.5, 27),
    ])
    z, value, fitted = refine.quadratic_peaks(rows)
    assert fitted.tolist() == [True, False, False, False]
    assert np.allclose(z[0], [0.3, -0.2, 0.1], atol=1e-9) and abs(value[0] - 0.9) < 1e-9
    assert z[1].tolist() == [1.0, 0.0, 0.0] and value[1] == rows[1].max()
    for k, row in enumerate(rows):
        zk, vk, fk = refine.quadratic_peak(row)
        assert np.allclose(zk, z[k], atol=1e-12) and abs(vk - value[k]) < 1e-12
        assert fk == fitted[k]


def test_robust_photometric_rows_equal_each_row_alone() -> None:
    rng = np.random.default_rng(2)
    n = 1500
    t = rng.uniform(40.0, 200.0, n)
    u, v = rng.uniform(-1.0, 1.0, (2, n))
    cols = np.stack([t, t * u, t * v, np.ones(n), rng.normal(0.0, 5.0, n)])
    samples = np.stack([
        0.8 * t + 20.0 + rng.normal(0.0, 2.0, n),
        -0.6 * t + 210.0 + rng.normal(0.0, 2.0, n),  # inverted contrast
        1.2 * t * (1.0 + 0.1 * u) + rng.normal(0.0, 3.0, n),
        np.full(n, 90.0),  # flat: no plausible gain
    ])
    samples[2, :600] = 250.0  # 40 % covered
    together = refine.robust_photometric_rows(cols, samples)
    for k, s in enumerate(samples):
        assert np.allclose(together[k], refine.robust_photometric(cols, s), atol=1e-8)
    assert abs(together[0, 0] - 0.8) < 0.01 and abs(together[1, 0] + 0.6) < 0.01


@pytest.fixture(scope="module")
def field_and_model() -> tuple[sim.DirectionField, vision.LIGHT]:
    model = vision.LIGHT.from_template(own_die.template(own_die.die_layers()))
    frame = own_die.scene((800, 800), TRUTH, own_die.die_layers(), np.random.default_rng(4),
                          noise=2.0)
    top = _pyramid.build(frame, model.level)[model.level].astype(np.float32)
    gx, gy = edges.gradient(top)
    lm = model.levels[model.level]
    return sim.DirectionField.from_gradient(gx, gy, 0.1 * lm.strength), model


def _eq9_every_cell(field: sim.DirectionField, model: vision.LIGHT, poses: np.ndarray,
                    angle_step: float) -> tuple[np.ndarray, np.ndarray]:
    """eq9_refine written the plain way: all 27 cells computed in every climb."""
    lm = model.levels[model.level]
    steps = np.array([1.0, 1.0, angle_step])
    pose, value = poses.copy(), np.zeros(len(poses))
    for k in range(len(pose)):
        for _ in range(3):
            values = sim.scores(field, lm.rel, lm.unit, pose[k] + refine._GRID * steps)
            z, value[k], fitted = refine.quadratic_peak(values)
            pose[k] += z * steps
            if fitted or not np.any(z != 0.0):
                break
    return pose, value


def test_eq9_climb_reusing_held_cells_equals_computing_them_all(
    field_and_model: tuple[sim.DirectionField, vision.LIGHT], monkeypatch: pytest.MonkeyPatch
) -> None:
    field, model = field_and_model
    lm = model.levels[model.level]
    s = 2.0 ** -model.level
    # voted poses 0.4-2.5 cells off, so some fits fall back and climb (one, two cells)
    off = np.array([[0.4, -0.3, 0.5], [2.2, 0.3, -1.0], [-1.6, -2.5, 2.0], [0.0, 2.1, 3.5]])
    poses = np.array([[x * s, y * s, a] for x, y, a in TRUTH] + [[TRUTH[0][0] * s,
                                                                  TRUTH[0][1] * s, 33.0]])
    poses[:, :2] += off[:, :2]
    poses[:, 2] += off[:, 2]
    calls: list[int] = []
    real = sim.scores

    def counted(f: sim.DirectionField, rel: np.ndarray, unit: np.ndarray, p: np.ndarray,
                ignore_polarity: bool = False) -> np.ndarray:
        calls.append(len(p))
        return real(f, rel, unit, p, ignore_polarity)

    monkeypatch.setattr(sim, "scores", counted)
    pose, value = refine.eq9_refine(field, lm.rel, lm.unit, poses, 1.5, False)
    monkeypatch.undo()
    want_pose, want_value = _eq9_every_cell(field, model, poses, 1.5)
    assert np.allclose(pose, want_pose, atol=1e-6) and np.allclose(value, want_value, atol=1e-7)
    assert len(calls) >= 2  # some climbed ...
    assert sum(calls[1:]) < 27 * len(poses) * (len(calls) - 1) / 2  # ... on fewer cells


def test_sorted_bins_give_the_entries_near_each_query_as_the_full_expansion_does() -> None:
    rng = np.random.default_rng(6)
    key = rng.uniform(-np.pi, np.pi, 400)
    d = rng.uniform(0.0, 40.0, 400)
    table = light_tables.BinnedTable.build(key, 180, 2.0 * np.pi / 180)
    d_slot = table.by_slot(d)
    sorted_bins = light_tables.SortedBins.build(table, d_slot)
    bins = rng.integers(0, 180, 3000)
    centre = rng.uniform(0.0, 40.0, 3000)
    centre[:10] = d_slot[table.start[bins[:10]]] + 1.5  # exactly at the tolerance
    q, slot = table.expand_slots(bins)
    keep = np.abs(d_slot[slot] - centre[q]) <= 1.5
    want = sorted(zip(q[keep].tolist(), slot[keep].tolist(), strict=True))
    got_q, got_slot = sorted_bins.expand_near(bins, centre, 1.5)
    assert sorted(zip(got_q.tolist(), got_slot.tolist(), strict=True)) == want
    assert len(want) < 0.3 * len(q)  # most of each bin is left out without a look
    empty = sorted_bins.expand_near(bins[:0], centre[:0], 1.5)
    assert len(empty[0]) == len(empty[1]) == 0
