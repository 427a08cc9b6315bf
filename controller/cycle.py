"""The pick-then-place cycle: one unit (a die and a site) as a sequence of steps.

Each step is an object of its own with a name and its own timeout (wall seconds):

==================  ======================================================================
step                what it does
==================  ======================================================================
move_to_die         top camera over the die's mapped position (X, Y together)
locate_die          grab, LI-GHT locate, ink check -> pose, or "skipped_bad" / "missing"
move_to_pick        nozzle tip over the die centre, theta set to the die angle (X, Y, theta)
pick                descend, vacuum on, verify vacuum, rise, verify the die is held
measure_on_nozzle   optional: die over the up-looking camera, ``measure_component``, correct
move_to_site        top camera over the site (theta pre-turned), check the die is still held
locate_site         grab, ``locate_cross`` -> site pose
move_to_place       tip over the corrected pose: X, Y, theta together; check vacuum
place               descend, vacuum off (release), blow off, rise
verify              top camera over the placed die, grab; the locate runs while the next
                    move is under way (deferred), giving the post-place offset
==================  ======================================================================

Geometry: with the die at machine pose D (angle a) picked with the nozzle at theta_p, the die
sits in the nozzle frame at o = R(-theta_p) (D - tip) with relative angle r = a - theta_p. To lay
it on a site S (angle s) the nozzle turns to theta = s - r and the tip goes to S - R(theta) o;
``calibration.head_for_tip_at`` turns that into axis positions (run-out compensated).

Overlap of vision with motion: X, Y and theta move together; theta is pre-turned on the long
move to the site; the post-place verify image is analysed while the gantry already moves to the
next die. Everything else needs the previous result before the axes may move.

Faults are raised as :class:`CycleError` with a fault class (the keys of the fault policy) and
a source (axis, die, site); the operation loop applies the policy. Nothing here sleeps except
the vacuum poll and the blow-off pulse; every wait has a timeout.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from controller.die_vision import DieModel, square_pose, wrap180
from controller.motion import Motion

# fault classes raised by the cycle (keys of the fault policy)
NO_VACUUM = "no_vacuum"  # no vacuum after pick: the die did not seal
VACUUM_LOST = "vacuum_lost"  # vacuum lost with a die in the air: dropped
CAMERA = "camera_frame_loss"  # no frame / black frame after the in-step retries
CROSS_NOT_FOUND = "cross_not_found"
DRIVE_ALARM = "drive_alarm"
COMMUNICATION = "communication"
INTERLOCK = "interlock"
STEP_TIMEOUT = "step_timeout"
DRIVER = "driver"
SEQUENCE = "sequence"  # a step ran without what an earlier step gives (resume bug)

# outcomes that end a unit
PLACED = "placed"
SKIPPED_BAD = "skipped_bad"
MISSING = "missing"
DROPPED = "dropped"
PICK_FAILED = "pick_failed"

STEP_NAMES: tuple[str, ...] = (
    "move_to_die",
    "locate_die",
    "move_to_pick",
    "pick",
    "measure_on_nozzle",
    "move_to_site",
    "locate_site",
    "move_to_place",
    "place",
    "verify",
)


class CycleError(Exception):
    """A step failed. ``fault_class`` keys the fault policy; ``source`` names axis/die/site."""

    def __init__(
        self,
        fault_class: str,
        message: str,
        step: str,
        source: Mapping[str, Any] | None = None,
        outcome: str | None = None,
    ) -> None:
        super().__init__(message)
        self.fault_class = fault_class
        self.step = step
        self.source = dict(source or {})
        self.outcome = outcome  # what the fault made of the unit, if decided (e.g. "dropped")


class StepTimeoutError(TimeoutError):
    """A step ran past its own timeout."""


class IoLike(Protocol):
    def set_vacuum(self, on: bool) -> None: ...

    def set_blow(self, on: bool) -> None: ...

    def vacuum_kpa(self) -> float: ...


class FrameLike(Protocol):
    image: np.ndarray


class CameraLike(Protocol):
    def grab(self, timeout: float = 2.0) -> Any: ...


class CalibrationLike(Protocol):
    def top_point(
        self, u: float, v: float, head_x: float, head_y: float
    ) -> tuple[float, float]: ...
    def top_angle(self, image_angle: float) -> float: ...
    def bottom_point(self, u: float, v: float) -> tuple[float, float]: ...
    def bottom_angle(self, image_angle: float) -> float: ...
    def head_for_camera_at(self, x: float, y: float) -> tuple[float, float]: ...
    def head_for_tip_at(self, x: float, y: float, theta: float) -> tuple[float, float]: ...
    def tip_position(self, head_x: float, head_y: float, theta: float) -> tuple[float, float]: ...


@dataclass(frozen=True)
class Pose:
    """Machine pose: x, y mm, angle deg CCW seen from above."""

    x: float
    y: float
    angle: float

    def to_dict(self) -> dict[str, float]:
        return {"x": self.x, "y": self.y, "angle": self.angle}


@dataclass(frozen=True)
class DieTarget:
    """A die of the wafer map with its mapped (approximate) machine position, mm."""

    die_id: str
    row: int
    col: int
    x: float
    y: float


@dataclass(frozen=True)
class SiteTarget:
    """A substrate site with its nominal machine position, mm."""

    site_id: str
    strip: int
    index: int
    x: float
    y: float


@dataclass
class UnitState:
    """What the cycle knows about one unit so far (all journaled)."""

    die: DieTarget
    site: SiteTarget
    die_pose: Pose | None = None
    score: float | None = None
    pick_theta: float | None = None
    nozzle_offset: tuple[float, float, float] | None = None  # ox, oy mm (nozzle frame), r deg
    nozzle_measured: bool = False
    site_pose: Pose | None = None
    place_target: tuple[float, float, float] | None = None  # head x, y mm, theta deg
    post_place: tuple[float, float, float] | None = None  # dx um, dy um, dangle deg
    outcome: str | None = None
    released: bool = False  # vacuum was switched off at place height (the die left the nozzle)
    unit_id: int | None = None  # journal row
    step_times: dict[str, float] = field(default_factory=dict)
    motion_times: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "die_id": self.die.die_id,
            "row": self.die.row,
            "col": self.die.col,
            "site_id": self.site.site_id,
            "die_pose": self.die_pose.to_dict() if self.die_pose else None,
            "score": self.score,
            "pick_theta": self.pick_theta,
            "nozzle_offset": list(self.nozzle_offset) if self.nozzle_offset else None,
            "nozzle_measured": self.nozzle_measured,
            "site_pose": self.site_pose.to_dict() if self.site_pose else None,
            "place_target": list(self.place_target) if self.place_target else None,
            "post_place": list(self.post_place) if self.post_place else None,
            "outcome": self.outcome,
            "step_times": dict(self.step_times),
            "motion_times": dict(self.motion_times),
        }


@dataclass(frozen=True)
class CycleSettings:
    """Heights (mm), vacuum thresholds (kPa), timings (wall s) and search limits of the cycle."""

    z_travel: float = -0.5  # must be at or above the safe height (-1.0 by default)
    z_pick: float = -8.0
    z_place: float = -8.0
    vacuum_sealed_kpa: float = 40.0  # a die on the nozzle reads ~60, an open nozzle ~15
    vacuum_timeout: float = 1.0
    blow_s: float = 0.005
    poll_s: float = 0.001
    camera_retries: int = 2
    grab_timeout: float = 2.0
    overlap: bool = True  # start the nozzle move while a frame is analysed (then correct)
    search_radius_mm: float = 0.35
    cross_reach_mm: float = 0.7  # half-size of the window searched for the cross (arms + slack)
    pixel_mm: float = 0.005  # nominal top-camera pixel size, for the search radius
    bottom_die_px: float = 180.0  # die side in up-looking camera pixels (nominal)
    timeouts: Mapping[str, float] = field(default_factory=dict)
    default_timeout: float = 10.0

    def timeout(self, step: str) -> float:
        return float(self.timeouts.get(step, self.default_timeout))


class CycleObserver(Protocol):
    """Hooks for the journal and the live display; ``step_started`` runs before the step acts."""

    def step_started(self, unit: UnitState, step: str) -> None: ...

    def step_done(self, unit: UnitState, step: str, seconds: float) -> None: ...

    def unit_verified(self, unit: UnitState) -> None: ...


class NullObserver:
    def step_started(self, unit: UnitState, step: str) -> None:
        pass

    def step_done(self, unit: UnitState, step: str, seconds: float) -> None:
        pass

    def unit_verified(self, unit: UnitState) -> None:
        pass


@dataclass
class NozzleReference:
    """Up-looking camera reference taught at job start: image + the die's pixel pose in it."""

    image: np.ndarray
    u: float
    v: float
    angle: float
    #: pick estimate minus up-looking reading for the reference die (nozzle frame mm, deg)
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)


