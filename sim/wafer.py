"""Wafer of dies: seeded true poses, inked and missing dies, and the die's drawn pattern.

A die's pose is its centre (x, y, mm, machine frame) and angle (deg, CCW seen from above).
The pattern, given in the die's own frame (x right, y away from the operator at angle 0), is
asymmetric, so the angle is unique over 360 deg: four corner pads and an orientation mark
near the (-x, +y) pad. An inked (bad) die carries a dark disc at its centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.world_config import WaferConfig

# reflectances (grey level at full light)
TAPE_LEVEL = 45.0
BODY_LEVEL = 150.0
PAD_LEVEL = 235.0
MARK_LEVEL = 70.0
INK_LEVEL = 20.0
BACK_LEVEL = 200.0  # die backside, as the up-looking camera sees it


@dataclass
class Die:
    """One die and where it is now. ``rel`` is its pose in the nozzle frame while carried."""

    id: str
    row: int
    col: int
    bad: bool
    missing: bool
    x: float
    y: float
    angle: float
    state: str = "on_wafer"  # on_wafer | on_nozzle | placed | dropped
    site: str | None = None
    rel: tuple[float, float, float] | None = None  # (dx, dy, dangle) about the theta axis
    wafer: str = ""  # id of the wafer it was cut from
    tilt: tuple[float, float] | None = None  # (tilt, azimuth) deg while on the nozzle

    def to_dict(self) -> dict[str, object]:
        return {"id": self.id, "wafer": self.wafer, "row": self.row, "col": self.col,
                "bad": self.bad, "missing": self.missing, "x": self.x, "y": self.y,
                "angle": self.angle, "state": self.state, "site": self.site}


def die_id(wafer: str, row: int, col: int) -> str:
    """Die id in the station's form, e.g. ``W1-R03C07``."""
    return f"{wafer}-R{row:02d}C{col:02d}"


def nominal_centre(cfg: WaferConfig, row: int, col: int) -> tuple[float, float]:
    """Nominal centre (mm) of die (row, col): rows go -y, cols go +x."""
    return (cfg.origin[0] + col * cfg.pitch, cfg.origin[1] - row * cfg.pitch)


def make_dies(cfg: WaferConfig, rng: np.random.Generator) -> list[Die]:
    """Every die of the wafer with its seeded offset, rotation, ink and missing flags."""
    dies: list[Die] = []
    for row in range(cfg.rows):
        for col in range(cfg.cols):
            nx, ny = nominal_centre(cfg, row, col)
            dx, dy = rng.normal(0.0, cfg.offset_sigma, 2) if cfg.offset_sigma else (0.0, 0.0)
            angle = float(rng.normal(0.0, cfg.angle_sigma)) if cfg.angle_sigma else 0.0
            u_bad, u_missing = rng.random(2)
            dies.append(Die(die_id(cfg.id, row, col), row, col, bool(u_bad < cfg.bad_fraction),
                            bool(u_missing < cfg.missing_fraction), float(nx + dx),
                            float(ny + dy), angle, wafer=cfg.id))
    return dies


def grid_centre(cfg: WaferConfig) -> tuple[float, float]:
    """Centre (mm) of the nominal die grid."""
    return (cfg.origin[0] + (cfg.cols - 1) * cfg.pitch / 2.0,
            cfg.origin[1] - (cfg.rows - 1) * cfg.pitch / 2.0)


def _square(cx: float, cy: float, side: float) -> np.ndarray:
    h = side / 2.0
    return np.array([[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]])


def disc(radius: float, n: int = 256) -> np.ndarray:
    """Polygon (n, 2) of a disc of ``radius`` about the origin."""
    t = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.stack([radius * np.cos(t), radius * np.sin(t)], axis=1)


def body_outline(size: float) -> np.ndarray:
    """The die's outline (4, 2) about its centre, mm."""
    return _square(0.0, 0.0, size)


def pattern(size: float) -> list[tuple[np.ndarray, float]]:
    """Features drawn on the die body: (polygon about the die centre, mm; reflectance).

    All lie inside the body and do not overlap one another or the central ink disc.
    """
    pad = 0.16 * size
    at = 0.5 * size - 0.07 * size - pad / 2.0
    features = [(_square(sx * at, sy * at, pad), PAD_LEVEL)
                for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    mark_w, mark_h = 0.20 * size, 0.06 * size
    mx, my = -at + pad / 2.0 + 0.05 * size + mark_w / 2.0, at
    mark = np.array([[mx - mark_w / 2, my - mark_h / 2], [mx + mark_w / 2, my - mark_h / 2],
                     [mx + mark_w / 2, my + mark_h / 2], [mx - mark_w / 2, my + mark_h / 2]])
    features.append((mark, MARK_LEVEL))
    return features


def ink_radius(size: float) -> float:
    """Radius (mm) of the ink dot on a bad die."""
    return 0.18 * size
