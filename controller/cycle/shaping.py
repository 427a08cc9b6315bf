"""Vibration-aware trapezoids: choose each move's velocity and acceleration so that the
structure's ringing after it is already inside the in-position window.

A drive that plans trapezoids (AZ direct data, CiA 402 profile position) changes the
acceleration in steps: ``+a`` at the start, ``-a`` when the cruise begins, ``-a`` when the
deceleration begins and ``+a`` at the end (a triangle: ``+a, -2a, +a``). A lightly damped mode
of the frame (natural frequency ``f``, damping ratio ``zeta``) answers each step with a
decaying oscillation of amplitude ``gain * |da|`` (``gain`` in s^2: units of ringing per unit/s^2
of acceleration step). After the move the oscillations add up to

    x(s) = gain * sqrt(1 + c^2) * exp(-sigma s) * |S| * cos(...),
    S = sum_k da_k * exp((-sigma + i w_d) (t_end - t_k)),

``sigma = zeta w``, ``w_d = w sqrt(1 - zeta^2)``, ``c = zeta / sqrt(1 - zeta^2)``, ``s`` the time
since the profile ended. When the ramp time and the time from the start of the ramp to the
start of the deceleration are whole damped periods, the steps nearly cancel (only the decay
between them is left), so a slightly longer profile can save most of the settle time. That is
the classic vibration-free trapezoid (acceleration time a multiple of the period); this module
picks, per move, among the drive's own profile and such tuned ones the one with the shortest
profile time plus predicted settle time into the window.

Pure functions; units are the axis's (mm or deg) and machine seconds. The mode comes from the
ring-down measured by ``chipcell calibrate`` (:mod:`controller.vibration`).
"""

from __future__ import annotations

import cmath
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

#: tuned candidates tried per move: ramps of 1..MAX_RAMP_PERIODS whole periods, and this many
#: cruise lengths beyond the shortest one the limits allow
MAX_RAMP_PERIODS = 8
EXTRA_CRUISE_PERIODS = 2


@dataclass(frozen=True)
class StructuralMode:
    """One axis's dominant structural mode: ``frequency_hz`` (natural), ``damping_ratio``
    (0 < zeta < 1) and ``gain_s2`` (ringing amplitude per unit/s^2 of acceleration step, s^2)."""

    frequency_hz: float
    damping_ratio: float
    gain_s2: float

    def __post_init__(self) -> None:
        if not (self.frequency_hz > 0 and math.isfinite(self.frequency_hz)):
            raise ValueError(f"frequency_hz must be > 0, got {self.frequency_hz}")
        if not 0 < self.damping_ratio < 1:
            raise ValueError(f"damping_ratio must be in (0, 1), got {self.damping_ratio}")
        if not (self.gain_s2 >= 0 and math.isfinite(self.gain_s2)):
            raise ValueError(f"gain_s2 must be >= 0, got {self.gain_s2}")

    @property
    def sigma(self) -> float:
        """Decay rate of the ringing envelope, 1/s."""
        return self.damping_ratio * 2.0 * math.pi * self.frequency_hz

    @property
    def damped_period(self) -> float:
        """Period of the damped oscillation, s."""
        z = self.damping_ratio
        return 1.0 / (self.frequency_hz * math.sqrt(1.0 - z * z))

    def to_dict(self) -> dict[str, float]:
        return {"frequency_hz": self.frequency_hz, "damping_ratio": self.damping_ratio,
                "gain_s2": self.gain_s2}


@dataclass(frozen=True)
class ShapedMove:
    """The velocity and acceleration chosen for one move, with its profile time and the
    predicted settle time into the window after it (machine s)."""

    velocity: float
    accel: float
    profile_s: float
    settle_s: float

    @property
    def total_s(self) -> float:
        return self.profile_s + self.settle_s


def trapezoid(distance: float, velocity: float, accel: float) -> tuple[float, float]:
    """(ramp time, cruise time) of a rest-to-rest move of ``|distance|`` (s)."""
    d = abs(distance)
    if d >= velocity * velocity / accel:
        return velocity / accel, d / velocity - velocity / accel
    return math.sqrt(d / accel), 0.0


def residual_amplitude(mode: StructuralMode, distance: float, velocity: float,
                       accel: float) -> float:
    """Envelope of the ringing (units) at the end of a trapezoid move, from rest."""
    ramp, cruise = trapezoid(distance, velocity, accel)
    if ramp == 0.0:
        return 0.0
    end = 2.0 * ramp + cruise
    p = complex(-mode.sigma, 2.0 * math.pi / mode.damped_period)
    steps = ((0.0, accel), (ramp, -accel), (ramp + cruise, -accel), (end, accel))
    s = sum(da * cmath.exp(p * (end - t)) for t, da in steps)
    z = mode.damping_ratio
    return mode.gain_s2 * math.sqrt(1.0 + z * z / (1.0 - z * z)) * abs(s)


