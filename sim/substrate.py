"""Substrate strips: sites with a cross mark each, their seeded true poses, and cross outlines.

A site's pose is its cross mark's centre (mm, machine frame) and angle (deg, CCW from above).
Sites of a strip are numbered ``index = row * cols + col`` (0-based), rows going -y and cols
+x from ``origin``; ids read ``S<strip>-<index:02d>``, e.g. ``S1-05``. Each strip, when indexed
in, lies with its own small offset and rotation, and each cross has its own print error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.world_config import SubstrateConfig

STRIP_LEVEL = 95.0
CROSS_LEVEL = 20.0


@dataclass
class Site:
    """One placement site and what has been placed on it."""

    id: str
    strip: int
    row: int
    col: int
    x: float
    y: float
    angle: float
    present: bool = True
    die: str | None = None
    die_pose: dict[str, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "strip": self.strip, "row": self.row, "col": self.col,
                "x": self.x, "y": self.y, "angle": self.angle, "present": self.present,
                "die": self.die, "die_pose": self.die_pose}


@dataclass(frozen=True)
class Strip:
    """A strip as it lies now: number, outline (4, 2) mm, and its sites."""

    number: int
    outline: np.ndarray
    sites: tuple[Site, ...]


def site_id(strip: int, index: int) -> str:
    return f"S{strip}-{index:02d}"


def make_strip(cfg: SubstrateConfig, number: int, seed: int) -> Strip:
    """Strip ``number`` (1-based) with poses drawn from its own seeded stream."""
    rng = np.random.default_rng([seed, 2, number])
    ox, oy = rng.normal(0.0, cfg.strip_offset_sigma, 2) if cfg.strip_offset_sigma else (0, 0)
    strip_angle = float(rng.normal(0.0, cfg.strip_angle_sigma)) if cfg.strip_angle_sigma else 0.0
    # the strip turns about its first site's nominal position
    cx, cy = cfg.origin
    a = math.radians(strip_angle)
    ca, sa = math.cos(a), math.sin(a)

    def place(px: float, py: float) -> tuple[float, float]:
        dx, dy = px - cx, py - cy
        return (cx + ca * dx - sa * dy + float(ox), cy + sa * dx + ca * dy + float(oy))

    sites: list[Site] = []
    for row in range(cfg.rows):
        for col in range(cfg.cols):
            nx, ny = place(cx + col * cfg.pitch, cy - row * cfg.pitch)
            ex, ey = rng.normal(0.0, cfg.site_offset_sigma, 2) if cfg.site_offset_sigma \
                else (0.0, 0.0)
            ea = float(rng.normal(0.0, cfg.site_angle_sigma)) if cfg.site_angle_sigma else 0.0
            index = row * cfg.cols + col
            sites.append(Site(site_id(number, index), number, row, col, float(nx + ex),
                              float(ny + ey), strip_angle + ea))
    m = cfg.margin + cfg.pitch / 2.0
    corners = [(cx - m, cy + m), (cx + (cfg.cols - 1) * cfg.pitch + m, cy + m),
               (cx + (cfg.cols - 1) * cfg.pitch + m, cy - (cfg.rows - 1) * cfg.pitch - m),
               (cx - m, cy - (cfg.rows - 1) * cfg.pitch - m)]
    outline = np.array([place(x, y) for x, y in corners])
    return Strip(number, outline, tuple(sites))


def cross_outline(arm: float, width: float) -> np.ndarray:
    """A plus-shaped outline (12, 2) about the origin: two bars ``arm`` long, ``width`` wide.

    One simple polygon, so the two bars do not count twice where they cross.
    """
    a, w = arm / 2.0, width / 2.0
    return np.array([[w, w], [a, w], [a, -w], [w, -w], [w, -a], [-w, -a], [-w, -w], [-a, -w],
                     [-a, w], [-w, w], [-w, a], [w, a]], dtype=np.float64)
