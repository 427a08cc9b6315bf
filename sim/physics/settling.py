"""Settling of one axis: servo lag and a damped structural mode excited by acceleration.

The deflection ``x`` (units: mm, or deg) of the axis from its planned profile obeys

    x'' + 2 zeta w x' + w^2 x = -excitation * a(t)

where ``a(t)`` is the planned profile's acceleration (piecewise constant for a trapezoid;
constant-jerk pieces are split into small steps), ``w = 2 pi frequency_hz`` and ``zeta`` the
damping ratio. Each step ``da`` of the acceleration at time ``ti`` adds the closed-form step
response

    x(t) = -excitation * da / w^2 * (1 - exp(-zeta w tau) (cos(wd tau) + zeta / sqrt(1 -
           zeta^2) sin(wd tau))),   tau = t - ti,  wd = w sqrt(1 - zeta^2)

so the ringing after a move starts at up to about ``excitation * decel / w^2`` (less when
the ring of the deceleration's start has not died away and partly cancels it) and decays with
the time constant ``1 / (zeta w)``. Servo lag adds ``-following_lag_s * v(t)``. Both are seen by
the drive's encoder (the drive reports in-position only once they are inside its window).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any

from pydantic import Field

from drivers.config_model import ConfigModel

_JERK_STEPS = 8  # a constant-jerk piece counts as this many acceleration steps
_DECAYED = 30.0  # time constants after which a finished step response is dropped


class SettlingConfig(ConfigModel):
    """``[physics.<axis>]`` settling and lag of one axis (all 0 = none).

    ``excitation``: share (0..1) of the drive's acceleration that excites the structural mode;
    ``frequency_hz``: its natural frequency; ``damping_ratio``: 0 < zeta < 1;
    ``following_lag_s``: servo lag, the actual position trails by ``lag * velocity``.
    """

    excitation: Annotated[float, Field(ge=0, le=1)] = 0.0
    frequency_hz: Annotated[float, Field(gt=0, le=5000)] = 40.0
    damping_ratio: Annotated[float, Field(gt=0, lt=1)] = 0.05
    following_lag_s: Annotated[float, Field(ge=0, le=0.1)] = 0.0

    @property
    def active(self) -> bool:
        return self.excitation > 0.0 or self.following_lag_s > 0.0


@dataclass(frozen=True)
class _Step:
    t: float
    da: float


class Settling:
    """The deflection of one axis from its planned motion, as a sum of step responses.

    Call :meth:`replan` whenever the axis gets a new profile (acceleration history before the
    switch is kept: a move started during ringing rings on). :meth:`replan` runs under the
    axis's lock; the readers may run on any thread (the step list is replaced, not edited).
    """

    def __init__(self, config: SettlingConfig) -> None:
        self.config = config
        self._w = 2.0 * math.pi * config.frequency_hz
        z = config.damping_ratio
        self._wd = self._w * math.sqrt(1.0 - z * z)
        self._c = z / math.sqrt(1.0 - z * z)
        self._decay = z * self._w  # 1/s
        self._steps: list[_Step] = []

    @property
    def time_constant(self) -> float:
        """Decay time constant of the ringing envelope, s."""
        return 1.0 / self._decay

    @property
    def period(self) -> float:
        """Period of the damped oscillation, s."""
        return 2.0 * math.pi / self._wd

    def replan(self, t: float, segments: list[Any]) -> None:
        """The axis follows ``segments`` (``sim.motion.Segment``: t0, duration, a0, j) from
        ``t`` on; acceleration steps planned after ``t`` by the previous profile are dropped."""
        if self.config.excitation == 0.0:
            return
        steps = [s for s in self._steps if s.t <= t]
        a = sum(s.da for s in steps)
        for seg in segments:
            if seg.t0 + seg.duration <= t:
                continue
            if seg.j == 0.0:
                start = max(seg.t0, t)
                if seg.a0 != a:
                    steps.append(_Step(start, seg.a0 - a))
                    a = seg.a0
                continue
            for k in range(_JERK_STEPS):
                tk = seg.t0 + seg.duration * k / _JERK_STEPS
                ak = seg.a0 + seg.j * seg.duration * (k + 0.5) / _JERK_STEPS
                if tk + seg.duration / _JERK_STEPS <= t:
                    continue
                steps.append(_Step(max(tk, t), ak - a))
                a = ak
        if segments:
            last = segments[-1]
            end = max(last.t0 + last.duration, t)
            if a != 0.0:
                steps.append(_Step(end, -a))
        self._steps = self._pruned(steps, t)  # one assignment: readers see old or new

    def _pruned(self, steps: list[_Step], t: float) -> list[_Step]:
        """``steps`` without the leading ones whose summed response has died away (their
        accelerations sum to zero and the last of them is many time constants old)."""
        total, cut = 0.0, 0
        scale = max((abs(s.da) for s in steps), default=0.0)
        for i, s in enumerate(steps):
            total += s.da
            if (t - s.t) * self._decay < _DECAYED:
                break
            if abs(total) <= 1e-12 * max(scale, 1.0):
                cut = i + 1
        return steps[cut:]

    def ringing(self, t: float) -> float:
        """Structural deflection at machine time ``t`` (units)."""
        out = 0.0
        k = self.config.excitation / (self._w * self._w)
        for s in self._steps:
            tau = t - s.t
            if tau <= 0.0:
                continue
            e = math.exp(-self._decay * tau)
            out -= k * s.da * (1.0 - e * (math.cos(self._wd * tau)
                                          + self._c * math.sin(self._wd * tau)))
        return out

    def envelope(self, t: float) -> float:
        """An upper bound of |ringing| from ``t`` on, once the acceleration has returned to
        zero (at rest); units."""
        k = self.config.excitation / (self._w * self._w) * math.sqrt(1.0 + self._c * self._c)
        return sum(k * abs(s.da) * math.exp(-self._decay * max(0.0, t - s.t))
                   for s in self._steps)

    def deflection(self, t: float, velocity: float) -> float:
        """Total departure from the planned position at ``t`` for planned ``velocity``."""
        return self.ringing(t) - self.config.following_lag_s * velocity

    def ring_amplitude(self, decel: float) -> float:
        """Initial amplitude (units) of the ringing after a deceleration ``decel`` ends."""
        return self.config.excitation * abs(decel) / (self._w * self._w)

    def settle_time(self, decel: float, window: float) -> float:
        """Time (s) for the envelope of the ringing after ``decel`` to fall inside
        ``window`` (0 if it starts inside)."""
        amp = self.ring_amplitude(decel) * math.sqrt(1.0 + self._c * self._c)
        if amp <= window:
            return 0.0
        if window <= 0.0:
            return math.inf
        return math.log(amp / window) / self._decay

    def to_dict(self) -> dict[str, Any]:
        c = self.config
        return {"excitation": c.excitation, "frequency_hz": c.frequency_hz,
                "damping_ratio": c.damping_ratio, "following_lag_s": c.following_lag_s,
                "time_constant_s": self.time_constant,
                "model": "x'' + 2 zeta w x' + w^2 x = -excitation * a_planned(t); "
                         "actual = planned + x - following_lag_s * v_planned"}