class Deadline:
    """Remaining time of one step; ``remaining()`` raises StepTimeoutError once it is used up."""

    def __init__(self, clock: Callable[[], float], seconds: float, step: str) -> None:
        self._clock = clock
        self._end = clock() + seconds
        self._step = step
        self._seconds = seconds

    def remaining(self) -> float:
        left = self._end - self._clock()
        if left <= 0:
            raise StepTimeoutError(
                f"step {self._step} took longer than its {self._seconds:g} s timeout"
            )
        return left


@dataclass
class CycleContext:
    """Everything the steps act on."""

    motion: Motion
    io: IoLike
    top: CameraLike
    calibration: CalibrationLike
    die_model: DieModel
    settings: CycleSettings
    locate_cross: Callable[[np.ndarray], Any]
    clock: Callable[[], float]
    sleep: Callable[[float], None]
    bottom: CameraLike | None = None
    bottom_axis: tuple[float, float] | None = None  # machine xy of the up-looking camera
    nozzle_reference: NozzleReference | None = None
    measure_component: Callable[[np.ndarray, np.ndarray], Any] | None = None
    observer: CycleObserver = field(default_factory=NullObserver)
    pending: list[Callable[[], None]] = field(default_factory=list)
    #: faults the steps absorbed themselves (e.g. a lost frame grabbed again):
    #: (fault class, message, source); the operation loop journals and clears them
    incidents: list[tuple[str, str, dict[str, Any]]] = field(default_factory=list)

    def flush_pending(self) -> None:
        """Run deferred vision work (called while the axes move)."""
        work, self.pending = self.pending, []
        for job in work:
            job()

    def head(self) -> tuple[float, float]:
        return self.motion.position("x"), self.motion.position("y")

    def grab(self, camera: CameraLike, deadline: Deadline, step: str, what: str) -> np.ndarray:
        """One usable frame, retrying lost or black frames ``camera_retries`` times."""
        last: Exception | None = None
        for _ in range(self.settings.camera_retries + 1):
            timeout = min(self.settings.grab_timeout, deadline.remaining())
            try:
                image = np.asarray(camera.grab(timeout=timeout).image)
            except Exception as exc:
                if _family(exc) not in ("CameraError", "CommunicationTimeout"):
                    raise
                last = exc
                self.incidents.append((CAMERA, f"{what} camera: {exc}; grabbing again",
                                       {"camera": what, "step": step}))
                continue
            if image.size and float(image.max()) > 8.0:
                return image
            last = ValueError("black frame")
            self.incidents.append((CAMERA, f"{what} camera: black frame; grabbing again",
                                   {"camera": what, "step": step}))
        raise CycleError(
            CAMERA, f"{what}: no usable frame after {self.settings.camera_retries + 1} grabs "
            f"({last})", step, {"camera": what},
        ) from last

    def wait_vacuum(self, sealed: bool, deadline: Deadline) -> float:
        """Poll the vacuum sensor until it reads sealed (or not); returns the last kPa."""
        end = self.clock() + min(self.settings.vacuum_timeout, deadline.remaining())
        while True:
            kpa = float(self.io.vacuum_kpa())
            if (kpa >= self.settings.vacuum_sealed_kpa) == sealed or self.clock() >= end:
                return kpa
            self.sleep(self.settings.poll_s)


