"""Motion model of one simulated axis: analytic motion profiles and the axis state around them.

Positions are in machine units (mm, or deg for a rotary axis), times in machine seconds from the
injected clock. A profile is a list of constant-jerk segments planned once when a move starts;
position and velocity at any time are evaluated in closed form (no step-by-step integration).

- :func:`move_time` is the duration of a rest-to-rest move (trapezoid, or 7-segment S-curve
  when a jerk limit is given): the benchmark computes motion-limited cycle times from it.
- :class:`Axis` adds limits, homing, alarms and stops. Its coordinate seen by a drive
  (``drive_position``) is the physical position minus an offset: at power-up the drive counter
  reads 0 wherever the axis stands; homing finds the home switch (physical position 0) and
  zeroes the counter there. Soft limits apply only once homed; the hard limits (limit
  switches) always apply, physically.
- Alarms raised while moving (hard limit crossed, following error) are planned as timed events
  and take effect at their exact machine time when :meth:`Axis.update` reaches it.
- Moves started while the axis is moving, stops and quick stops start from the current
  position and velocity and use trapezoidal segments (the jerk limit applies to rest-to-rest
  moves only). A stop while the axis is already stopping at least as hard keeps that stop.
- Every axis keeps a :class:`sim.motion_log.MotionLog` (moves, stops, rests, machine time):
  :meth:`Axis.motion_log`.
- Error models (``physics``, :class:`sim.physics.axis.AxisPhysicsConfig`; none by default):
  servo lag and structural ringing (:mod:`sim.physics.settling`) move the motor away from
  the planned profile, and the drive's encoder sees them; backlash
  (:mod:`sim.physics.backlash`) sits between motor and load, and only the load's position
  (:meth:`Axis.position`, what the world sees) has it. In-position needs the encoder within
  ``in_position_window`` of the command for the last ``in_position_time`` s.
"""

from __future__ import annotations

import bisect
import math
import threading
from dataclasses import dataclass, field
from typing import Any, Literal

from sim.clock import Clock
from sim.motion_log import MotionLog, StopKind
from sim.physics.axis import AxisPhysicsConfig
from sim.physics.backlash import Backlash
from sim.physics.settling import Settling

# alarm codes (the AZ list in drivers/protocol/az_map.py; the CANopen drive maps them)
ALARM_FOLLOWING_ERROR = 0x10
ALARM_HARDWARE_OVERTRAVEL = 0x66
ALARM_SOFTWARE_OVERTRAVEL = 0x67
ALARM_EMERGENCY_STOP = 0x68

_EPS = 1e-12


# --- profiles -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Segment:
    """Constant-jerk piece: from time ``t0`` for ``duration`` s, starting at p0, v0, a0; jerk j."""

    t0: float
    duration: float
    p0: float
    v0: float
    a0: float
    j: float

    def position(self, tau: float) -> float:
        return self.p0 + tau * (self.v0 + tau * (self.a0 / 2.0 + tau * self.j / 6.0))

    def velocity(self, tau: float) -> float:
        return self.v0 + tau * (self.a0 + tau * self.j / 2.0)

    def acceleration(self, tau: float) -> float:
        return self.a0 + self.j * tau

    @property
    def t1(self) -> float:
        return self.t0 + self.duration


class Profile:
    """A planned motion: segments back to back, then rest at ``final`` (velocity 0)."""

    def __init__(self, segments: list[Segment], start: float, final: float, t_start: float):
        self.segments = [s for s in segments if s.duration > 0.0]
        self.start = start
        self.final = final
        self.t_start = t_start
        self._t0s = [s.t0 for s in self.segments]

    @classmethod
    def at_rest(cls, position: float, t: float = 0.0) -> Profile:
        return cls([], position, position, t)

    @property
    def t_end(self) -> float:
        """Machine time the motion ends (the start time for a profile at rest)."""
        return self.segments[-1].t1 if self.segments else self.t_start

    def _segment(self, t: float) -> Segment | None:
        i = bisect.bisect_right(self._t0s, t) - 1
        if i < 0 or t >= self.t_end:
            return None
        return self.segments[i]

    def position(self, t: float) -> float:
        if t <= self.t_start or not self.segments:
            return self.start
        seg = self._segment(t)
        return self.final if seg is None else seg.position(t - seg.t0)

    def velocity(self, t: float) -> float:
        seg = self._segment(t) if t > self.t_start else None
        return 0.0 if seg is None else seg.velocity(t - seg.t0)

    def acceleration(self, t: float) -> float:
        seg = self._segment(t) if t > self.t_start else None
        return 0.0 if seg is None else seg.acceleration(t - seg.t0)

    def is_moving(self, t: float) -> bool:
        return bool(self.segments) and self.t_start <= t < self.t_end

    def crossing_time(self, level: float) -> float | None:
        """First time the position reaches ``level`` while moving, or None (bisection)."""
        for seg in self.segments:
            a, b = seg.position(0.0) - level, seg.position(seg.duration) - level
            if a == 0.0:
                return seg.t0
            if a * b < 0.0:
                lo, hi = 0.0, seg.duration
                for _ in range(80):
                    mid = (lo + hi) / 2.0
                    if (seg.position(mid) - level) * a > 0.0:
                        lo = mid
                    else:
                        hi = mid
                return seg.t0 + hi
        return None


