"""Coordinated moves for the cycle, with a ledger of the motion-limited time they allow.

The cycle moves axes by name ("x", "y", "z", "theta"); this module turns a dict of targets into
one ``drivers.axis.move_together`` call (checked first, nothing sent if any axis refuses) and
waits for all of them with one timeout. For each move it also books the time the trapezoid
profile allows (the slowest axis of the move, machine seconds) so that the report can compare
the actual cycle time with the motion-limited one (issue 7).

Every move can be interrupted at once: :attr:`Motion.cancel` is a ``threading.Event`` that the
station's stop listener (:mod:`controller.station.motion_stop`) sets when the state leaves
Execute, right after it has stopped the drives. A wait in progress then raises
:class:`controller.cycle.model.CycleInterrupted`, and no new move starts until the event is
cleared (on the way back to Execute). :meth:`Motion.halt` quick-stops the axes of the last move
(the cycle calls it when a step fails while they may still be moving).

Settle-aware: a wait ends when the drives report in-position inside their window (AZ IN-POS,
CiA 402 target reached with 0x6067/0x6068), never after a fixed dwell. The time a wait took
beyond the move's profile time (the settling the window required, plus status latency) is
booked per label as ``settle:<label>`` (machine s, with :attr:`Motion.time_scale`): the time
from the later of the profile's end and the start of the wait until the wait ended.

Each move also books a count under ``moves:<label>:<axes>`` (``<axes>`` the moved axes joined
by ``+``, e.g. ``moves:move_to_site:theta+x+y``), so a benchmark can add per move the drives'
configured in-position time to the profile time (the physics-limited cycle,
:mod:`benchmarks.e2e`). Keys with a ``:`` are not profile seconds (:func:`profile_seconds`).

Backlash (:mod:`controller.cycle.backlash`): with a :attr:`Motion.backlash` plan a move may
first go to a one-sided approach point (for its profile time, inside :meth:`Motion.start`,
then the final leg starts without waiting for in-position), or have the
measured play added in its direction; :meth:`Motion.position` then reports the load position.

Vibration shaping (:mod:`controller.cycle.shaping`): an axis with a measured structural mode
in :attr:`Motion.modes` gets, per move, the velocity and acceleration (within its profile's
limits) that minimise profile time plus the predicted ringing into its window
(:attr:`Motion.windows`); the ledger books the profile time of what was commanded, and under
``limit:<label>`` the time the drives' own trapezoids at the limits would have taken.
:attr:`Motion.shaping` False commands the drives' own trapezoids.

Soft landing: :meth:`Motion.touch_down` moves an axis fast to a height short of its target and
the rest at a capped speed (``speeds`` of :meth:`Motion.start`: a per-move velocity cap, booked
as the limit of that leg).

Still moves (:mod:`controller.cycle.ringing`): a move that ends in an exposure (``still=True``)
is shaped into, and waited out until, the axes' *still windows* (:attr:`Motion.still_windows`,
smaller than the in-position window): after the drives report in position the wait goes on
until the ringing predicted from every measured mode and every move commanded since is inside
it. :meth:`Motion.wait_still` does the same for a release. The time is booked with the settle
(``settle:<label>``) and on its own under ``still:<label>`` (machine s). An axis without a
measured mode or a still window waits for its in-position window only.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from controller.cycle.backlash import BacklashPlan
from controller.cycle.model import CycleInterrupted
from controller.cycle.ringing import RingingHistory
from controller.cycle.shaping import StructuralMode, shape
from drivers.axis import move_together, wait_all
from drivers.errors import DriverError, MotionCancelled, MotionTimeout

log = logging.getLogger(__name__)


class AxisLike(Protocol):
    """The part of ``drivers.axis.Axis`` the cycle uses (positions in mm or deg)."""

    name: str

    def move_to(
        self, position: float, velocity: float | None = None, accel: float | None = None
    ) -> None: ...

    def wait_in_position(self, timeout: float, cancel: threading.Event | None = None
                         ) -> None: ...

    def quick_stop(self) -> None: ...

    @property
    def position(self) -> float: ...


@dataclass(frozen=True)
class AxisProfile:
    """Trapezoid limits of one axis: ``velocity`` (mm/s or deg/s), ``accel`` (per s^2)."""

    velocity: float
    accel: float

    def move_time(self, distance: float) -> float:
        """Machine seconds a trapezoid (or triangle) profile needs for ``distance``."""
        d = abs(distance)
        if d == 0.0:
            return 0.0
        v, a = self.velocity, self.accel
        if d >= v * v / a:
            return d / v + v / a
        return 2.0 * math.sqrt(d / a)


@dataclass
class MotionLedger:
    """Profile-limited time of the moves made, per label (machine s)."""

    seconds: dict[str, float] = field(default_factory=dict)

    def book(self, label: str, seconds: float) -> None:
        self.seconds[label] = self.seconds.get(label, 0.0) + seconds

    def book_move(self, label: str, axes: Iterable[str]) -> None:
        """Count one move of ``axes`` under ``moves:<label>:<axes sorted, joined by +>``."""
        key = f"moves:{label}:{'+'.join(sorted(axes))}"
        self.seconds[key] = self.seconds.get(key, 0.0) + 1.0

    def book_limit(self, label: str, seconds: float) -> None:
        """The time the drives' own trapezoids at the profile limits would take (machine s):
        a shaped move commands a longer profile than that."""
        key = f"limit:{label}"
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds

    def book_settle(self, label: str, seconds: float) -> None:
        key = f"settle:{label}"
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds

    def book_still(self, label: str, seconds: float) -> None:
        """Machine s waited beyond in-position for the predicted ringing to be still."""
        key = f"still:{label}"
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds

    def take(self) -> dict[str, float]:
        """Return the booked times and start a new ledger."""
        out, self.seconds = self.seconds, {}
        return out


class Motion:
    """Start and finish coordinated moves of named axes.

    ``move_together`` and ``wait_all`` default to the drivers' functions; tests may pass
    their own. ``profiles`` give the motion-limited time booked in :attr:`ledger` (axes without
    a profile book nothing).
    """

    def __init__(
        self,
        axes: Mapping[str, AxisLike],
        profiles: Mapping[str, AxisProfile],
        move_together: Callable[[Mapping[Any, float], Mapping[Any, tuple[float, float]]],
                                None] | None = None,
        wait_all: Callable[..., None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        time_scale: float = 1.0,
        backlash: BacklashPlan | None = None,
        approach_timeout: float = 10.0,
    ) -> None:
        self.axes = dict(axes)
        self.profiles = dict(profiles)
        self._move_together = move_together or _move_together
        self._wait_all = wait_all or _wait_all
        self.ledger = MotionLedger()
        self.cancel = threading.Event()
        self._moving: list[str] = []
        self._label = ""
        self.clock = clock
        self.time_scale = time_scale  # machine s per wall s (the simulator's; 1 on a machine)
        self.backlash = backlash
        self.approach_timeout = approach_timeout  # wall s for a one-sided approach leg
        self._started = 0.0
        self._profile = 0.0
        #: measured structural mode per axis name; in-position window per axis (units)
        self.modes: dict[str, StructuralMode] = {}
        self.windows: dict[str, float] = {}
        self.shaping = True  # shape the moves of the axes with a mode
        #: window (units) the predicted ringing must be inside before an exposure or release
        self.still_windows: dict[str, float] = {}
        self._ringing: dict[str, RingingHistory] = {}
        self._still = False
        #: waits ``s`` wall seconds, True when :attr:`cancel` was set (tests give a fake clock's)
        self.pause: Callable[[float], bool] = self.cancel.wait

    def position(self, name: str) -> float:
        """Where axis ``name`` is (mm or deg): the drive's reading, corrected for the play of a
        backlash-compensated axis."""
        raw = self.axes[name].position
        return raw if self.backlash is None else self.backlash.load_position(name, raw)

    def _plan(self, moves: Mapping[str, float], start: Mapping[str, float], label: str,
              still: bool, speeds: Mapping[str, float] | None = None
              ) -> tuple[dict[Any, tuple[float, float]], float]:
        """Per-axis (velocity, accel) of the shaped or speed-capped axes and the move's profile
        time (the slowest axis, machine s); books the unshaped limit time under
        ``limit:<label>``. A ``still`` move is shaped into the still window of the axes that
        have one; ``speeds`` caps an axis's velocity for this move (the cap is a limit too)."""
        rates: dict[Any, tuple[float, float]] = {}
        longest = fastest = 0.0
        for name, target in moves.items():
            profile = self.profiles.get(name)
            cap = (speeds or {}).get(name)
            if profile is None:
                if cap is not None:
                    raise ValueError(f"{label}: axis {name} has no profile to cap at {cap:g}")
                continue
            if cap is not None:
                if not cap > 0.0:
                    raise ValueError(f"{label}: speed cap of {name} must be > 0, got {cap:g}")
                profile = AxisProfile(min(profile.velocity, cap), profile.accel)
            distance = target - start[name]
            fastest = max(fastest, profile.move_time(distance))
            mode = self.modes.get(name) if self.shaping else None
            if mode is None:
                longest = max(longest, profile.move_time(distance))
                if cap is not None:
                    rates[self.axes[name]] = (profile.velocity, profile.accel)
                continue
            window = self.windows.get(name, 0.001)
            if still and name in self.still_windows:
                window = min(window, self.still_windows[name])
            shaped = shape(distance, profile.velocity, profile.accel, mode, window)
            rates[self.axes[name]] = (shaped.velocity, shaped.accel)
            longest = max(longest, shaped.profile_s)
        self.ledger.book_limit(label, fastest)
        return rates, longest

    def _command(self, moves: Mapping[str, float], start: Mapping[str, float],
                 rates: Mapping[Any, tuple[float, float]], label: str) -> None:
        """Send one coordinated move and add its acceleration steps to each moded axis's
        ringing history (the drives' own limits for an unshaped axis). A send overtaken by a
        stop (the drivers' MotionCancelled: a Hold landed between the check of :attr:`cancel`
        and the drive's turn on its link) is the interruption it stands for."""
        try:
            self._move_together({self.axes[n]: t for n, t in moves.items()}, rates)
        except MotionCancelled as exc:
            raise CycleInterrupted(label) from exc
        now = self.clock() * self.time_scale
        for name, target in moves.items():
            mode, profile = self.modes.get(name), self.profiles.get(name)
            if mode is None or profile is None:
                continue
            history = self._ringing.get(name)
            if history is None or history.mode != mode:
                history = self._ringing[name] = RingingHistory(mode)
            v, a = rates.get(self.axes[name], (profile.velocity, profile.accel))
            history.add_move(now, target - start[name], v, a)

    def start(self, targets: Mapping[str, float], label: str, still: bool = False,
              speeds: Mapping[str, float] | None = None) -> None:
        """Start moving every named axis to its target together (returns once accepted);
        ``still``: the move ends in an exposure (see the module docstring); ``speeds``: a
        velocity cap per axis for this move (units/s), e.g. a soft landing.

        Raises CycleInterrupted, sending nothing, while :attr:`cancel` is set, and when a stop
        overtakes the send."""
        if self.cancel.is_set():
            raise CycleInterrupted(label)
        moves = {n: float(t) for n, t in targets.items()}
        here = {n: self.axes[n].position for n in moves}
        if self.backlash is not None:
            first, moves = self.backlash.approach(moves, here)
            if first is not None:  # the one-sided approach leg
                rates, leg = self._plan(first, here, label, still=False)
                self._moving, self._label = list(first), label
                self._command(first, here, rates, label)
                self.ledger.book(label, leg)
                self.ledger.book_move(label, first)
                # the final leg goes up from the leg's target once its profile has ended: the
                # frame's ringing after the leg decays during it (waiting for in-position first
                # cost a second settle); the drives take the new target at once, and one still
                # decelerating down just reverses, so the last motion is + either way
                if self.pause(min(leg / self.time_scale, self.approach_timeout)):
                    raise CycleInterrupted(label)
                here = {n: first[n] for n in first} | {n: here[n] for n in moves
                                                       if n not in first}
        rates, profile_time = self._plan(moves, here, label, still, speeds)
        self._moving, self._label, self._still = list(moves), label, still
        self._command(moves, here, rates, label)
        self.ledger.book(label, profile_time)
        self.ledger.book_move(label, moves)
        self._started, self._profile = self.clock(), profile_time

    def wait(self, timeout: float) -> None:
        """Wait until the axes of the last :meth:`start` are in position (``timeout`` s);
        CycleInterrupted as soon as :attr:`cancel` is set."""
        names = self._moving
        if names:
            waited = self.clock()
            try:
                self._wait_all([self.axes[n] for n in names], timeout, cancel=self.cancel)
            except MotionCancelled as exc:
                raise CycleInterrupted(self._label) from exc
            if self._still:
                self._wait_still(names, self._label, timeout - (self.clock() - waited))
            # only the part of the wait after the profile's end counts (vision work done while
            # the axes moved is not settling)
            profile_end = self._started + self._profile / self.time_scale
            settle = (self.clock() - max(waited, profile_end)) * self.time_scale
            self.ledger.book_settle(self._label, max(0.0, settle))
        self._moving = []

    def wait_still(self, names: Iterable[str], label: str, timeout: float) -> float:
        """Wait until the predicted ringing of each named axis with a mode and a still window
        is inside that window (before a release); returns the machine s waited after the last
        move's profile ended (booked under ``still:<label>`` and with the settle).

        MotionTimeout if that is more than ``timeout`` (wall s) away, after waiting it out;
        CycleInterrupted as soon as :attr:`cancel` is set."""
        waited = self._wait_still(names, label, timeout)
        self.ledger.book_settle(label, waited)
        return waited

    def _wait_still(self, names: Iterable[str], label: str, timeout: float) -> float:
        """:meth:`wait_still` without booking the settle (a still move's wait books it)."""
        start = self.clock()
        still_from = -math.inf
        slowest = ""
        for name in names:
            history, window = self._ringing.get(name), self.still_windows.get(name)
            if history is None or not window:
                continue
            t = history.still_from(window)
            if t > still_from:
                still_from, slowest = t, name
        wall = max(0.0, still_from / self.time_scale - start)
        if wall > 0.0:
            if self.pause(min(wall, max(timeout, 0.0))):
                raise CycleInterrupted(label)
            if wall > timeout:
                raise MotionTimeout(
                    f"{label}: the predicted ringing of {slowest} stays outside its still "
                    f"window ({self.still_windows[slowest]:g}) for {wall:.3f} s, longer than "
                    f"the {max(timeout, 0.0):.3f} s left")
        # like the settle, only the part after the last profile's end is booked
        waited = (self.clock() - max(start, self._started + self._profile / self.time_scale)
                  ) * self.time_scale
        self.ledger.book_still(label, max(0.0, waited))
        return max(0.0, waited)

    def move(self, targets: Mapping[str, float], label: str, timeout: float,
             still: bool = False) -> None:
        """Start a move and wait for it (``still``: see :meth:`start`)."""
        self.start(targets, label, still)
        self.wait(timeout)

    def touch_down(self, name: str, target: float, height: float, speed: float, label: str,
                   timeout: float) -> None:
        """Move axis ``name`` to ``target`` with the last ``height`` (units) at ``speed``
        (units/s) at most: a soft landing (a die's place slip grows with the speed it lands
        at). The fast leg to ``height`` short of the target is not waited out: the slow leg
        starts when the fast leg's profile ends, as the one-sided approach's final leg does.
        ``height`` 0: one move at the profile's limits. Waits ``timeout`` s for the end."""
        if height <= 0.0:
            self.move({name: target}, label, timeout)
            return
        if name not in self.profiles or not speed > 0.0:
            raise ValueError(f"{label}: a soft landing of {name} needs an axis profile and a "
                             f"speed > 0 (got {speed:g}); nothing was sent")
        here = self.axes[name].position
        if abs(here - target) > height:
            self.start({name: target + math.copysign(height, here - target)}, label)
            if self.pause(min(self._profile / self.time_scale, self.approach_timeout)):
                raise CycleInterrupted(label)
        self.start({name: target}, label, speeds={name: speed})
        self.wait(timeout)

    def halt(self) -> list[str]:
        """Quick-stop the axes of the last move that is not known to be finished; returns
        one line per axis that could not be stopped (each is tried)."""
        names, self._moving = self._moving, []
        failed = []
        for name in names:
            try:
                self.axes[name].quick_stop()
            except DriverError as exc:
                log.warning("halt %s: %s", name, exc)
                failed.append(f"{name}: {type(exc).__name__}: {exc}")
        return failed


def profile_seconds(motion_times: Mapping[str, float]) -> float:
    """Sum of the profile times in a unit's motion ledger (machine s): the keys without a
    ``:`` (``settle:``, ``moves:``, ``cpu:`` keys are other quantities)."""
    return sum(float(v) for k, v in motion_times.items() if ":" not in str(k))


def _move_together(targets: Mapping[Any, float],
                   rates: Mapping[Any, tuple[float, float]]) -> None:
    move_together(targets, rates=rates)


def _wait_all(axes: Iterable[Any], timeout: float, cancel: threading.Event | None = None
              ) -> None:
    wait_all(list(axes), timeout, cancel=cancel)
