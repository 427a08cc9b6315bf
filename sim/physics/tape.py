"""Wafer tape stretch: the sawn, expanded tape moves each die from its grid position.

For a die at nominal offset ``p = (u, v)`` (mm) from the wafer's grid centre, ``r = |p|``,
``R`` the grid's half diagonal::

    shift(p) = expansion * p                                   (uniform: an affine part)
             + edge_shift * (r / R)^2 * p / r                  (radial: pitch grows outwards)
             + sum_k waviness * d_k * sin(2 pi (n_k . p) / wavelength + phi_k)   (local)
    rotation(p) = rotation_max * sum_k w_k sin(2 pi (n_k . p) / wavelength + psi_k) / K

with ``K`` = ``modes`` seeded random unit directions ``n_k``, ``d_k``, phases ``phi_k``,
``psi_k`` and weights ``w_k`` in -1..1 (so |rotation| <= rotation_max). Only the affine part
is what one affine map of the wafer can absorb; the radial and local parts are not.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
from pydantic import Field

from drivers.config_model import ConfigModel


class TapeConfig(ConfigModel):
    """``[world.tape]``: off unless ``enabled``; mm and deg."""

    enabled: bool = False
    expansion: Annotated[float, Field(ge=-0.05, le=0.05)] = 0.0
    edge_shift: Annotated[float, Field(ge=0, le=0.5)] = 0.0
    waviness: Annotated[float, Field(ge=0, le=0.2)] = 0.0
    wavelength: Annotated[float, Field(gt=0)] = 6.0
    rotation_max: Annotated[float, Field(ge=0, le=10)] = 0.0
    modes: Annotated[int, Field(ge=1, le=16)] = 3


class TapeStretch:
    """The displacement field of one wafer's tape (seeded)."""

    def __init__(self, config: TapeConfig, rng: np.random.Generator, radius: float) -> None:
        self.config = config
        self.radius = max(radius, 1e-9)
        k = config.modes
        self.directions = rng.uniform(0.0, 360.0, k)
        self.shift_directions = rng.uniform(0.0, 360.0, k)
        self.phases = rng.uniform(0.0, 360.0, k)
        self.rotation_phases = rng.uniform(0.0, 360.0, k)
        self.rotation_weights = rng.uniform(-1.0, 1.0, k)

    def displace(self, u: float, v: float) -> tuple[float, float, float]:
        """(dx, dy mm, dangle deg) of the die at nominal offset (u, v) from the grid centre."""
        c = self.config
        if not c.enabled:
            return (0.0, 0.0, 0.0)
        dx, dy = c.expansion * u, c.expansion * v
        r = math.hypot(u, v)
        if r > 0.0 and c.edge_shift:
            f = c.edge_shift * (r / self.radius) ** 2 / r
            dx, dy = dx + f * u, dy + f * v
        rot = 0.0
        for k in range(c.modes):
            a = math.radians(float(self.directions[k]))
            arg = 2.0 * math.pi * (math.cos(a) * u + math.sin(a) * v) / c.wavelength
            s = math.sin(arg + math.radians(float(self.phases[k])))
            b = math.radians(float(self.shift_directions[k]))
            dx += c.waviness * math.cos(b) * s
            dy += c.waviness * math.sin(b) * s
            rot += float(self.rotation_weights[k]) * math.sin(
                arg + math.radians(float(self.rotation_phases[k])))
        return (dx, dy, c.rotation_max * rot / c.modes)

    def to_dict(self) -> dict[str, Any]:
        return {**self.config.model_dump(), "radius": self.radius,
                "directions_deg": self.directions.tolist(),
                "shift_directions_deg": self.shift_directions.tolist(),
                "phases_deg": self.phases.tolist(),
                "rotation_phases_deg": self.rotation_phases.tolist(),
                "rotation_weights": self.rotation_weights.tolist(),
                "model": "see sim/physics/tape.py: shift = expansion p + edge_shift (r/R)^2 "
                         "p/r + sum waviness d_k sin(2 pi n_k.p / wavelength + phi_k); "
                         "rotation = rotation_max sum w_k sin(... + psi_k) / modes"}
