"""The pick-then-place cycle's steps: one unit (a die and a site) as a sequence of steps.

Each step is an object of its own with a name and its own timeout (wall seconds):

==================  ======================================================================
step                what it does
==================  ======================================================================
move_to_die         top camera over the die's mapped position (X, Y together)
locate_die          grab, LI-GHT locate, ink check -> pose, or "skipped_bad"; no die found
                    is a ``die_not_found`` fault (the policy retries before "missing")
move_to_pick        nozzle tip over the die centre, theta set to the die angle (X, Y, theta)
pick                descend, vacuum on, verify vacuum, rise, verify the die is held
measure_on_nozzle   optional: die over the up-looking camera, its outline measured, correct;
                    a correction beyond the configured bound is refused (``die_on_nozzle``)
move_to_site        top camera over the site (theta pre-turned), check the die is still held
locate_site         grab, ``locate_cross`` -> site pose
move_to_place       tip over the corrected pose: X, Y, theta together; check vacuum
place               descend (the last ``touchdown_mm`` slowly), vacuum off (release), blow
                    off, rise; a die still held after the rise is ``die_on_nozzle``
verify              (``verify_place``) top camera over the placed die, grab; the locate runs
                    while the next move is under way (deferred): no die found, or a post-place
                    offset beyond the tolerance, is ``place_verify``
==================  ======================================================================

Geometry: with the die at machine pose D (angle a) picked with the nozzle at theta_p, the die
sits in the nozzle frame at o = R(-theta_p) (D - tip) with relative angle r = a - theta_p. To lay
it on a site S (angle s) the nozzle turns to theta = s - r and the tip goes to S - R(theta) o;
``calibration.head_for_tip_at`` turns that into axis positions (run-out compensated).

Overlap of vision with motion: X, Y and theta move together; theta is pre-turned on the long
move to the site; the post-place verify image is analysed while the gantry already moves to the
next die. Everything else needs the previous result before the axes may move.

Faults are raised as :class:`CycleError` with a :class:`controller.vocabulary.FaultClass` and a
source (axis, die, site); the job runner applies the policy. Nothing here sleeps except the
vacuum poll and the blow-off pulse; every wait has a timeout.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from controller.angles import fold90, wrap180
from controller.cycle.context import CycleContext, Deadline, vision_errors
from controller.cycle.model import CycleError, NozzleReference, Pose, UnitState
from controller.cycle.settle import SettleConfirm, grab_settled
from controller.die_vision import TeachError, square_pose
from controller.vocabulary import FaultClass, UnitResult


def _rot(angle_deg: float, x: float, y: float) -> tuple[float, float]:
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return c * x - s * y, s * x + c * y


class PlaceFeedbackLike(Protocol):
    """Post-place feedback (:class:`controller.job.feedback.PlaceFeedback`): the correction
    (dx um, dy um, dtheta deg) for the next place target, and each verify offset observed."""

    def correction(self) -> tuple[float, float, float]: ...

    def observe(self, offset: tuple[float, float, float],
                applied: tuple[float, float, float]) -> Any: ...


class Step:
    """One state of the cycle; ``run`` returns an outcome that ends the unit, or None.

    ``confirm`` (the locate steps): camera confirmation of settling before the frame is used
    (:mod:`controller.cycle.settle`); ``feedback`` (move_to_place, verify): post-place
    feedback (module doc of :mod:`controller.job.feedback`)."""

    name = ""

    def __init__(self, confirm: SettleConfirm | None = None,
                 feedback: PlaceFeedbackLike | None = None) -> None:
        self.confirm = confirm
        self.feedback = feedback

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        raise NotImplementedError


class MoveToDie(Step):
    name = "move_to_die"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        hx, hy = cx.calibration.head_for_camera_at(unit.die.x, unit.die.y)
        # not a still move: a die found a um off is still picked (the up-looking camera
        # measures it on the nozzle), so the locate need not wait for the last ringing
        cx.motion.start({"x": hx, "y": hy}, self.name)
        cx.flush_pending()
        cx.motion.wait(deadline.remaining())
        return None


class LocateDie(Step):
    name = "locate_die"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        image = grab_settled(cx, self.confirm, cx.top, deadline, self.name, "top")
        hx, hy = cx.head()
        if cx.settings.overlap:
            # the frame is in: bring the nozzle over the mapped die while it is analysed
            ax, ay = cx.calibration.head_for_tip_at(unit.die.x, unit.die.y, 0.0)
            cx.motion.start({"x": ax, "y": ay, "theta": 0.0}, self.name)
        try:
            with vision_errors(self.name, "die locate", {"die": unit.die.die_id}):
                sighting = self._analyse(cx, image)
        finally:
            cx.motion.wait(deadline.remaining())
        if sighting is None:
            raise CycleError(
                FaultClass.DIE_NOT_FOUND,
                f"no die at {unit.die.die_id}'s mapped position ({unit.die.x:.3f}, "
                f"{unit.die.y:.3f}) mm", self.name, {"die": unit.die.die_id},
            )
        unit.score = sighting.score
        if sighting.inked:
            return UnitResult.SKIPPED_BAD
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

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        pose = _need(unit.die_pose, self.name, "die pose")
        theta = pose.angle
        hx, hy = cx.calibration.head_for_tip_at(pose.x, pose.y, theta)
        cx.motion.move({"x": hx, "y": hy, "theta": theta}, self.name, deadline.remaining())
        unit.pick_theta = theta
        return None


class Pick(Step):
    name = "pick"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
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
                FaultClass.VACUUM_NOT_REACHED,
                f"no vacuum after pick of {unit.die.die_id}: {kpa:.1f} kPa",
                self.name, {"die": unit.die.die_id},
            )
        kpa = float(cx.io.vacuum_kpa())
        if kpa < s.vacuum_sealed_kpa:
            cx.io.set_vacuum(False)
            raise CycleError(
                FaultClass.VACUUM_LOST,
                f"die {unit.die.die_id} lost while rising: {kpa:.1f} kPa",
                self.name, {"die": unit.die.die_id}, outcome=UnitResult.DROPPED,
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

    Every die is measured by its outline (:func:`square_pose`: absolute centre and angle in the
    image). The first die measured also keeps its image as the reference; a die whose outline
    is not found is measured against it with ``measure_component`` (offset of the die centre
    and deflection, px and deg). Registering the whole image against the reference was the
    default before: the nozzle body seen around the die does not move with the die, so a die
    picked off centre read rms 0.0046 deg off, the outline 0.0035 deg (issue 11; sim frames,
    tests/unit/controller/test_theta_nozzle_pose.py). The readings are absolute (see
    :class:`NozzleReference`).
    """

    name = "measure_on_nozzle"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        axis, measure = cx.bottom_axis, cx.measure_component
        if axis is None or measure is None or cx.bottom is None:
            return None
        theta = cx.motion.position("theta")
        hx, hy = cx.calibration.head_for_tip_at(axis[0], axis[1], theta)
        cx.motion.move({"x": hx, "y": hy}, self.name, deadline.remaining(), still=True)
        image = grab_settled(cx, self.confirm, cx.bottom, deadline, self.name, "bottom")
        hx, hy = cx.head()
        theta = cx.motion.position("theta")
        cal = _model_now(cx)  # the model of the frame's time (see Verify)

        def analyse() -> None:
            ref = cx.nozzle_reference
            u, v, img_angle = nozzle_image_pose(image, cx.settings.bottom_die_px, ref, measure)
            x, y = cal.bottom_point(u, v)
            angle = cal.bottom_angle(img_angle)
            tx, ty = cal.tip_position(hx, hy, theta)
            ox, oy = _rot(-theta, x - tx, y - ty)
            # the outline is 4-fold symmetric: the relative angle nearest the pick estimate
            pick = unit.nozzle_offset if unit.nozzle_offset is not None else (ox, oy, 0.0)
            r = pick[2] + fold90(angle - theta - pick[2])
            if ref is None:
                # the first die teaches the reference image; its readings are absolute
                # (NozzleReference.bias says why they are not anchored to the pick estimate),
                # except on nominal geometry, where nothing ties the two cameras together:
                # there the first die's pick estimate anchors them (the earlier behaviour)
                anchor = (0.0, 0.0, 0.0)
                if getattr(cx.calibration, "nominal", False):
                    anchor = (pick[0] - ox, pick[1] - oy, pick[2] - r)
                ref = NozzleReference(image, u, v, img_angle, anchor)
                cx.nozzle_reference = ref
            bias = ref.bias
            measured = (ox + bias[0], oy + bias[1], wrap180(r + bias[2]))
            _check_correction(cx, unit, pick, measured)
            unit.nozzle_offset = measured
            unit.nozzle_measured = True

        # analysed while the gantry moves on to the site (move_to_site flushes it)
        cx.defer(unit, self.name, analyse)
        return None