class _Builder:
    """Appends segments while tracking the exact state at the end."""

    def __init__(self, t: float, p: float, v: float) -> None:
        self.t, self.p, self.v, self.a = t, p, v, 0.0
        self.segments: list[Segment] = []

    def add(self, duration: float, a0: float, j: float = 0.0) -> None:
        if duration <= 0.0:
            return
        seg = Segment(self.t, duration, self.p, self.v, a0, j)
        self.segments.append(seg)
        self.t, self.p = seg.t1, seg.position(duration)
        self.v, self.a = seg.velocity(duration), seg.acceleration(duration)


def _check_rates(v: float, a: float, d: float, jerk: float | None = None) -> None:
    for name, value in (("speed", v), ("acceleration", a), ("deceleration", d)):
        if not (value > 0.0 and math.isfinite(value)):
            raise ValueError(f"{name} must be a finite number > 0, got {value}")
    if jerk is not None and not (jerk > 0.0 and math.isfinite(jerk)):
        raise ValueError(f"jerk must be a finite number > 0 or None, got {jerk}")


def _ramp_times(vp: float, a: float, jerk: float | None) -> tuple[float, float]:
    """(jerk phase time, constant-acceleration time) of a 0 -> vp ramp with accel limit a."""
    if jerk is None:
        return 0.0, vp / a
    if vp * jerk >= a * a:
        return a / jerk, vp / a - a / jerk
    return math.sqrt(vp / jerk), 0.0


def _ramp_distance(vp: float, a: float, jerk: float | None) -> float:
    tj, tc = _ramp_times(vp, a, jerk)
    return vp * (2.0 * tj + tc) / 2.0  # the ramp is point-symmetric: mean speed vp/2


def _peak_speed(distance: float, v: float, a: float, d: float, jerk: float | None) -> float:
    if jerk is None:
        return min(v, math.sqrt(2.0 * distance * a * d / (a + d)))
    if _ramp_distance(v, a, jerk) + _ramp_distance(v, d, jerk) <= distance:
        return v
    lo, hi = 0.0, v
    for _ in range(100):
        mid = (lo + hi) / 2.0
        if _ramp_distance(mid, a, jerk) + _ramp_distance(mid, d, jerk) <= distance:
            lo = mid
        else:
            hi = mid
    return lo


def move_time(
    distance: float, v: float, a: float, d: float, jerk: float | None = None
) -> float:
    """Duration (s) of a rest-to-rest move over ``distance`` (units; sign ignored).

    ``v`` speed limit (units/s), ``a``/``d`` acceleration/deceleration limits (units/s^2),
    ``jerk`` (units/s^3) or None for a trapezoid. Raises ValueError for non-positive limits.
    """
    _check_rates(v, a, d, jerk)
    dist = abs(distance)
    if dist == 0.0:
        return 0.0
    vp = _peak_speed(dist, v, a, d, jerk)
    ja, ca = _ramp_times(vp, a, jerk)
    jd, cd = _ramp_times(vp, d, jerk)
    cruise = max(0.0, dist - _ramp_distance(vp, a, jerk) - _ramp_distance(vp, d, jerk)) / vp
    return 2.0 * ja + ca + cruise + 2.0 * jd + cd