def settle_time(mode: StructuralMode, distance: float, velocity: float, accel: float,
                window: float) -> float:
    """Predicted time after the profile's end until the ringing stays inside ``window``
    (units, > 0); 0 when it ends inside."""
    amp = residual_amplitude(mode, distance, velocity, accel)
    if amp <= window:
        return 0.0
    return math.log(amp / window) / mode.sigma


def _candidates(distance: float, velocity: float, accel: float, period: float
                ) -> list[tuple[float, float]]:
    """(velocity, accel) pairs within the limits whose ramp and ramp-to-deceleration times
    are whole numbers ``n`` and ``m`` of ``period``: d = a n m T^2, v = a n T."""
    d = abs(distance)
    out = [(velocity, accel)]
    for n in range(1, MAX_RAMP_PERIODS + 1):
        first = max(n, math.ceil(d / (velocity * period) - 1e-9),
                    math.ceil(d / (accel * n * period * period) - 1e-9))
        for m in range(first, first + EXTRA_CRUISE_PERIODS + 1):
            a = d / (n * m * period * period)
            v = a * n * period
            if a <= accel * (1 + 1e-9) and v <= velocity * (1 + 1e-9):
                out.append((min(v, velocity), min(a, accel)))
    return out


def shape(distance: float, velocity: float, accel: float, mode: StructuralMode | None,
          window: float) -> ShapedMove:
    """The fastest of the drive's own trapezoid (``velocity``, ``accel``: the limits) and the
    period-tuned ones, by profile time plus predicted settle into ``window``. Without a mode
    (or for a zero move) the drive's own trapezoid with no predicted settle."""
    if not (velocity > 0 and accel > 0 and window > 0):
        raise ValueError(f"velocity, accel and window must be > 0, got {velocity}, {accel}, "
                         f"{window}")
    if mode is None or distance == 0.0:
        ramp, cruise = trapezoid(distance, velocity, accel)
        return ShapedMove(velocity, accel, 2.0 * ramp + cruise, 0.0)
    best: ShapedMove | None = None
    for v, a in _candidates(distance, velocity, accel, mode.damped_period):
        ramp, cruise = trapezoid(distance, v, a)
        move = ShapedMove(v, a, 2.0 * ramp + cruise, settle_time(mode, distance, v, a, window))
        if best is None or move.total_s < best.total_s - 1e-6:
            best = move
    assert best is not None
    return best


def modes_from_details(vibration: Any) -> dict[str, StructuralMode]:
    """The measured modes of a calibration file's ``details["vibration"]`` (axes recorded as
    not measured, or malformed entries, are left out: those axes move unshaped)."""
    out: dict[str, StructuralMode] = {}
    if not isinstance(vibration, dict):
        return out
    for name, entry in vibration.items():
        if not isinstance(entry, dict) or "not_measured" in entry:
            continue
        try:
            out[str(name)] = StructuralMode(float(entry["frequency_hz"]),
                                            float(entry["damping_ratio"]),
                                            float(entry["gain_s2"]))
        except (KeyError, TypeError, ValueError):
            continue
    return out


def shaping_from(details: Mapping[str, Any], axes: Mapping[str, Any]
                 ) -> tuple[dict[str, StructuralMode], dict[str, float]]:
    """(mode per axis, in-position window per axis) for :class:`controller.cycle.motion.Motion`
    from a calibration's ``details`` and the station's axes (their ``tolerance``: the window
    a wait in position requires)."""
    modes = {n: m for n, m in modes_from_details(details.get("vibration")).items() if n in axes}
    windows = {n: float(getattr(axes[n], "tolerance", 0.001)) for n in modes}
    return modes, windows


def still_windows(still_um: float, still_deg: float, modes: Mapping[str, StructuralMode]
                  ) -> dict[str, float]:
    """Still window per axis with a measured mode (x, y: ``still_um`` um as mm; theta:
    ``still_deg``); an axis whose figure is 0, or z (focus only), gets none."""
    out: dict[str, float] = {}
    for name in modes:
        window = still_um / 1000.0 if name in ("x", "y") else (
            still_deg if name == "theta" else 0.0)
        if window > 0:
            out[name] = window
    return out