def nozzle_image_pose(image: np.ndarray, die_px: float, ref: NozzleReference | None,
                      measure: Callable[[np.ndarray, np.ndarray], Any]
                      ) -> tuple[float, float, float]:
    """Pixel pose (u, v px, image angle deg) of the die on the nozzle in an up-looking frame.

    By the die's outline (:func:`square_pose`, ``die_px`` its side); only if no outline is
    found, by ``measure`` (``measure_component``) against the reference image. The outline
    alone: the nozzle body seen around the die does not move with a die picked off centre,
    which pulls a registration of the whole image (rms 0.0046 against 0.0035 deg, issue 11).
    """
    try:
        return square_pose(image, die_px)
    except TeachError:
        if ref is None:
            raise
    found = measure(image, ref.image)
    return ref.u + float(found.dx), ref.v + float(found.dy), ref.angle + float(found.angle)


def _check_correction(cx: CycleContext, unit: UnitState, pick: tuple[float, float, float],
                      measured: tuple[float, float, float]) -> None:
    """Refuse (``die_on_nozzle``) a nozzle correction beyond the configured bound."""
    shift_mm = math.hypot(measured[0] - pick[0], measured[1] - pick[1])
    turn_deg = abs(wrap180(measured[2] - pick[2]))
    s = cx.settings
    if shift_mm > s.max_nozzle_correction_mm or turn_deg > s.max_nozzle_correction_deg:
        raise CycleError(
            FaultClass.DIE_ON_NOZZLE,
            f"die {unit.die.die_id} on the nozzle measured {shift_mm * 1000:.0f} um / "
            f"{turn_deg:.2f} deg from its pick estimate: correction refused (bound "
            f"{s.max_nozzle_correction_mm * 1000:g} um, {s.max_nozzle_correction_deg:g} deg)",
            "measure_on_nozzle", {"die": unit.die.die_id},
        )