def plan_move(
    t0: float, p0: float, p1: float, v: float, a: float, d: float, jerk: float | None = None
) -> Profile:
    """Rest-to-rest move from ``p0`` to ``p1`` starting at machine time ``t0``."""
    _check_rates(v, a, d, jerk)
    dist = abs(p1 - p0)
    if dist == 0.0:
        return Profile.at_rest(p1, t0)
    s = 1.0 if p1 > p0 else -1.0
    vp = _peak_speed(dist, v, a, d, jerk)
    b = _Builder(t0, p0, 0.0)
    ja, ca = _ramp_times(vp, a, jerk)
    jd, cd = _ramp_times(vp, d, jerk)
    ap = ja * jerk if jerk is not None and ja > 0 else a
    dp = jd * jerk if jerk is not None and jd > 0 else d
    if jerk is None:
        b.add(ca, s * a)
    else:
        b.add(ja, 0.0, s * jerk)
        b.add(ca, s * ap)
        b.add(ja, s * ap, -s * jerk)
    cruise = max(0.0, dist - _ramp_distance(vp, a, jerk) - _ramp_distance(vp, d, jerk)) / vp
    b.add(cruise, 0.0)
    if jerk is None:
        b.add(cd, -s * d)
    else:
        b.add(jd, 0.0, -s * jerk)
        b.add(cd, -s * dp)
        b.add(jd, -s * dp, s * jerk)
    return Profile(b.segments, p0, p1, t0)


def plan_stop(t0: float, p0: float, v0: float, d: float) -> Profile:
    """Decelerate from (p0, v0) to rest at ``d`` (units/s^2)."""
    if v0 == 0.0:
        return Profile.at_rest(p0, t0)
    _check_rates(1.0, 1.0, d)
    b = _Builder(t0, p0, v0)
    b.add(abs(v0) / d, -math.copysign(d, v0))
    return Profile(b.segments, p0, b.p, t0)


def plan_from_state(
    t0: float, p0: float, v0: float, p1: float, v: float, a: float, d: float
) -> Profile:
    """Trapezoid from a moving state (p0, v0) to rest at ``p1`` (stops first if it must turn)."""
    _check_rates(v, a, d)
    if abs(v0) < _EPS:
        return plan_move(t0, p0, p1, v, a, d)
    s = 1.0 if p1 >= p0 else -1.0
    stop_dist = v0 * v0 / (2.0 * d)
    if v0 * s < 0.0 or stop_dist > abs(p1 - p0) + 1e-9:
        stop = plan_stop(t0, p0, v0, d)
        rest = plan_move(stop.t_end, stop.final, p1, v, a, d)
        return Profile(stop.segments + rest.segments, p0, p1, t0)
    u0 = abs(v0)
    dist = abs(p1 - p0)
    b = _Builder(t0, p0, v0)
    if u0 > v:  # slow down to the speed limit first
        b.add((u0 - v) / d, -s * d)
        u0 = v
        dist = abs(p1 - b.p)
    # peak speed vp >= u0 with (vp^2 - u0^2)/2a + vp^2/2d = dist
    vp = math.sqrt(max(u0 * u0, (2.0 * dist + u0 * u0 / a) / (1.0 / a + 1.0 / d)))
    vp = min(vp, v)
    b.add((vp - u0) / a, s * a)
    cruise = dist - (vp * vp - u0 * u0) / (2.0 * a) - vp * vp / (2.0 * d)
    b.add(max(0.0, cruise) / vp, 0.0)
    b.add(vp / d, -s * d)
    return Profile(b.segments, p0, p1, t0)


# --- axis -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class AxisConfig:
    """Limits and capabilities of one axis, machine units (mm or deg) and seconds.

    ``start`` is the physical position at power-up; ``home_speed``/``home_accel`` are the
    search move's rates; ``home_latch`` the extra time the final slow approach to the switch
    takes; ``following_window`` the largest command/actual difference before alarm 0x10;
    ``in_position_window`` the IN-POS band, which the encoder must stay inside for
    ``in_position_time`` s (0 = at once); ``jerk`` None for trapezoids.
    """

    name: str
    unit: Literal["mm", "deg"] = "mm"
    soft_min: float = 0.0
    soft_max: float = 300.0
    hard_min: float = -2.0
    hard_max: float = 302.0
    max_speed: float = 400.0
    max_accel: float = 4000.0
    quick_stop_decel: float = 8000.0
    jerk: float | None = None
    home_speed: float = 50.0
    home_accel: float = 1000.0
    home_latch: float = 0.1
    start: float = 0.0
    following_window: float = 0.5
    in_position_window: float = 0.001
    in_position_time: float = 0.0

    def __post_init__(self) -> None:
        if not self.hard_min <= self.soft_min < self.soft_max <= self.hard_max:
            raise ValueError(
                f"axis {self.name}: need hard_min <= soft_min < soft_max <= hard_max"
            )
        if not self.hard_min <= 0.0 <= self.hard_max:
            raise ValueError(f"axis {self.name}: the home switch (0) lies outside the hard limits")
        if not self.hard_min <= self.start <= self.hard_max:
            raise ValueError(f"axis {self.name}: start lies outside the hard limits")
        _check_rates(self.max_speed, self.max_accel, self.quick_stop_decel, self.jerk)
        _check_rates(self.home_speed, self.home_accel, self.home_accel)
        for key in ("home_latch", "following_window", "in_position_window",
                    "in_position_time"):
            if not getattr(self, key) >= 0.0:
                raise ValueError(f"axis {self.name}: {key} must be >= 0")


