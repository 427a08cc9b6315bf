"""Lead shape (paper §3): principal-axis ratio, rotation-free, on labelled regions."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support import scenes
from tests.unit.vision import subpixel_scenes as ss
from vision.leads import find_leads, lead_shape


def _leads(shape_poly: np.ndarray, angle: float) -> np.ndarray:
    layers = [(scenes.place(shape_poly, x, 40.0, angle), 210.0) for x in (30.0, 70.0, 110.0)]
    return ss.render_blurred((80, 140), layers, 20.0, 0.8)


@pytest.mark.parametrize("angle", [0.0, 45.0, 80.0])
def test_rectangular_leads_at_any_angle(angle: float) -> None:
    leads = find_leads(_leads(scenes.rectangle(28, 7), angle))
    assert len(leads) == 3
    assert all(lead.shape == "rectangular" for lead in leads)
    assert lead_shape(leads) == "rectangular"


def test_the_papers_ratio_would_fail_at_45_degrees() -> None:
    lead = find_leads(_leads(scenes.rectangle(28, 7), 45.0))[0]
    assert lead.mu20 / lead.mu02 == pytest.approx(1.0, abs=0.1)  # paper: "round"
    assert lead.axis_ratio > 10.0  # principal axes: clearly rectangular


def test_round_leads() -> None:
    leads = find_leads(_leads(scenes.circle(6.0), 0.0))
    assert len(leads) == 3
    assert lead_shape(leads) == "round"
    assert all(lead.axis_ratio < 1.3 for lead in leads)


def test_tqfp48_has_48_rectangular_leads() -> None:
    leads = find_leads(ss.tqfp48(180.2, 179.7, 4.0))
    assert len(leads) == 48
    assert lead_shape(leads) == "rectangular"


def test_no_leads() -> None:
    assert find_leads(np.full((30, 30), 10.0)) == []
    assert lead_shape([]) is None
