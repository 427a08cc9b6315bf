"""Thermal drift: the machine's temperature over machine time, and what it moves.

Temperature (degrees C) at machine time ``t`` (s since power-up)::

    T(t) = ambient_c + ambient_swing_k * sin(2 pi t / ambient_period_s + phase)
           + warmup_k * (1 - exp(-t / warmup_tau_s))

The drift is proportional to ``dT = T(t) - T(0)`` (the machine is as calibrated at power-up):

- camera-to-nozzle offset: ``camera_offset_um_per_k * dT`` (x, y, um);
- axis scales: true travel = reading * (1 + axis_ppm_per_k * 1e-6 * dT), about home (x, y);
- up-looking camera position: ``bottom_camera_um_per_k * dT`` (x, y, um).

The IO board reads ``T`` with ``sensor_noise_k`` of noise. ``phase`` is drawn from the seed
(uniform 0..360 deg) unless ``ambient_phase_deg`` is given.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
from pydantic import Field

from drivers.config_model import ConfigModel, FloatPair


class ThermalConfig(ConfigModel):
    """``[world.thermal]``: off unless ``enabled``; units in the field names."""

    enabled: bool = False
    ambient_c: Annotated[float, Field(ge=-20, le=60)] = 22.0
    warmup_k: Annotated[float, Field(ge=0, le=50)] = 0.0
    warmup_tau_s: Annotated[float, Field(gt=0)] = 1200.0
    ambient_swing_k: Annotated[float, Field(ge=0, le=20)] = 0.0
    ambient_period_s: Annotated[float, Field(gt=0)] = 14400.0
    ambient_phase_deg: float | None = None
    camera_offset_um_per_k: FloatPair = (0.0, 0.0)
    axis_ppm_per_k: FloatPair = (0.0, 0.0)
    bottom_camera_um_per_k: FloatPair = (0.0, 0.0)
    sensor_noise_k: Annotated[float, Field(ge=0, le=5)] = 0.0


class Thermal:
    """The temperature curve and the drifts it causes (machine time ``t`` s since power-up)."""

    def __init__(self, config: ThermalConfig, rng: np.random.Generator, t0: float) -> None:
        self.config = config
        drawn = float(rng.uniform(0.0, 360.0))  # always drawn: later draws never shift
        self.phase_deg = drawn if config.ambient_phase_deg is None else config.ambient_phase_deg
        self.t0 = t0
        self._noise = rng

    def temperature(self, t: float) -> float:
        """True temperature, deg C, at machine time ``t``."""
        c = self.config
        if not c.enabled:
            return c.ambient_c
        s = max(0.0, t - self.t0)
        swing = c.ambient_swing_k * math.sin(2.0 * math.pi * s / c.ambient_period_s
                                             + math.radians(self.phase_deg))
        return c.ambient_c + swing + c.warmup_k * (1.0 - math.exp(-s / c.warmup_tau_s))

    def delta(self, t: float) -> float:
        """T(t) - T(power-up), K."""
        return self.temperature(t) - self.temperature(self.t0)

    def reading(self, t: float) -> float:
        """What the IO board's sensor reads, deg C (true value plus noise)."""
        noise = self.config.sensor_noise_k
        value = self.temperature(t)
        return value + noise * float(self._noise.standard_normal()) if noise > 0 else value

    def camera_offset(self, t: float) -> tuple[float, float]:
        """Drift of the top camera's offset from the nozzle, mm."""
        return self._um(self.config.camera_offset_um_per_k, t)

    def bottom_camera(self, t: float) -> tuple[float, float]:
        """Drift of the up-looking camera's position, mm."""
        return self._um(self.config.bottom_camera_um_per_k, t)

    def axis_scale(self, t: float) -> tuple[float, float]:
        """(1 + relative scale error) of the x and y axes."""
        d = self.delta(t) * 1e-6 if self.config.enabled else 0.0
        px, py = self.config.axis_ppm_per_k
        return (1.0 + px * d, 1.0 + py * d)

    def _um(self, coeff: tuple[float, float], t: float) -> tuple[float, float]:
        if not self.config.enabled:
            return (0.0, 0.0)
        d = self.delta(t) * 1e-3
        return (coeff[0] * d, coeff[1] * d)

    def to_dict(self, now: float) -> dict[str, Any]:
        c = self.config
        out: dict[str, Any] = c.model_dump()
        out["camera_offset_um_per_k"] = list(c.camera_offset_um_per_k)
        out["axis_ppm_per_k"] = list(c.axis_ppm_per_k)
        out["bottom_camera_um_per_k"] = list(c.bottom_camera_um_per_k)
        out.update(
            phase_deg=self.phase_deg, t0=self.t0,
            now={"t": now, "temperature_c": self.temperature(now), "delta_k": self.delta(now),
                 "camera_offset_mm": list(self.camera_offset(now)),
                 "bottom_camera_mm": list(self.bottom_camera(now)),
                 "axis_scale": list(self.axis_scale(now))},
            model="T(t) = ambient_c + ambient_swing_k * sin(2 pi (t - t0) / ambient_period_s + "
                  "phase) + warmup_k * (1 - exp(-(t - t0) / warmup_tau_s)); dT = T(t) - T(t0); "
                  "camera offset += camera_offset_um_per_k * dT um; bottom camera += "
                  "bottom_camera_um_per_k * dT um; true x, y = reading * (1 + axis_ppm_per_k "
                  "* 1e-6 * dT); all zero unless enabled")
        return out