class AxisError(Exception):
    """Base of the errors an axis command raises."""


class AxisNotReadyError(AxisError, RuntimeError):
    """Raised for a command the axis cannot take now: in alarm, disabled or homing."""


class AxisLimitError(AxisError, ValueError):
    """Raised for a target beyond the hard limits (when homed) or non-positive rates."""


@dataclass
class _Event:
    t: float
    kind: str  # "alarm" or "homed"
    code: int = 0


@dataclass
class AxisStatus:
    """A snapshot for status reports (machine units)."""

    position: float
    velocity: float
    drive_position: float
    command_position: float
    homed: bool
    homing: bool
    enabled: bool
    moving: bool
    alarm: int
    target: float | None = field(default=None)


class Axis:
    """One axis: its command profile, the actual profile, limits, homing and alarms.

    Thread-safe. ``position(t)``/``velocity(t)`` are physical (machine frame) values and take
    a machine time ``t``; commands act at the clock's current time.
    """

    def __init__(self, config: AxisConfig, clock: Clock,
                 physics: AxisPhysicsConfig | None = None) -> None:
        self.config = config
        self.clock = clock
        self.physics = physics if physics is not None else AxisPhysicsConfig()
        self._settling = Settling(self.physics) if self.physics.active else None
        self._backlash = (Backlash(self.physics.backlash, config.start)
                          if self.physics.backlash > 0.0 else None)
        self._window = config.in_position_window
        self._window_time = config.in_position_time
        self._lock = threading.RLock()
        t = clock.now()
        self._command = Profile.at_rest(config.start, t)
        self._actual = self._command
        self._offset = config.start  # physical - drive coordinate
        self._homed = False
        self._homing = False
        self._enabled = True
        self._alarm = 0
        self._alarm_latched_cause: str | None = None
        self._events: list[_Event] = []
        self._target: float | None = None
        self._stopping_decel: float | None = None  # decel of the stop in progress, if any
        self._log = MotionLog()

    # --- state (AxisState protocol for the world) ------------------------------------------
    @property
    def name(self) -> str:
        return self.config.name

    def position(self, t: float) -> float:
        """Actual physical position (units) of the load at machine time ``t``."""
        p = self._actual.position(t)
        if self._backlash is not None:
            p = self._backlash.load(t, p)
        if self._settling is not None:
            p += self._settling.deflection(t, self._actual.velocity(t))
        return p

    def planned_position(self, t: float) -> float:
        """The executed profile's position (units) at ``t``: no ringing, no backlash."""
        return self._actual.position(t)

    def motor_position(self, t: float) -> float:
        """Actual physical position of the motor (what the encoder sees), units."""
        p = self._actual.position(t)
        if self._settling is not None:
            p += self._settling.deflection(t, self._actual.velocity(t))
        return p

    def velocity(self, t: float) -> float:
        """Actual (planned) velocity (units/s) at machine time ``t``."""
        return self._actual.velocity(t)

    def drive_position(self, t: float) -> float:
        """Actual (encoder) position in the drive's coordinate (units)."""
        return self.motor_position(t) - self._offset

    def command_position(self, t: float) -> float:
        """Commanded position in the drive's coordinate (units)."""
        return self._command.position(t) - self._offset

    def is_moving(self, t: float) -> bool:
        return self._actual.is_moving(t) or self._command.is_moving(t)

    def in_position(self, t: float) -> bool:
        """At rest, the encoder within the in-position window of the command now and for
        the last window time."""
        if self.is_moving(t):
            return False
        window = self._window + 1e-9
        if abs(self._command.position(t) - self.motor_position(t)) > window:
            return False
        span = self._window_time
        at_rest_since = max(self._command.t_end, self._actual.t_end)
        if span > 0 and t - span < at_rest_since - 1e-12:
            return False  # not yet at rest for the whole window time
        if self._settling is None or self._settling.envelope(t - span) <= window:
            return True
        step = min(span / 16.0, self._settling.period / 10.0) if span > 0 else 1.0
        n = min(math.ceil(span / step), 400) if span > 0 else 0
        for k in range(n + 1):
            s = t - span * k / n if n else t
            if abs(self._command.position(s) - self.motor_position(s)) > window:
                return False
        return True

    @property
    def in_position_window(self) -> tuple[float, float]:
        """(window, units; time, s) of the in-position check."""
        return (self._window, self._window_time)

    def set_in_position(self, window: float | None = None, time_s: float | None = None) -> None:
        """Change the in-position window (units) and/or its time (s); both must be >= 0."""
        with self._lock:
            for name, value in (("window", window), ("time", time_s)):
                if value is not None and not (value >= 0 and math.isfinite(value)):
                    raise ValueError(f"axis {self.name}: in-position {name} must be >= 0, "
                                     f"got {value}")
            if window is not None:
                self._window = window
            if time_s is not None:
                self._window_time = time_s

    def last_peak_speed(self) -> float:
        """Peak |speed| (units/s) of the latest planned motion (the one running or the last
        one finished)."""
        with self._lock:
            speeds = [abs(v) for seg in self._actual.segments
                      for v in (seg.v0, seg.velocity(seg.duration))]
            return max(speeds, default=0.0)

    def physics_truth(self) -> dict[str, Any]:
        """The axis's error models, exact, for the truth file, with the planned, motor
        (encoder) and load positions now (physical units); the motion log (control endpoint)
        has every move that excited them."""
        t = self.clock.now()
        out: dict[str, Any] = {"in_position_window": self._window,
                               "in_position_time_s": self._window_time,
                               "now": {"t": t, "planned": self._actual.position(t),
                                       "motor": self.motor_position(t),
                                       "load": self.position(t)}}
        if self._settling is not None:
            out["settling"] = self._settling.to_dict()
        if self._backlash is not None:
            out["backlash"] = self._backlash.to_dict()
        return out

    @property
    def homed(self) -> bool:
        return self._homed

    @property
    def homing(self) -> bool:
        return self._homing

    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def alarm(self) -> int:
        """Present alarm code (0 = none)."""
        return self._alarm

    @property
    def target(self) -> float | None:
        """Target of the last move in drive coordinates, or None."""
        return self._target

    def move_time(self, distance: float, speed: float | None = None,
                  accel: float | None = None, decel: float | None = None) -> float:
        """Duration (s) of a rest-to-rest move of ``distance`` units on this axis, at the
        given rates (default: the axis maxima) and the axis's jerk limit."""
        c = self.config
        return move_time(distance, speed or c.max_speed, accel or c.max_accel,
                         decel or accel or c.max_accel, c.jerk)

    def status(self, t: float) -> AxisStatus:
        with self._lock:
            return AxisStatus(
                position=self.position(t),
                velocity=self.velocity(t),
                drive_position=self.drive_position(t),
                command_position=self.command_position(t),
                homed=self._homed,
                homing=self._homing,
                enabled=self._enabled,
                moving=self.is_moving(t),
                alarm=self._alarm,
                target=self._target,
            )

    def motion_log(self, since: float | None = None) -> list[dict[str, Any]]:
        """The motion log up to now (events at machine time >= ``since`` if given)."""
        with self._lock:
            now = self.clock.now()
            self.update(now)
            return self._log.events(now, since)

    # --- time -------------------------------------------------------------------------------
    def update(self, t: float | None = None) -> list[int]:
        """Apply every planned event up to ``t`` (default now); returns alarm codes raised."""
        with self._lock:
            now = self.clock.now() if t is None else t
            raised: list[int] = []
            while self._events and self._events[0].t <= now:
                event = self._events.pop(0)
                self._log.flush(event.t)
                if event.kind == "homed":
                    self._homing = False
                    self._homed = True
                    self._offset = 0.0
                elif event.kind == "alarm":
                    self._raise_alarm(event.code, event.t)
                    raised.append(event.code)
            self._log.flush(now)
            return raised

    # --- commands ---------------------------------------------------------------------------
    def move_to(self, target: float, speed: float, accel: float, decel: float) -> float:
        """Move to ``target`` (drive coordinate, units) now; returns the end time (machine s).

        Raises AxisNotReadyError in alarm, disabled or homing; AxisLimitError for bad rates or
        a target beyond the hard limits once homed. A target beyond the soft limits (homed)
        raises software-overtravel alarm 0x67 at once and does not move.
        """
        with self._lock:
            t = self.clock.now()
            self.update(t)
            self._check_ready("move")
            if not all(x > 0 and math.isfinite(x) for x in (speed, accel, decel)):
                raise AxisLimitError(
                    f"axis {self.name}: speed, accel and decel must be > 0, got "
                    f"{speed}, {accel}, {decel}"
                )
            if not math.isfinite(target):
                raise AxisLimitError(f"axis {self.name}: target must be finite")
            physical = target + self._offset
            c = self.config
            if self._homed and not c.hard_min <= physical <= c.hard_max:
                raise AxisLimitError(
                    f"axis {self.name}: target {target:g} {c.unit} is beyond the hard limits "
                    f"{c.hard_min:g}..{c.hard_max:g}"
                )
            if self._homed and not c.soft_min - 1e-9 <= physical <= c.soft_max + 1e-9:
                self._raise_alarm(ALARM_SOFTWARE_OVERTRAVEL, t)
                return t
            self._target = target
            self._log.move(t, self._actual.position(t), physical, speed)
            return self._start(t, physical, speed, accel, decel, c.jerk)

    def home(self, speed: float | None = None, accel: float | None = None) -> float:
        """Start the return-to-home search (default rates: the config's home_speed and
        home_accel); HOME-END (``homed``) comes when it ends. Returns that time."""
        with self._lock:
            t = self.clock.now()
            self.update(t)
            self._check_ready("home", allow_homing=True)
            c = self.config
            v, a = speed or c.home_speed, accel or c.home_accel
            if not (v > 0 and a > 0 and math.isfinite(v) and math.isfinite(a)):
                raise AxisLimitError(f"axis {self.name}: homing speed and accel must be > 0")
            self._homing = True
            self._homed = False
            self._target = 0.0
            self._log.move(t, self._actual.position(t), 0.0, v, "home")
            end = self._start(t, 0.0, v, a, a, None)
            self._events = [e for e in self._events if e.kind != "homed"]
            self._push(_Event(end + c.home_latch, "homed"))
            return end + c.home_latch

    def stop(self, decel: float | None = None, detail: str = "stop") -> None:
        """Decelerate to rest now (``decel`` default: the axis's max acceleration)."""
        with self._lock:
            t = self.clock.now()
            self.update(t)
            self._stop_at(t, decel or self.config.max_accel, "stop", detail)

    def quick_stop(self, decel: float | None = None, detail: str = "quick stop") -> None:
        """Decelerate to rest at ``decel`` (default: the quick-stop deceleration)."""
        with self._lock:
            t = self.clock.now()
            self.update(t)
            self._stop_at(t, decel or self.config.quick_stop_decel, "quick_stop", detail)

    def enable(self) -> None:
        with self._lock:
            self._enabled = True

    def disable(self) -> None:
        """De-energise: the axis quick-stops and holds no torque (stays where it stops)."""
        with self._lock:
            self.quick_stop(detail="disabled")
            self._enabled = False

    def raise_alarm(self, code: int, cause: StopKind = "alarm", detail: str = "") -> None:
        """Alarm from outside (fault injection, e-stop, a communication watchdog with
        ``cause`` "watchdog"): quick stop now at the quick-stop deceleration."""
        with self._lock:
            t = self.clock.now()
            self.update(t)
            self._raise_alarm(code, t, cause, detail)

    def reset_alarm(self) -> bool:
        """Clear the alarm; True if cleared (False while still in alarm, e.g. e-stop held)."""
        with self._lock:
            self.update()
            if self._alarm == ALARM_EMERGENCY_STOP and self._alarm_latched_cause == "held":
                return False
            self._alarm = 0
            self._alarm_latched_cause = None
            return True

    def hold_estop(self, held: bool) -> None:
        """E-stop input: while held the axis is in alarm 0x68 and cannot be reset."""
        with self._lock:
            if held:
                if self._alarm != ALARM_EMERGENCY_STOP:
                    self.raise_alarm(ALARM_EMERGENCY_STOP)
                self._alarm_latched_cause = "held"
            elif self._alarm_latched_cause == "held":
                self._alarm_latched_cause = None

    # --- internals --------------------------------------------------------------------------
    def _check_ready(self, what: str, allow_homing: bool = False) -> None:
        if self._alarm:
            raise AxisNotReadyError(f"axis {self.name}: cannot {what} in alarm 0x{self._alarm:02X}")
        if not self._enabled:
            raise AxisNotReadyError(f"axis {self.name}: cannot {what} while disabled")
        if self._homing and not allow_homing:
            raise AxisNotReadyError(f"axis {self.name}: cannot {what} while homing")

    def _push(self, event: _Event) -> None:
        self._events.append(event)
        self._events.sort(key=lambda e: e.t)

    def _start(
        self, t: float, physical: float, v: float, a: float, d: float, jerk: float | None
    ) -> float:
        p0, v0 = self._actual.position(t), self._actual.velocity(t)
        if abs(v0) > _EPS:
            command = plan_from_state(t, p0, v0, physical, v, a, d)
        else:
            command = plan_move(t, p0, physical, v, a, d, jerk)
        c = self.config
        va, aa, da = min(v, c.max_speed), min(a, c.max_accel), min(d, c.max_accel)
        if (va, aa, da) == (v, a, d):
            actual = command
        elif abs(v0) > _EPS:
            actual = plan_from_state(t, p0, v0, physical, va, aa, da)
        else:
            actual = plan_move(t, p0, physical, va, aa, da, jerk)
        self._events = [e for e in self._events if e.kind != "alarm"]
        if not self._homing:
            self._events = [e for e in self._events if e.kind != "homed"]
        self._command, self._actual = command, actual
        self._replan(t, p0)
        self._stopping_decel = None
        self._log.cancel_rest()
        self._log.expect_rest(max(command.t_end, actual.t_end), actual.final)
        if actual is not command:
            t_fe = _first_deviation(command, actual, c.following_window)
            if t_fe is not None:
                self._push(_Event(t_fe, "alarm", ALARM_FOLLOWING_ERROR))
        limit = c.hard_max if physical > p0 else c.hard_min
        crossing = actual.crossing_time(limit)
        if crossing is not None and physical != limit:
            self._push(_Event(crossing, "alarm", ALARM_HARDWARE_OVERTRAVEL))
        return max(command.t_end, actual.t_end)

    def _stop_at(self, t: float, decel: float, kind: StopKind, detail: str) -> None:
        self._events = []
        self._homing = False
        moving = self.is_moving(t)
        if moving and self._stopping_decel is not None and decel <= self._stopping_decel:
            return  # already stopping at least this hard: that stop goes on
        p, v = self._actual.position(t), self._actual.velocity(t)
        self._actual = plan_stop(t, p, v, decel)
        self._command = self._actual
        self._replan(t, p)
        if not moving:
            self._stopping_decel = None
            return
        self._stopping_decel = decel
        self._log.stop(t, kind, detail, p, v)
        self._log.cancel_rest()
        self._log.expect_rest(self._actual.t_end, self._actual.final)

    def _replan(self, t: float, planned_now: float) -> None:
        """Tell the error models the axis follows a new planned profile from ``t``."""
        if self._backlash is not None:
            self._backlash.replan(t, planned_now, self._actual.segments)
        if self._settling is not None:
            self._settling.replan(t, self._actual.segments)

    def _raise_alarm(self, code: int, t: float, cause: StopKind = "alarm",
                     detail: str = "") -> None:
        if not self._alarm:
            self._alarm = code
        self._stop_at(t, self.config.quick_stop_decel, cause, detail or f"alarm 0x{code:02X}")


def _first_deviation(command: Profile, actual: Profile, window: float) -> float | None:
    """First time |command - actual| exceeds ``window`` (sampled at 1/4000 of the move)."""
    t0 = command.t_start
    t1 = max(command.t_end, actual.t_end)
    steps = 4000
    for i in range(1, steps + 1):
        t = t0 + (t1 - t0) * i / steps
        if abs(command.position(t) - actual.position(t)) > window:
            return t
    return None
