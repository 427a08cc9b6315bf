"""The ringing each axis still carries from the moves commanded to it, predicted from its mode.

The drives report in position once the encoder is inside their window (1 um on the demo
machine). The structure then still rings, decaying with ``exp(-sigma t)``: a frame exposed or a
die released at that moment is off by the ringing's phase, up to the window. A die bonder whose
budget is a few um waits, before an exposure or a release, until the ringing has decayed to a
fraction of that (the *still window*), and it needs no more than that.

:class:`RingingHistory` keeps, per axis with a measured structural mode
(:class:`controller.cycle.shaping.StructuralMode`), the acceleration steps of the trapezoids
commanded (``+a`` at the start, ``-a`` at the cruise, ``-a`` at the deceleration, ``+a`` at
the end; machine seconds) and sums their decaying responses: after the last step the envelope
is

    E(t) = gain * sqrt(1 + c^2) * |sum_k da_k exp(p (t - t_k))|,  p = -sigma + i w_d,

which falls as ``exp(-sigma t)``, so the time it enters a window is closed-form. A one-sided
approach leg and the final leg that starts before the leg's ringing has died are one sum.
Steps older than :data:`FORGET_TIME_CONSTANTS` time constants are dropped. Pure; no clock.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field

from controller.cycle.shaping import StructuralMode, trapezoid

#: a step this many time constants (1 / sigma) old no longer counts
FORGET_TIME_CONSTANTS = 30.0


@dataclass
class RingingHistory:
    """Acceleration steps commanded to one axis, and the ringing they predict."""

    mode: StructuralMode
    #: (machine s, acceleration step in units/s^2)
    steps: list[tuple[float, float]] = field(default_factory=list)

    def add_move(self, start: float, distance: float, velocity: float, accel: float) -> None:
        """A rest-to-rest trapezoid of ``distance`` (units) at ``velocity`` / ``accel`` (the
        rates commanded), starting at machine time ``start`` (s)."""
        if distance == 0.0 or not (velocity > 0 and accel > 0):
            return
        ramp, cruise = trapezoid(distance, velocity, accel)
        a = math.copysign(accel, distance)
        # a step still ahead belonged to a profile this move replaces (or to another clock)
        self.steps = [s for s in self.steps
                      if 0.0 <= start - s[0] < FORGET_TIME_CONSTANTS / self.mode.sigma]
        self.steps += [(start, a), (start + ramp, -a), (start + ramp + cruise, -a),
                       (start + 2.0 * ramp + cruise, a)]

    @property
    def end(self) -> float:
        """Machine time of the last acceleration step (the last profile's end), s."""
        return max((t for t, _ in self.steps), default=-math.inf)

    def envelope(self, t: float) -> float:
        """Envelope of the predicted ringing (units) at machine time ``t`` >= :attr:`end`."""
        if not self.steps:
            return 0.0
        if t < self.end:
            raise ValueError(f"the envelope is predicted after the last profile's end "
                             f"({self.end:.6f} s), not at {t:.6f} s")
        m = self.mode
        p = complex(-m.sigma, 2.0 * math.pi / m.damped_period)
        s = sum(da * cmath.exp(p * (t - tk)) for tk, da in self.steps)
        z = m.damping_ratio
        return m.gain_s2 * math.sqrt(1.0 + z * z / (1.0 - z * z)) * abs(s)

    def still_from(self, window: float) -> float:
        """Machine time (s) from which the predicted ringing stays inside ``window`` (units,
        > 0): the last profile's end, or later by the decay the envelope still needs."""
        if not window > 0:
            raise ValueError(f"the still window must be > 0, got {window}")
        if not self.steps:
            return -math.inf
        end = self.end
        amp = self.envelope(end)
        if amp <= window:
            return end
        return end + math.log(amp / window) / self.mode.sigma