def _held(cx: CycleContext, unit: UnitState, step: str) -> None:
    """Raise ``vacuum_lost`` (after dropping the die: vacuum off) if the die is not held."""
    kpa = float(cx.io.vacuum_kpa())
    if kpa < cx.settings.vacuum_sealed_kpa:
        cx.io.set_vacuum(False)
        raise CycleError(
            FaultClass.VACUUM_LOST,
            f"vacuum lost in the air with {unit.die.die_id}: {kpa:.1f} kPa", step,
            {"die": unit.die.die_id, "site": unit.site.site_id}, outcome=UnitResult.DROPPED,
        )


class MoveToSite(Step):
    name = "move_to_site"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        offset = _need(unit.nozzle_offset, self.name, "nozzle offset")
        hx, hy = cx.calibration.head_for_camera_at(unit.site.x, unit.site.y)
        theta = wrap180(0.0 - offset[2])  # the place angle if the cross is at its nominal 0
        cx.motion.start({"x": hx, "y": hy, "theta": theta}, self.name, still=True)
        cx.flush_pending()  # e.g. the die-on-nozzle measurement, while the gantry moves
        cx.motion.wait(deadline.remaining())
        _held(cx, unit, self.name)
        return None


class LocateSite(Step):
    name = "locate_site"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        image = grab_settled(cx, self.confirm, cx.top, deadline, self.name, "top")
        hx, hy = cx.head()
        if cx.settings.overlap and unit.nozzle_offset is not None:
            # the frame is in: bring the die over the site's nominal cross while it is analysed
            ox, oy, _ = unit.nozzle_offset
            theta = cx.motion.position("theta")
            dx, dy = _rot(theta, ox, oy)
            ax, ay = cx.calibration.head_for_tip_at(unit.site.x - dx, unit.site.y - dy, theta)
            cx.motion.start({"x": ax, "y": ay}, self.name)
        try:
            with vision_errors(self.name, "cross locate", {"site": unit.site.site_id}):
                cross = self._analyse(cx, image)
        finally:
            cx.motion.wait(deadline.remaining())
        if cross is None:
            raise CycleError(
                FaultClass.CROSS_NOT_FOUND, f"no cross mark at site {unit.site.site_id}", self.name,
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

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        site = _need(unit.site_pose, self.name, "site pose")
        ox, oy, r = _need(unit.nozzle_offset, self.name, "nozzle offset")
        cx_um, cy_um, c_deg = (self.feedback.correction() if self.feedback is not None
                               else (0.0, 0.0, 0.0))
        unit.place_correction = (cx_um, cy_um, c_deg)
        theta = wrap180(site.angle + c_deg - r)
        dx, dy = _rot(theta, ox, oy)
        tx, ty = site.x + cx_um / 1000.0, site.y + cy_um / 1000.0
        hx, hy = cx.calibration.head_for_tip_at(tx - dx, ty - dy, theta)
        unit.place_target = (hx, hy, theta)
        cx.motion.move({"x": hx, "y": hy, "theta": theta}, self.name, deadline.remaining())
        _held(cx, unit, self.name)
        return None


class Place(Step):
    name = "place"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        s = cx.settings
        # a soft landing: the die's slip on the site grows with the speed it lands at
        cx.motion.touch_down("z", s.z_place, s.touchdown_mm, s.touchdown_speed, self.name,
                             deadline.remaining())
        # the die lands where the gantry is: the ringing of the move over the site (decaying
        # while Z went down) must be inside the still window first
        cx.motion.wait_still(("x", "y", "theta"), self.name, deadline.remaining())
        # released from the moment the command goes out: a reply lost after the valve acted
        # (a communication fault) must not be taken for a die that is still held, or recovery
        # writes off a die lying on its site and gives the site to the next unit
        unit.released = True
        cx.io.set_vacuum(False)
        cx.io.set_blow(True)
        cx.sleep(s.blow_s)
        cx.io.set_blow(False)
        cx.motion.move({"z": s.z_travel}, self.name, deadline.remaining())
        kpa = float(cx.io.vacuum_kpa())
        if kpa >= s.vacuum_sealed_kpa:
            # the die came up with the nozzle (valve stuck, die stuck): it is not on its site
            unit.released = False
            raise CycleError(
                FaultClass.DIE_ON_NOZZLE,
                f"die {unit.die.die_id} still on the nozzle after release at site "
                f"{unit.site.site_id}: {kpa:.1f} kPa", self.name,
                {"die": unit.die.die_id, "site": unit.site.site_id},
            )
        unit.outcome = UnitResult.PLACED
        return None


class Verify(Step):
    """Camera over the placed die; grab now, locate while the next move runs (deferred).

    No die found at the site, or a post-place offset beyond ``place_tolerance_mm`` /
    ``place_tolerance_deg``, is a ``place_verify`` fault of this unit, reported when the move
    during which it was analysed is over. With ``verify_place`` off the step only ends the unit.
    """

    name = "verify"

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        if not cx.settings.verify_place:
            return UnitResult.PLACED
        site = _need(unit.site_pose, self.name, "site pose")
        hx, hy = cx.calibration.head_for_camera_at(site.x, site.y)
        cx.motion.move({"x": hx, "y": hy}, self.name, deadline.remaining(), still=True)
        image = grab_settled(cx, self.confirm, cx.top, deadline, self.name, "top")
        hx, hy = cx.head()
        feedback = self.feedback
        # the model the site was measured with: a drift check may update cx.calibration
        # before this deferred locate runs, and the die would be measured with the new camera
        # offset against a cross measured with the old one (3 um off on realistic, issue 11)
        cal = _model_now(cx)

        def measure() -> None:
            h, w = image.shape[:2]
            radius = cx.settings.search_radius_mm / cx.settings.pixel_mm
            seen = cx.die_model.locate(image, ((w - 1) / 2.0, (h - 1) / 2.0), radius)
            source = {"die": unit.die.die_id, "site": unit.site.site_id}
            if seen is None:
                cx.observer.unit_verified(unit)
                raise CycleError(FaultClass.PLACE_VERIFY,
                                 f"no die found at site {unit.site.site_id} after placing "
                                 f"{unit.die.die_id}", self.name, source)
            x, y = cal.top_point(seen.u, seen.v, hx, hy)
            angle = cal.top_angle(cx.die_model.placed_angle(image, seen))
            dx, dy, da = (x - site.x) * 1000.0, (y - site.y) * 1000.0, wrap180(angle - site.angle)
            unit.post_place = (dx, dy, da)
            tol_um = cx.settings.place_tolerance_mm * 1000.0
            tol_deg = cx.settings.place_tolerance_deg
            outside = math.hypot(dx, dy) > tol_um or abs(da) > tol_deg
            if feedback is not None and not outside:
                # an out-of-tolerance die (a slip, a knock) is a fault, not a trend: it must
                # not pull the correction of the dies after it
                feedback.observe((dx, dy, da), unit.place_correction)
            cx.observer.unit_verified(unit)
            if outside:
                raise CycleError(
                    FaultClass.PLACE_VERIFY,
                    f"die {unit.die.die_id} at site {unit.site.site_id} off by dx {dx:.1f} um, "
                    f"dy {dy:.1f} um, dtheta {da:.3f} deg (tolerance {tol_um:g} um, "
                    f"{tol_deg:g} deg)", self.name, source)

        cx.defer(unit, self.name, measure)
        return UnitResult.PLACED


def _model_now(cx: CycleContext) -> Any:
    """The calibration as it is now, kept for a deferred analysis: a live drift-corrected
    model (:meth:`controller.job.drift.DriftCorrectedCalibration.snapshot`) is copied."""
    snapshot = getattr(cx.calibration, "snapshot", None)
    return snapshot() if callable(snapshot) else cx.calibration


def _need(value: Any, step: str, what: str) -> Any:
    if value is None:
        raise CycleError(FaultClass.SEQUENCE, f"{step}: no {what} yet", step)
    return value


DEFAULT_STEPS: tuple[Step, ...] = (
    MoveToDie(), LocateDie(), MoveToPick(), Pick(), MeasureOnNozzle(), MoveToSite(),
    LocateSite(), MoveToPlace(), Place(), Verify(),
)


def build_steps(confirm: SettleConfirm | None = None,
                feedback: PlaceFeedbackLike | None = None) -> tuple[Step, ...]:
    """The cycle's steps with settle confirmation on the grabbing steps and post-place
    feedback on move_to_place and verify (either may be None: off)."""
    return (
        MoveToDie(), LocateDie(confirm), MoveToPick(), Pick(), MeasureOnNozzle(confirm),
        MoveToSite(), LocateSite(confirm), MoveToPlace(feedback=feedback), Place(),
        Verify(confirm, feedback),
    )


