"""The blur-aware edge refinement removes the Zernike pixel-phase bias (second renderer: PSF
before sampling, float images so 8-bit rounding does not mask the estimator's own bias), and
keeps the noisy error near its Cramer-Rao bound."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from benchmarks import vision_corpus as vc
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import scenes as cs


def _bias(blur: float, phase: float, angle: float) -> float:
    a = np.deg2rad(angle)
    n = np.array([np.cos(a), np.sin(a)])
    t = np.array([-n[1], n[0]])
    c = np.array([23.0 + phase, 23.0])
    poly = np.array([c + t * 200, c + t * 200 + n * 200, c - t * 200 + n * 200, c - t * 200])
    img = cs.render("second", (48, 48), [(poly, 180.0)], 60.0, cs.Condition(blur, 0.0),
                    np.random.default_rng(0), quantise=False)
    rho = float(n @ c)
    cand = vc._edge_candidates(img, lambda p: p @ n - rho)
    cand = cand[np.abs(cand[:, 1] - 23) < 12]
    out = vision.refine_edge_points(img, cand)
    return float(np.mean(out @ n - rho))


@pytest.mark.parametrize("blur", [0.5, 1.2, 1.8])
def test_axis_aligned_edge_has_no_phase_bias(blur: float) -> None:
    worst = max(abs(_bias(blur, ph, 0.0)) for ph in (0.15, 0.3, 0.45, 0.7))
    assert worst <= 0.004, worst  # the moments alone: 0.04 px at blur 1.8


def test_noisy_edges_near_the_cramer_rao_bound_single_point() -> None:
    cond = cs.Condition(blur=0.7, noise=1.0)
    for kind in ("straight", "curved"):
        e = vc.edge_errors("second", DEV_SEEDS[:6], cond, kind, support="point")
        bound = vc.crb_edge_unknowns(cs.EDGE_HIGH - cs.EDGE_LOW, 0.7, 1.0)
        assert np.mean(e) <= 1.5 * bound, (kind, np.mean(e), bound)
        assert np.mean(e) <= 3.0 * vc.crb_edge(cs.EDGE_HIGH - cs.EDGE_LOW, 0.7, 1.0)


@pytest.mark.parametrize(("renderer", "blur", "limit"),
                         [("second", 0.7, 0.0045), ("second", 1.2, 0.0065), ("own", 1.2, 0.006)])
def test_contour_support_halves_the_noise_error(renderer: cs.Renderer, blur: float,
                                                limit: float) -> None:
    # noise sigma 1 on a 120 grey step: the 4 px single-point fit gives 0.008 (blur 0.7) and
    # 0.012-0.014 px (blur 1.2); the band along the contour 0.003-0.006, within 1.5x the
    # Cramer-Rao bound of that support (with the second renderer's signal-dependent noise)
    cond = cs.Condition(blur=blur, noise=1.0)
    for kind in ("straight", "curved"):
        e, bound = vc.edge_errors_and_bound(renderer, DEV_SEEDS[:8], cond, kind, bound=True)
        assert np.mean(e) <= limit, (kind, np.mean(e))
        assert np.mean(e) <= 1.5 * bound, (kind, np.mean(e), bound)


def test_contour_support_keeps_noise_free_edges() -> None:
    # noise-free: 0.0007-0.0025 px with the contour support (0.0020-0.0048 with the point one)
    for renderer in cs.RENDERERS:
        for kind in ("straight", "curved"):
            e = vc.edge_errors(renderer, DEV_SEEDS[:6], cs.Condition(1.2, 0.0), kind)
            assert np.mean(e) <= 0.003, (renderer, kind, np.mean(e))