def _family(exc: BaseException) -> str:
    """The first drivers.errors class name in the exception's MRO ('' if none)."""
    for cls in type(exc).__mro__:
        if cls.__name__ in _DRIVER_FAULTS or cls.__name__ in ("CameraError",):
            return cls.__name__
    return ""


_DRIVER_FAULTS: dict[str, str] = {
    "DriveAlarm": DRIVE_ALARM,
    "MotionTimeout": STEP_TIMEOUT,
    "CommunicationTimeout": COMMUNICATION,
    "ProtocolError": COMMUNICATION,
    "InterlockViolation": INTERLOCK,
    "CameraError": CAMERA,
    "DriverError": DRIVER,
}


def classify(exc: BaseException, step: str, unit: UnitState) -> CycleError:
    """Turn a driver error or step timeout into a CycleError with its source."""
    if isinstance(exc, CycleError):
        return exc
    source: dict[str, Any] = {"die": unit.die.die_id, "site": unit.site.site_id}
    for attr in ("axis", "part", "camera"):
        value = getattr(exc, attr, None)
        if value is not None:
            source[attr] = value
    if isinstance(exc, StepTimeoutError):
        return CycleError(STEP_TIMEOUT, str(exc), step, source)
    for cls in type(exc).__mro__:
        fault_class = _DRIVER_FAULTS.get(cls.__name__)
        if fault_class is not None:
            return CycleError(fault_class, f"{type(exc).__name__}: {exc}", step, source)
    if isinstance(exc, TimeoutError):
        return CycleError(STEP_TIMEOUT, f"{type(exc).__name__}: {exc}", step, source)
    raise exc


