"""Lead regions of a component and their shape (paper §3).

Regions are labelled with OpenCV's connected components (8-connectivity) on the preprocessed
binary image, not with the paper's repeated dilation (same result, one pass). The shape test
uses the ratio of the principal second central moments (eigenvalues of the region's
[[mu20, mu11], [mu11, mu02]] matrix), which does not change when the component rotates; the
paper's mu20 / mu02 does (a rectangular lead at 45 degrees has mu20 = mu02).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from vision.preprocess import as_grey, preprocess

LeadShape = Literal["rectangular", "round"]
# principal-axis ratio above which a lead is rectangular (the paper's Table 1: ~1.1-1.3 round,
# ~20 rectangular; a square pad would be 1, so square leads count as round here)
RECTANGULAR_RATIO = 2.0


@dataclass(frozen=True)
class Lead:
    """One labelled region: pixel count, centroid (x, y) px, central moments, shape."""

    area: int
    centroid: tuple[float, float]
    mu20: float
    mu02: float
    mu11: float

    @property
    def axis_ratio(self) -> float:
        """Ratio of the larger to the smaller principal second moment (>= 1, rotation-free)."""
        m = np.array([[self.mu20, self.mu11], [self.mu11, self.mu02]])
        small, large = np.linalg.eigvalsh(m)
        return float(large / max(small, 1e-12))

    @property
    def shape(self) -> LeadShape:
        """``"rectangular"`` when the principal-axis ratio exceeds :data:`RECTANGULAR_RATIO`."""
        return "rectangular" if self.axis_ratio > RECTANGULAR_RATIO else "round"


def label_regions(binary: np.ndarray, min_area: int = 4) -> list[Lead]:
    """Connected regions (8-connected) of a 0/1 image with at least ``min_area`` pixels."""
    mask = (np.asarray(binary) > 0).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    leads: list[Lead] = []
    for i in range(1, count):
        area = int(stats[i, cv2.CC_STAT_AREA])
        if area < min_area:
            continue
        ys, xs = np.nonzero(labels == i)
        cx, cy = float(xs.mean()), float(ys.mean())
        dx, dy = xs - cx, ys - cy
        leads.append(
            Lead(
                area=area,
                centroid=(cx, cy),
                mu20=float(np.sum(dx * dx)),
                mu02=float(np.sum(dy * dy)),
                mu11=float(np.sum(dx * dy)),
            )
        )
    return leads


def find_leads(image: np.ndarray, min_area: int = 4) -> list[Lead]:
    """Bright lead regions of a grey image: :func:`vision.preprocess.preprocess`, then labels."""
    return label_regions(preprocess(as_grey(image)), min_area)


def lead_shape(leads: list[Lead]) -> LeadShape | None:
    """Majority shape of the leads (ties -> rectangular), or None if there are none."""
    if not leads:
        return None
    rect = sum(1 for lead in leads if lead.shape == "rectangular")
    return "rectangular" if 2 * rect >= len(leads) else "round"
