"""The machine's true imperfections, drawn once from the seed: the ground truth calibration
is judged against.

Draws happen in a fixed order from their own seeded stream, so changing the wafer or any other
part of the config does not change them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.optics import CameraModel
from sim.world_config import IMPERFECTION_DOCS, ImperfectionSpec, WorldConfig


@dataclass(frozen=True)
class Imperfections:
    """True geometry of the machine (mm, deg).

    - ``top`` / ``bottom``: exact camera models;
    - ``skew_deg``: gantry non-squareness: true head x = x + y * tan(skew), true y = y;
    - ``camera_offset``: true top-camera optical axis minus the theta (nozzle) axis, mm;
    - ``runout_radius`` / ``runout_phase_deg``: the nozzle tip sits at
      axis + radius * (cos(theta + phase), sin(theta + phase)).
    """

    top: CameraModel
    bottom: CameraModel
    skew_deg: float
    camera_offset: tuple[float, float]
    nominal_camera_offset: tuple[float, float]
    runout_radius: float
    runout_phase_deg: float
    drawn: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        """Exact values for the truth file, with the model each one belongs to."""
        return {
            "top_camera": self.top.to_dict(),
            "bottom_camera": self.bottom.to_dict(),
            "gantry": {"skew_deg": self.skew_deg,
                       "model": "x_true = x + y * tan(skew_deg); y_true = y"},
            "camera_offset": {"x": self.camera_offset[0], "y": self.camera_offset[1],
                              "nominal": list(self.nominal_camera_offset),
                              "model": "top camera optical axis - theta axis, machine mm"},
            "runout": {"radius": self.runout_radius, "phase_deg": self.runout_phase_deg,
                       "model": "tip = theta axis + radius * (cos(theta + phase), "
                                "sin(theta + phase))"},
            "drawn": dict(self.drawn),
            "camera_model": "d = point - optical axis (machine mm); c = R(-rotation) d; "
                            "u = c_x / pixel_size_x; v = -c_y / pixel_size_y (top) or "
                            "+c_y / pixel_size_y (bottom, mirrored); (u, v) *= 1 + k1 * "
                            "(u^2 + v^2) / r0^2; pixel = (u, v) + principal_point",
        }


def _draw(spec: ImperfectionSpec, rng: np.random.Generator) -> float:
    # always consume the same number of draws, so the order of later draws never shifts
    normal, uniform = float(rng.standard_normal()), float(rng.random())
    if spec.value is not None:
        return spec.value
    if spec.low is not None and spec.high is not None:
        return spec.low + (spec.high - spec.low) * uniform
    return spec.mean + spec.sigma * normal


def draw_imperfections(config: WorldConfig, seed: int) -> Imperfections:
    """The true machine for ``config`` and ``seed``."""
    imp = config.imperfections
    rng = np.random.default_rng([seed, 3])
    drawn = {name: _draw(getattr(imp, name), rng) for name in IMPERFECTION_DOCS}
    if not imp.enabled:
        drawn = dict.fromkeys(drawn, 0.0)
    top_cfg, bottom_cfg = config.top_camera, config.bottom_camera
    top = CameraModel(top_cfg.width, top_cfg.height,
                      top_cfg.pixel_size * (1.0 + drawn["top_scale_x"]),
                      top_cfg.pixel_size * (1.0 + drawn["top_scale_y"]),
                      drawn["top_rotation"], drawn["top_k1"], mirror=False)
    bottom = CameraModel(bottom_cfg.width, bottom_cfg.height,
                         bottom_cfg.pixel_size * (1.0 + drawn["bottom_scale_x"]),
                         bottom_cfg.pixel_size * (1.0 + drawn["bottom_scale_y"]),
                         drawn["bottom_rotation"], drawn["bottom_k1"], mirror=True)
    nominal = top_cfg.offset
    offset = (nominal[0] + drawn["camera_offset_x"], nominal[1] + drawn["camera_offset_y"])
    return Imperfections(top, bottom, drawn["gantry_skew"], offset, nominal,
                         abs(drawn["runout_radius"]), drawn["runout_phase"] % 360.0, drawn)


def true_head(imp: Imperfections, x: float, y: float) -> tuple[float, float]:
    """True nozzle (theta) axis position for axis readings x, y (mm)."""
    return (x + y * math.tan(math.radians(imp.skew_deg)), y)