def _rot(angle_deg: float, x: float, y: float) -> tuple[float, float]:
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return c * x - s * y, s * x + c * y


def fold90(angle: float) -> float:
    """Angle of a 4-fold symmetric mark folded into (-45, 45]."""
    a = (angle + 45.0) % 90.0 - 45.0
    return 45.0 if a == -45.0 else a


class Step:
    """One state of the cycle; ``run`` returns an outcome that ends the unit, or None."""

    name = ""

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> str | None:
        raise NotImplementedError


class MoveToDie(Step):
    name = "move_to_die"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> str | None:
        hx, hy = cx.calibration.head_for_camera_at(unit.die.x, unit.die.y)
        cx.motion.start({"x": hx, "y": hy}, self.name)
        cx.flush_pending()
        cx.motion.wait(deadline.remaining())
        return None


class LocateDie(Step):
    name = "locate_die"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> str | None:
        image = cx.grab(cx.top, deadline, self.name, "top")
        hx, hy = cx.head()
        if cx.settings.overlap:
            # the frame is in: bring the nozzle over the mapped die while it is analysed
            ax, ay = cx.calibration.head_for_tip_at(unit.die.x, unit.die.y, 0.0)
            cx.motion.start({"x": ax, "y": ay, "theta": 0.0}, self.name)
        try:
            sighting = self._analyse(cx, image)
        finally:
            cx.motion.wait(deadline.remaining())
        if sighting is None:
            return MISSING
        unit.score = sighting.score
        if sighting.inked:
            return SKIPPED_BAD
        x, y = cx.calibration.top_point(sighting.u, sighting.v, hx, hy)
        unit.die_pose = Pose(x, y, wrap180(cx.calibration.top_angle(sighting.angle)))
        return None

    @staticmethod
    def _analyse(cx: CycleContext, image: np.ndarray) -> Any:
        h, w = image.shape[:2]
        radius = cx.settings.search_radius_mm / cx.settings.pixel_mm
        return cx.die_model.locate(image, ((w - 1) / 2.0, (h - 1) / 2.0), radius)


