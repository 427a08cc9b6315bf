"""Wafer mapping: an affine map (row, col) -> machine (x, y) mm fitted to located reference dies.

With three or more reference dies the full 2-D affine map (origin, two pitch vectors: it takes
up wafer rotation, pitch error and skew); with two, a similarity (origin, rotation, one scale);
with one, a shift of the nominal grid. Every die's approximate position then comes from the
map, so the camera lands over each die within the wafer's own die scatter.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


class WaferMappingError(ValueError):
    """Too few reference dies were found to map the wafer (message names the ones tried)."""


@dataclass(frozen=True)
class WaferMapping:
    """x = ox + cx*col + rx*row, y = oy + cy*col + ry*row (mm); ``residual_mm`` RMS of the fit."""

    origin: tuple[float, float]
    col_vector: tuple[float, float]
    row_vector: tuple[float, float]
    residual_mm: float
    references: int

    def position(self, row: int, col: int) -> tuple[float, float]:
        return (
            self.origin[0] + self.col_vector[0] * col + self.row_vector[0] * row,
            self.origin[1] + self.col_vector[1] * col + self.row_vector[1] * row,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "origin": list(self.origin),
            "col_vector": list(self.col_vector),
            "row_vector": list(self.row_vector),
            "residual_mm": self.residual_mm,
            "references": self.references,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> WaferMapping:
        return cls(
            tuple(d["origin"]),
            tuple(d["col_vector"]),
            tuple(d["row_vector"]),
            float(d["residual_mm"]),
            int(d["references"]),
        )


def fit_mapping(
    found: Mapping[tuple[int, int], tuple[float, float]],
    nominal: Callable[[int, int], tuple[float, float]],
) -> WaferMapping:
    """Fit the map to ``found`` {(row, col): measured (x, y)}; ``nominal(row, col)`` is the
    recipe's grid, used for the parts a small number of references cannot fix."""
    cells = list(found)
    if not cells:
        raise WaferMappingError("wafer mapping: no reference die was found")
    n0 = np.array(nominal(0, 0))
    nc = np.array(nominal(0, 1)) - n0
    nr = np.array(nominal(1, 0)) - n0
    meas = np.array([found[c] for c in cells], dtype=np.float64)
    rc = np.array(cells, dtype=np.float64)  # (row, col)
    if len(cells) >= 3 and np.linalg.matrix_rank(np.c_[rc, np.ones(len(rc))]) == 3:
        design = np.c_[np.ones(len(rc)), rc[:, 1], rc[:, 0]]
        coef, *_ = np.linalg.lstsq(design, meas, rcond=None)
        origin, colv, rowv = coef[0], coef[1], coef[2]
    elif len(cells) >= 2:
        # similarity: rotate + scale the nominal pitch vectors to fit two points
        pred = np.array([np.array(nominal(int(r), int(c))) for r, c in rc])
        a = pred[1] - pred[0]
        b = meas[1] - meas[0]
        za, zb = complex(a[0], a[1]), complex(b[0], b[1])
        k = zb / za if abs(za) > 0 else 1.0 + 0j

        def turn(v: np.ndarray) -> np.ndarray:
            z = complex(v[0], v[1]) * k
            return np.array([z.real, z.imag])

        colv, rowv = turn(nc), turn(nr)
        origin = meas[0] - colv * rc[0, 1] - rowv * rc[0, 0]
    else:
        r, c = cells[0]
        colv, rowv = nc, nr
        origin = meas[0] - colv * c - rowv * r
    pred = origin + np.outer(rc[:, 1], colv) + np.outer(rc[:, 0], rowv)
    residual = float(np.sqrt(np.mean(np.sum((pred - meas) ** 2, axis=1))))
    return WaferMapping(
        (float(origin[0]), float(origin[1])),
        (float(colv[0]), float(colv[1])),
        (float(rowv[0]), float(rowv[1])),
        residual,
        len(cells),
    )


def choose_references(
    wanted: Sequence[tuple[int, int]], rows: int, cols: int
) -> list[tuple[int, int]]:
    """The recipe's reference dies, then their inward neighbours as fall-backs (in order)."""
    out: list[tuple[int, int]] = []
    for r, c in wanted:
        for dr, dc in ((0, 0), (0, 1 if c == 0 else -1), (1 if r == 0 else -1, 0)):
            cell = (r + dr, c + dc)
            if 0 <= cell[0] < rows and 0 <= cell[1] < cols and cell not in out:
                out.append(cell)
    return out


def reference_residuals(
    mapping: WaferMapping, found: Mapping[tuple[int, int], tuple[float, float]]
) -> dict[tuple[int, int], float]:
    """Distance (mm) of each located reference die from where ``mapping`` puts it."""
    out = {}
    for (row, col), (x, y) in found.items():
        px, py = mapping.position(row, col)
        out[(row, col)] = float(np.hypot(px - x, py - y))
    return out