class MoveToPick(Step):
    name = "move_to_pick"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> str | None:
        pose = _need(unit.die_pose, self.name, "die pose")
        theta = pose.angle
        hx, hy = cx.calibration.head_for_tip_at(pose.x, pose.y, theta)
        cx.motion.move({"x": hx, "y": hy, "theta": theta}, self.name, deadline.remaining())
        unit.pick_theta = theta
        return None


class Pick(Step):
    name = "pick"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> str | None:
        s = cx.settings
        pose = _need(unit.die_pose, self.name, "die pose")
        cx.motion.move({"z": s.z_pick}, self.name, deadline.remaining())
        cx.io.set_vacuum(True)
        kpa = cx.wait_vacuum(True, deadline)
        sealed = kpa >= s.vacuum_sealed_kpa
        if not sealed:
            cx.io.set_vacuum(False)
        cx.motion.move({"z": s.z_travel}, self.name, deadline.remaining())
        if not sealed:
            raise CycleError(
                NO_VACUUM, f"no vacuum after pick of {unit.die.die_id}: {kpa:.1f} kPa",
                self.name, {"die": unit.die.die_id},
            )
        kpa = float(cx.io.vacuum_kpa())
        if kpa < s.vacuum_sealed_kpa:
            cx.io.set_vacuum(False)
            raise CycleError(
                VACUUM_LOST, f"die {unit.die.die_id} lost while rising: {kpa:.1f} kPa",
                self.name, {"die": unit.die.die_id}, outcome=DROPPED,
            )
        hx, hy = cx.head()
        theta = cx.motion.position("theta")
        tx, ty = cx.calibration.tip_position(hx, hy, theta)
        ox, oy = _rot(-theta, pose.x - tx, pose.y - ty)
        unit.nozzle_offset = (ox, oy, wrap180(pose.angle - theta))
        unit.pick_theta = theta
        return None


class MeasureOnNozzle(Step):
    """Die over the up-looking camera; its pose on the nozzle replaces the pick estimate.

    The first die measured teaches the reference (its outline, :func:`square_pose`, gives the
    absolute pose in the reference image); later dies are measured against that reference with
    ``measure_component`` (offset of the die centre and deflection, px and deg).
    """

    name = "measure_on_nozzle"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> str | None:
        axis, measure = cx.bottom_axis, cx.measure_component
        if axis is None or measure is None or cx.bottom is None:
            return None
        theta = cx.motion.position("theta")
        hx, hy = cx.calibration.head_for_tip_at(axis[0], axis[1], theta)
        cx.motion.move({"x": hx, "y": hy}, self.name, deadline.remaining())
        image = cx.grab(cx.bottom, deadline, self.name, "bottom")
        hx, hy = cx.head()
        theta = cx.motion.position("theta")

        def analyse() -> None:
            ref = cx.nozzle_reference
            if ref is None:
                u, v, img_angle = square_pose(image, cx.settings.bottom_die_px)
            else:
                found = measure(image, ref.image)
                u, v = ref.u + float(found.dx), ref.v + float(found.dy)
                img_angle = ref.angle + float(found.angle)
            x, y = cx.calibration.bottom_point(u, v)
            angle = cx.calibration.bottom_angle(img_angle)
            tx, ty = cx.calibration.tip_position(hx, hy, theta)
            ox, oy = _rot(-theta, x - tx, y - ty)
            # the outline is 4-fold symmetric: the relative angle nearest the pick estimate
            pick = unit.nozzle_offset if unit.nozzle_offset is not None else (ox, oy, 0.0)
            r = pick[2] + fold90(angle - theta - pick[2])
            if ref is None:
                # the first die teaches the reference; its pick estimate (top camera) anchors
                # the up-looking camera's readings, which then count only as changes
                bias = (pick[0] - ox, pick[1] - oy, pick[2] - r)
                cx.nozzle_reference = NozzleReference(image, u, v, img_angle, bias)
            else:
                bias = ref.bias
            unit.nozzle_offset = (ox + bias[0], oy + bias[1], wrap180(r + bias[2]))
            unit.nozzle_measured = True

        # analysed while the gantry moves on to the site (move_to_site flushes it)
        cx.pending.append(analyse)
        return None


def _held(cx: CycleContext, unit: UnitState, step: str) -> None:
    """Raise VACUUM_LOST (after dropping the die: vacuum off) if the die is no longer held."""
    kpa = float(cx.io.vacuum_kpa())
    if kpa < cx.settings.vacuum_sealed_kpa:
        cx.io.set_vacuum(False)
        raise CycleError(
            VACUUM_LOST, f"vacuum lost in the air with {unit.die.die_id}: {kpa:.1f} kPa",
            step, {"die": unit.die.die_id, "site": unit.site.site_id}, outcome=DROPPED,
        )


class MoveToSite(Step):
    name = "move_to_site"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> str | None:
        offset = _need(unit.nozzle_offset, self.name, "nozzle offset")
        hx, hy = cx.calibration.head_for_camera_at(unit.site.x, unit.site.y)
        theta = wrap180(0.0 - offset[2])  # the place angle if the cross is at its nominal 0
        cx.motion.start({"x": hx, "y": hy, "theta": theta}, self.name)
        cx.flush_pending()  # e.g. the die-on-nozzle measurement, while the gantry moves
        cx.motion.wait(deadline.remaining())
        _held(cx, unit, self.name)
        return None


class LocateSite(Step):
    name = "locate_site"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> str | None:
        image = cx.grab(cx.top, deadline, self.name, "top")
        hx, hy = cx.head()
        if cx.settings.overlap and unit.nozzle_offset is not None:
            # the frame is in: bring the die over the site's nominal cross while it is analysed
            ox, oy, _ = unit.nozzle_offset
            theta = cx.motion.position("theta")
            dx, dy = _rot(theta, ox, oy)
            ax, ay = cx.calibration.head_for_tip_at(unit.site.x - dx, unit.site.y - dy, theta)
            cx.motion.start({"x": ax, "y": ay}, self.name)
        try:
            cross = self._analyse(cx, image)
        finally:
            cx.motion.wait(deadline.remaining())
        if cross is None:
            raise CycleError(
                CROSS_NOT_FOUND, f"no cross mark at site {unit.site.site_id}", self.name,
                {"site": unit.site.site_id, "die": unit.die.die_id},
            )
        x, y = cx.calibration.top_point(float(cross.x), float(cross.y), hx, hy)
        unit.site_pose = Pose(x, y, fold90(cx.calibration.top_angle(float(cross.angle))))
        return None

    @staticmethod
    def _analyse(cx: CycleContext, image: np.ndarray) -> Any:
        h, w = image.shape[:2]
        reach = cx.settings.cross_reach_mm / cx.settings.pixel_mm
        x0, y0 = max(0, int((w - 1) / 2.0 - reach)), max(0, int((h - 1) / 2.0 - reach))
        window = image[y0:min(h, int((h - 1) / 2.0 + reach) + 1),
                       x0:min(w, int((w - 1) / 2.0 + reach) + 1)]
        found = cx.locate_cross(window)
        return None if found is None else _Shifted(found, x0, y0)


@dataclass(frozen=True)
class _Shifted:
    """A cross found in a window, in full-image pixels."""

    x: float
    y: float
    angle: float

    def __init__(self, found: Any, x0: int, y0: int) -> None:
        object.__setattr__(self, "x", float(found.x) + x0)
        object.__setattr__(self, "y", float(found.y) + y0)
        object.__setattr__(self, "angle", float(found.angle))


class MoveToPlace(Step):
    name = "move_to_place"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> str | None:
        site = _need(unit.site_pose, self.name, "site pose")
        ox, oy, r = _need(unit.nozzle_offset, self.name, "nozzle offset")
        theta = wrap180(site.angle - r)
        dx, dy = _rot(theta, ox, oy)
        hx, hy = cx.calibration.head_for_tip_at(site.x - dx, site.y - dy, theta)
        unit.place_target = (hx, hy, theta)
        cx.motion.move({"x": hx, "y": hy, "theta": theta}, self.name, deadline.remaining())
        _held(cx, unit, self.name)
        return None


class Place(Step):
    name = "place"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> str | None:
        s = cx.settings
        cx.motion.move({"z": s.z_place}, self.name, deadline.remaining())
        cx.io.set_vacuum(False)
        unit.released = True
        cx.io.set_blow(True)
        cx.sleep(s.blow_s)
        cx.io.set_blow(False)
        cx.motion.move({"z": s.z_travel}, self.name, deadline.remaining())
        unit.outcome = PLACED
        return None


class Verify(Step):
    """Camera over the placed die; grab now, locate while the next move runs."""

    name = "verify"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> str | None:
        site = _need(unit.site_pose, self.name, "site pose")
        hx, hy = cx.calibration.head_for_camera_at(site.x, site.y)
        cx.motion.move({"x": hx, "y": hy}, self.name, deadline.remaining())
        image = cx.grab(cx.top, deadline, self.name, "top")
        hx, hy = cx.head()

        def measure() -> None:
            h, w = image.shape[:2]
            radius = cx.settings.search_radius_mm / cx.settings.pixel_mm
            seen = cx.die_model.locate(image, ((w - 1) / 2.0, (h - 1) / 2.0), radius)
            if seen is not None:
                x, y = cx.calibration.top_point(seen.u, seen.v, hx, hy)
                angle = cx.calibration.top_angle(seen.angle)
                unit.post_place = (
                    (x - site.x) * 1000.0, (y - site.y) * 1000.0, wrap180(angle - site.angle),
                )
            cx.observer.unit_verified(unit)

        cx.pending.append(measure)
        return PLACED


def _need(value: Any, step: str, what: str) -> Any:
    if value is None:
        raise CycleError(SEQUENCE, f"{step}: no {what} yet", step)
    return value


DEFAULT_STEPS: tuple[Step, ...] = (
    MoveToDie(), LocateDie(), MoveToPick(), Pick(), MeasureOnNozzle(), MoveToSite(),
    LocateSite(), MoveToPlace(), Place(), Verify(),
)


class Cycle:
    """Runs units through the steps; ``gate(step)`` runs before each (hold / stop / abort)."""

    def __init__(
        self,
        context: CycleContext,
        steps: Sequence[Step] = DEFAULT_STEPS,
        gate: Callable[[str], None] | None = None,
    ) -> None:
        self.cx = context
        self.steps = list(steps)
        self._gate = gate or (lambda step: None)

    def step_names(self) -> list[str]:
        return [s.name for s in self.steps]

    def run_unit(self, unit: UnitState, start_at: str | None = None) -> UnitState:
        """Run ``unit`` from ``start_at`` (default the first step) until it ends.

        Returns the unit with ``outcome`` set; raises CycleError when a step fails.
        """
        names = self.step_names()
        first = names.index(start_at) if start_at else 0
        cx = self.cx
        for step in self.steps[first:]:
            self._gate(step.name)
            cx.observer.step_started(unit, step.name)
            t0 = cx.clock()
            deadline = Deadline(cx.clock, cx.settings.timeout(step.name), step.name)
            try:
                ended = step.run(cx, unit, deadline)
                deadline.remaining()  # a step that overran its timeout fails even if it got there
            except Exception as exc:
                unit.step_times[step.name] = cx.clock() - t0
                raise classify(exc, step.name, unit) from exc
            finally:
                for label, sec in cx.motion.ledger.take().items():
                    unit.motion_times[label] = unit.motion_times.get(label, 0.0) + sec
            unit.step_times[step.name] = cx.clock() - t0
            cx.observer.step_done(unit, step.name, unit.step_times[step.name])
            if ended is not None:
                unit.outcome = ended
                return unit
        return unit

    def finish(self) -> None:
        """Run any deferred vision work (end of job, or before a hold)."""
        self.cx.flush_pending()
