"""The unattended calibration routine (`chipcell calibrate`) and the drift check at job start.

What is measured, all in the frame of the axis readings (mm, deg CCW from above):

1. **Top camera -> stage.** The head moves the top camera over the machine fiducial through an
   n x n grid of positions, so that the fiducial appears all over the image; the fiducial is
   located sub-pixel in each frame, and pixel -> (minus head position) is fitted
   (:func:`vision.calibration.fit_pixel_to_stage`: rotation, scale per axis, shear, radial
   distortion about the image centre). This gives the camera's mapping up to one translation
   (fiducial - camera offset).

   - *Drift references.* Before the first row and after each row the fiducial is seen at the
     image centre again; its move there, interpolated in time, is taken off every grid point.
     On a machine still warming up the camera moves against the head during the grid (about
     0.4 um on realistic's first minutes), which bent the image corners by 0.5-0.7 um.
   - *Straightened frames.* The cross locator fits straight bars; a lens that bends them
     biases it at the image corners (realistic seed 33, k1 0.0014: 0.05-0.09 px, k1 fitted
     14 % low). So the fiducial is located again on each frame resampled on the ideal pixel
     grid of the first fit (:meth:`vision.calibration.PixelToStage.straightened`) and the
     camera refitted, ``straighten_passes`` times.
2. **Bottom camera -> stage.** The nozzle tip (theta at 0) is presented over an n x n grid of
   positions above the fixed up-looking camera; pixel -> head position is fitted the same way,
   with the same drift references (the tip's circle fit needs no straightening).
3. **Theta centre and run-out.** At the camera centre the nozzle turns through a full turn in
   equal steps; the tip positions fit ``q_k = a + R(theta_k) r`` (linear least squares), which
   gives the run-out vector ``r`` (tip - theta axis at theta 0) and so the bottom camera's
   mapping to machine positions of the tip. A circle fit reports the radius and residuals.
4. **Nozzle <-> top camera offset.** The reticle sits on the up-looking camera's window at its
   optical axis, so its machine position is the bottom camera's centre pixel mapped by step 3.
   The top camera then locates the reticle (twice, re-centred), which fixes the camera offset,
   and then the fiducial at the image centre, which fixes the fiducial's machine position with
   the offset of the same moment (the grid's estimate is off by the camera's drift since).
5. **Backlash (lost motion) of x and y.** With the fiducial at the image centre, each axis
   approaches the same position from above and from below (``backlash_travel_mm``), ``repeats``
   times; the fiducial is seen shifted by the play between the two (the load lags the motor by
   half the play in the direction of travel). Kept in the file's ``details["backlash"]`` (mm)
   for ``[compensation] backlash = "compensate"``.
6. **Backlash of theta** (only with a die to borrow, ``theta_die``: a spare or inked die, at
   machine x, y mm). An empty nozzle cannot show it: the tip is round, and its few um of
   run-out move it only nanometres per hundredth of a degree. The routine locates the die
   with the top camera (its outline), picks it, holds it over the up-looking camera and
   turns theta to the same angle from below and from above (``theta_backlash_travel_deg``,
   ``repeats`` times); the die's outline angle differs by the play. The die is put back
   where it was picked. Kept as ``details["backlash"]["theta"]`` (deg).
7. **Structural mode of x, y and theta** (:mod:`controller.vibration`): each axis makes a fast
   move of ``vibration_travel_mm`` (theta: ``_deg``) out and back, its feedback position is
   read (``sample_position``: Modbus register, CANopen SDO upload of 0x6064) through the ringing
   after the profile's end and fitted with a decaying cosine: natural frequency, damping and
   ringing gain, kept as ``details["vibration"]`` for the shaped moves of
   ``[compensation] shaping``. An axis whose link is too slow for its mode (at a simulator
   time scale above ~2) is recorded as not measured, with the reason, and moves unshaped.
8. **Gantry non-squareness.** It is observable only as the shear of the camera fits (moves are
   in skewed axis coordinates, pixel rows and columns are taken as perpendicular), so it cannot
   be told apart from a sensor shear without an external square artifact. Both cameras give an
   estimate; their mean is reported. Because every position is measured and commanded in the
   axis frame, a linear skew cancels out of camera -> nozzle moves and needs no correction term.
9. **Drift reference.** With the calibration made, the top camera looks at the fiducial and the
   reticle once more the way a drift check does (each at the image centre), kept as
   ``details["drift_reference"]`` (mm, in the calibration's model): the drift check measures
   the axes' thermal scale as the change of the two marks' positions against it
   (:mod:`controller.job.drift`).

Every measuring XY move approaches its position from ``approach_mm`` below in x and y, as
the controller's one-sided approach does, so the load lags the readings by the same half play
at every grid point (only step 5 approaches from both sides). With straight moves, the grids'
points were reached from different sides row by row: on realistic's 3 um of play they fitted
1.15 um rms, the lens distortion came out with the wrong sign and the image corners 6 um off.

Every XY move of the routine ends only once the x and y readings have stayed within
``still_um`` for ``still_hold_s`` (:func:`controller.vibration.wait_until_still`): the drives
report in position inside their window while the frame still rings, and a grid exposed then
turns the ringing into a rotation (on realistic at time scale 1, without the wait, the camera
rotations came out 0.0075-0.026 deg off the truth, against 0.0004 deg with the sim's ringing off).

Safety: z goes to the travel height first and every XY move checks z is at or above the safe
height. A mark that cannot be found aborts the routine (:class:`CalibrationAbortedError`, naming the
step and grid point) and nothing moves after it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controller.angles import fold90
from controller.calibration_model import (
    CALIBRATION_VERSION,
    StationCalibration,
    nominal_calibration,
    save_calibration,
    software_version,
    utc_now_iso,
)
from controller.cycle.backlash import AxisBacklash, BacklashPlan
from controller.flat_fields import (
    FlatFieldFileError,
    flat_field_cameras,
    flat_field_ids,
    install_flat_fields,
)
from controller.geometry import NominalGeometry
from controller.vibration import (
    StillnessTimeoutError,
    VibrationMeasurementError,
    measure_mode,
    wait_until_still,
)
from controller.warm_up import WarmUpError, WarmUpPlan, WarmUpTimeoutError, wait_until_warm
from drivers.axis import move_together, wait_all
from drivers.errors import DriverError
from vision.calibration import PixelToStage, fit_circle, fit_pixel_to_stage
from vision.disc import locate_disc

Log = Callable[[str], None]
#: image (2-D uint8) -> sub-pixel (u, v) of the mark, or None if it is not found
MarkFinder = Callable[[np.ndarray], "tuple[float, float] | None"]


class CalibrationError(RuntimeError):
    """The calibration could not be completed (bad plan, unsafe state, fit failure)."""


class CalibrationAbortedError(CalibrationError):
    """A mark (fiducial, reticle, nozzle tip) was not found: the routine stopped where it was,
    without moving further. The message names the step and the grid point."""


@dataclass(frozen=True)
class CalibrationPlan:
    """How the routine measures. Spans are fractions of the half image size covered by the
    mark's centre; moves and grabs have timeouts in s (wall clock)."""

    grid: int = 5
    top_span: float = 0.70
    bottom_span: float = 0.80
    theta_steps: int = 12
    radial_terms: int = 1  # 1: k1; 2: k1 and k2 (k2 extrapolates poorly to the image corners)
    #: the top grid's fiducial is located again this many times on frames straightened with
    #: the fitted distortion, and the camera refitted. The cross locator fits straight bars:
    #: on a lens that bends them (realistic seed 33: k1 0.0014, 0.55 px at the grid's
    #: corners) the corner points came out 0.05-0.09 px off and k1 14 % low. 0: the first
    #: fit only. (The up-looking grid's tip is a circle, which the lens leaves centred.)
    straighten_passes: int = 2
    light_top: int = 200
    light_bottom: int = 200
    move_timeout_s: float = 10.0
    grab_timeout_s: float = 3.0
    xy_velocity: float | None = None  # None: the axes' defaults
    window_px: int = 320  # search window around the predicted mark position, px
    backlash_travel_mm: float = 0.2  # approach distance of the backlash measurement
    backlash_repeats: int = 3  # approaches from each side, per axis
    #: machine (x, y) mm of a die the theta backlash step may borrow (None: no such step)
    theta_die: tuple[float, float] | None = None
    theta_die_mm: float = 0.9  # its side, mm
    theta_backlash_travel_deg: float = 0.5  # approach angle of the theta backlash measurement
    vacuum_sealed_kpa: float = 40.0  # a held die reads above this
    #: axes whose structural mode is measured (step 7)
    vibration_axes: tuple[str, ...] = ("x", "y", "theta")
    vibration_travel_mm: float = 10.0  # length of the ring-down move of x and y
    vibration_travel_deg: float = 30.0  # and of theta
    vibration_record_s: float = 0.4  # machine s of ringing recorded after the profile's end
    #: after each XY move the x and y readings must stay within this band (um, peak to peak)
    #: for ``still_hold_s`` machine s before a frame is grabbed (0: the drives' in-position
    #: only). The frame rings on inside the drives' window: on realistic's 40 Hz, zeta 0.05
    #: frame, camera rotations calibrated without it came out 0.0075-0.026 deg off. The band
    #: must exceed the encoders' own dither (the simulator's resolve 0.1 um: readings one
    #: count apart pass)
    still_um: float = 0.1
    still_hold_s: float = 0.04
    #: every measuring XY position (grid points, theta turn, reticle, fiducial, drift
    #: reference) is approached from this far below in x and y (mm), as the controller's
    #: one-sided approach does ([compensation] backlash_overshoot_mm): the load then lags the
    #: readings by the same half play at every point. 0: straight moves (on realistic's 3 um
    #: of play the grids then fitted 1.15 um rms and a lens distortion of the wrong sign)
    approach_mm: float = 0.02

    def check(self) -> None:
        """Raise CalibrationError naming the field that is out of range."""
        if self.grid < 3:
            raise CalibrationError(f"plan.grid must be >= 3, got {self.grid}")
        if not 0.0 <= self.approach_mm <= 1.0:
            raise CalibrationError(f"plan.approach_mm must be in 0..1, got {self.approach_mm}")
        for name in ("top_span", "bottom_span"):
            value = getattr(self, name)
            if not 0.1 <= value <= 0.95:
                raise CalibrationError(f"plan.{name} must be in 0.1..0.95, got {value}")
        if self.theta_steps < 4:
            raise CalibrationError(f"plan.theta_steps must be >= 4, got {self.theta_steps}")
        if not 0.01 <= self.backlash_travel_mm <= 5.0:
            raise CalibrationError("plan.backlash_travel_mm must be in 0.01..5, got "
                                   f"{self.backlash_travel_mm}")
        if not 1 <= self.backlash_repeats <= 20:
            raise CalibrationError(
                f"plan.backlash_repeats must be in 1..20, got {self.backlash_repeats}")
        if not 0.05 <= self.theta_backlash_travel_deg <= 10.0:
            raise CalibrationError("plan.theta_backlash_travel_deg must be in 0.05..10, got "
                                   f"{self.theta_backlash_travel_deg}")
        if not 0.1 <= self.theta_die_mm <= 20.0:
            raise CalibrationError(f"plan.theta_die_mm must be in 0.1..20, got "
                                   f"{self.theta_die_mm}")
        if not 1.0 <= self.vibration_travel_mm <= 50.0:
            raise CalibrationError("plan.vibration_travel_mm must be in 1..50, got "
                                   f"{self.vibration_travel_mm}")
        if not 0.05 <= self.vibration_record_s <= 5.0:
            raise CalibrationError("plan.vibration_record_s must be in 0.05..5, got "
                                   f"{self.vibration_record_s}")
        if not 1.0 <= self.vibration_travel_deg <= 180.0:
            raise CalibrationError("plan.vibration_travel_deg must be in 1..180, got "
                                   f"{self.vibration_travel_deg}")
        unknown = sorted(set(self.vibration_axes) - {"x", "y", "theta"})
        if unknown:
            raise CalibrationError(f"plan.vibration_axes: {unknown[0]!r} is not x, y or theta")
        if not 0.0 <= self.still_um <= 50.0:
            raise CalibrationError(f"plan.still_um must be in 0..50, got {self.still_um}")
        if not 0.005 <= self.still_hold_s <= 1.0:
            raise CalibrationError(f"plan.still_hold_s must be in 0.005..1, got "
                                   f"{self.still_hold_s}")
        if not 0 <= self.straighten_passes <= 5:
            raise CalibrationError("plan.straighten_passes must be in 0..5, got "
                                   f"{self.straighten_passes}")
        if self.radial_terms not in (0, 1, 2):
            raise CalibrationError(f"plan.radial_terms must be 0, 1 or 2, got {self.radial_terms}")


def find_cross(image: np.ndarray) -> tuple[float, float] | None:
    """Sub-pixel centre (u, v) of the cross mark in ``image`` (vision.locate_cross), or None."""
    from vision.cross import locate_cross  # lazy: only when a cross is looked for

    found = locate_cross(image)
    if found is None:
        return None
    return float(found.x), float(found.y)


def tip_finder(nominal: NominalGeometry) -> MarkFinder:
    """Nozzle-tip finder for the bottom camera: the bright disc of the nominal tip size."""
    radius_px = nominal.nozzle_tip_diameter_mm / 2.0 / nominal.bottom_pixel_mm

    def find(image: np.ndarray) -> tuple[float, float] | None:
        found = locate_disc(image, min_radius_px=0.6 * radius_px, max_radius_px=1.6 * radius_px)
        return None if found is None else (found[0], found[1])

    return find


def theta_play(turn: Callable[[float], None], read_angle: Callable[[], float], centre: float,
               travel: float, repeats: int) -> float:
    """Lost motion of theta (deg, >= 0) seen through ``read_angle`` (deg, of something the
    nozzle turns: a die on it, seen by the up-looking camera).

    ``turn(angle)`` moves theta and waits. Theta goes to ``centre`` from ``centre - travel``
    (the last motion +: the load lags by half the play) and from ``centre + travel`` (ahead by
    half), ``repeats`` times each; the play is the mean reading from above minus the mean from
    below. Only differences of readings count, so ``read_angle`` needs no absolute zero.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    if not travel > 0:
        raise ValueError(f"travel must be > 0 deg, got {travel}")
    seen: dict[int, list[float]] = {1: [], -1: []}
    for _ in range(repeats):
        for side in (-1, 1):
            turn(centre + side * travel)
            turn(centre)
            seen[side].append(read_angle())
    return max(0.0, float(np.mean(seen[1]) - np.mean(seen[-1])))


@dataclass(frozen=True)
class _Seen:
    """A located mark: ``uv`` px in the whole ``image``; ``box`` (x0, y0, width, height) px
    the window searched; ``what`` names the look in messages."""

    uv: np.ndarray
    image: np.ndarray
    box: tuple[int, int, int, int]
    what: str


@dataclass(frozen=True)
class _Grid:
    """One camera's grid: each point's look, the head readings there (N, 2) mm, and the
    mark's drift in the image at its time (N, 2) px, from the references (step 1)."""

    seen: list[_Seen]
    heads: np.ndarray
    drift_px: np.ndarray


def grid_drift_px(times: np.ndarray, ref_times: np.ndarray, ref_uv: np.ndarray) -> np.ndarray:
    """Where the mark seen at the image centre at ``ref_times`` (s) had moved (px, from the
    first reference) at each of ``times``: linear between the references, held beyond them."""
    moved = ref_uv - ref_uv[0]
    return np.column_stack([np.interp(times, ref_times, moved[:, k]) for k in (0, 1)])


class _Routine:
    """One run of the routine against one station (keeps its own measurements)."""

    def __init__(self, station: Any, nominal: NominalGeometry, log: Log, plan: CalibrationPlan,
                 cross: MarkFinder, tip: MarkFinder, time_scale: float = 1.0) -> None:
        if not time_scale > 0:
            raise CalibrationError(f"time_scale must be > 0, got {time_scale}")
        self.time_scale = time_scale  # machine s per wall s (a simulator's; 1 on a machine)
        self.st = station
        self.g = nominal
        self.log = log
        self.plan = plan
        self.cross = cross
        self.tip = tip
        self.nominal_cal = nominal_calibration(nominal)
        tw, th = nominal.top_image_size
        bw, bh = nominal.bottom_image_size
        self.top_centre = np.array([(tw - 1) / 2.0, (th - 1) / 2.0])
        self.bottom_centre = np.array([(bw - 1) / 2.0, (bh - 1) / 2.0])
        self.top_half = np.array([tw / 2.0, th / 2.0])
        self.bottom_half = np.array([bw / 2.0, bh / 2.0])
        self._approach = None if plan.approach_mm <= 0.0 else BacklashPlan(
            {name: AxisBacklash("one_sided", plan.approach_mm) for name in ("x", "y")})
        self._forget_direction()  # the direction the axes last moved in is not known
        self._started = time.monotonic()
        #: wall s since the start at which each step ended (``details["step_end_s"]``)
        self.step_end_s: dict[str, float] = {}

    # --- motion and imaging ------------------------------------------------------------------
    def axis(self, name: str) -> Any:
        return self.st.axes[name]

    def z_safe_travel(self) -> None:
        z = self.axis("z")
        move_together({z: self.g.z_travel})
        wait_all([z], self.plan.move_timeout_s)

    def move_xy(self, xy: Sequence[float] | np.ndarray, what: str,
                one_sided: bool = True) -> None:
        """Move the head to ``xy`` (mm) at travel height and wait until it is still; with
        ``one_sided`` (and ``plan.approach_mm`` > 0) the last leg travels + in x and y."""
        z = self.axis("z").position
        if z < self.g.z_safe:
            raise CalibrationError(
                f"{what}: z is at {z:.3f} mm, below the safe height {self.g.z_safe} mm; "
                "no XY move made"
            )
        ax, ay = self.axis("x"), self.axis("y")
        target = {"x": float(xy[0]), "y": float(xy[1])}
        if one_sided and self._approach is not None:
            first, _ = self._approach.approach(target, {"x": ax.position, "y": ay.position})
            if first is not None:
                move_together({ax: first["x"], ay: first["y"]}, velocity=self.plan.xy_velocity)
                wait_all([ax, ay], self.plan.move_timeout_s)
        else:
            self._forget_direction()
        move_together({ax: target["x"], ay: target["y"]}, velocity=self.plan.xy_velocity)
        wait_all([ax, ay], self.plan.move_timeout_s)
        if self.plan.still_um > 0.0:
            try:
                wait_until_still([ax, ay], self.plan.still_um / 1000.0, self.plan.still_hold_s,
                                 self.time_scale, self.plan.move_timeout_s)
            except StillnessTimeoutError as exc:
                raise CalibrationError(f"{what}: {exc}") from exc

    def _forget_direction(self) -> None:
        """After moves in either direction: the next one-sided move approaches from below."""
        if self._approach is not None:
            self._approach.direction.update(x=-1, y=-1)

    def move_theta(self, theta: float) -> None:
        t = self.axis("theta")
        move_together({t: float(theta)})
        wait_all([t], self.plan.move_timeout_s)

    def head(self) -> np.ndarray:
        return np.array([self.axis("x").position, self.axis("y").position])

    def look(self, camera: str, finder: MarkFinder, what: str,
             expect: np.ndarray | None = None) -> np.ndarray:
        """Grab and locate (px); with ``expect`` (px) only a window around it is searched."""
        return self.see(camera, finder, what, expect).uv

    def see(self, camera: str, finder: MarkFinder, what: str,
            expect: np.ndarray | None = None) -> _Seen:
        """:meth:`look`, keeping the frame and the window searched."""
        image = self.st.cameras[camera].grab(timeout=self.plan.grab_timeout_s).image
        h, w = image.shape
        box = (0, 0, w, h)
        if expect is not None:
            half = self.plan.window_px // 2
            box = (int(np.clip(round(expect[0]) - half, 0, max(w - 2 * half, 0))),
                   int(np.clip(round(expect[1]) - half, 0, max(h - 2 * half, 0))),
                   min(2 * half, w), min(2 * half, h))
        x0, y0, bw, bh = box
        return _Seen(self._found(finder(image[y0:y0 + bh, x0:x0 + bw]), box, what), image,
                     box, what)

    def _found(self, found: tuple[float, float] | None, box: tuple[int, int, int, int],
               what: str) -> np.ndarray:
        if found is None:
            h = self.head()
            raise CalibrationAbortedError(
                f"{what} not found (head at x={h[0]:.4f}, y={h[1]:.4f} mm); calibration "
                "aborted, nothing moved after this point"
            )
        return np.array([found[0] + box[0], found[1] + box[1]], dtype=np.float64)

    def refit_straightened(self, grid: _Grid, fit: PixelToStage, finder: MarkFinder,
                           xy: np.ndarray, centre: np.ndarray, norm: float,
                           passes: int) -> tuple[PixelToStage, np.ndarray]:
        """Locate each grid point again on its frame straightened with ``fit``'s distortion
        and refit, ``passes`` times: (fit, uv px, drift taken off)."""
        uv = np.array([s.uv for s in grid.seen]) - grid.drift_px
        if fit.k1 == 0.0 and fit.k2 == 0.0:
            return fit, uv
        for _ in range(passes):
            ideal = np.array([self._found(finder(fit.straightened(s.image, s.box)), s.box,
                                          f"{s.what} (on the straightened frame)")
                              for s in grid.seen])
            uv = fit.distort(ideal) - grid.drift_px
            fit = self.fit(uv, xy, centre, norm)
        return fit, uv

    # --- steps -------------------------------------------------------------------------------
    def top_grid(self) -> tuple[PixelToStage, np.ndarray, np.ndarray, np.ndarray]:
        """Fiducial grid: (pixel -> minus head fit, uv, heads, fiducial - camera offset)."""
        self.st.io.set_light("top", self.plan.light_top)
        nominal_top = self.nominal_cal.top.matrix
        start = np.array(self.nominal_cal.head_for_camera_at(*self.g.fiducial_xy))
        self.move_xy(start, "top camera, fiducial search")
        uv0 = self.look("top", self.cross, "top camera: machine fiducial at the start position")
        # head that puts the fiducial on the centre pixel (nominal scale is good enough here)
        centre_head = start + nominal_top @ (uv0 - self.top_centre)
        grid = self.visit_grid("top", self.cross, "machine fiducial", self.top_centre,
                               self.top_half * self.plan.top_span,
                               lambda offset: centre_head - nominal_top @ offset)
        fit, uv = self.grid_fit("top camera", "fiducial", grid, self.cross, -grid.heads,
                                self.top_centre, self.top_half[0],
                                self.plan.straighten_passes)
        return fit, uv, grid.heads, -fit.offset

    def visit_grid(self, camera: str, finder: MarkFinder, mark: str, centre: np.ndarray,
                   half: np.ndarray, head_for: Callable[[np.ndarray], np.ndarray]) -> _Grid:
        """See the mark at the ``n x n`` grid of image offsets within ``half`` (px) of
        ``centre``, row by row, with the head at ``head_for(offset)``; and at the image centre
        before the first row and after each row (step 1's drift references)."""
        n = self.plan.grid
        steps = np.linspace(-1.0, 1.0, n)
        seen: list[_Seen] = []
        heads, times, ref_times, ref_uv = [], [], [], []

        def reference(after: str) -> None:
            what = f"{camera} camera: {mark} at the image centre, {after}"
            self.move_xy(head_for(np.zeros(2)), what)
            ref_uv.append(self.look(camera, finder, what, centre))
            ref_times.append(time.monotonic())

        reference("before the grid")
        for r in range(n):
            for c in range(n):
                offset = np.array([steps[c], steps[r]]) * half
                what = f"{camera} camera: {mark} at grid point (row {r}, col {c}) of {n}x{n}"
                self.move_xy(head_for(offset), what)
                seen.append(self.see(camera, finder, what, centre + offset))
                heads.append(self.head())
                times.append(time.monotonic())
            reference(f"after row {r}")
        return _Grid(seen, np.array(heads), grid_drift_px(np.array(times), np.array(ref_times),
                                                          np.array(ref_uv)))

    def grid_fit(self, camera: str, mark: str, grid: _Grid, finder: MarkFinder,
                 xy: np.ndarray, centre: np.ndarray, norm: float,
                 passes: int) -> tuple[PixelToStage, np.ndarray]:
        """Fit the grid (each point less the drift of its time), then ``passes`` times again
        on frames straightened with the fit (:meth:`refit_straightened`): (fit, uv px)."""
        first = self.fit(np.array([s.uv for s in grid.seen]) - grid.drift_px, xy, centre, norm)
        fit, uv = self.refit_straightened(grid, first, finder, xy, centre, norm, passes)
        n = self.plan.grid
        drift = float(np.max(np.linalg.norm(grid.drift_px, axis=1)))
        self.log(f"{camera}: {n}x{n} {mark} grid fitted, rms {fit.rms_mm * 1e3:.3f} um, max "
                 f"{fit.max_mm * 1e3:.3f} um, k1 {fit.k1:.6f} (first fit: rms "
                 f"{first.rms_mm * 1e3:.3f} um, k1 {first.k1:.6f}); the mark drifted up to "
                 f"{drift:.3f} px in the image during the grid")
        return fit, uv

    def backlash(self, top_fit: PixelToStage) -> dict[str, float]:
        """Play of x and y (mm): the fiducial seen after approaching one position from above
        and from below (step 5 of the module doc)."""
        centre = -top_fit.apply(self.top_centre)[0]  # head with the fiducial on the centre
        play: dict[str, float] = {}
        for index, name in enumerate(("x", "y")):
            seen: dict[int, list[float]] = {1: [], -1: []}
            for _ in range(self.plan.backlash_repeats):
                for side in (1, -1):
                    away = centre.copy()
                    away[index] += side * self.plan.backlash_travel_mm
                    what = f"backlash of {name}: fiducial approached from {'+-'[side < 0]}"
                    self.move_xy(away, what, one_sided=False)
                    self.move_xy(centre, what, one_sided=False)
                    uv = self.look("top", self.cross, what, self.top_centre)
                    # head + fit(uv) is 0 where the readings are the load's position
                    seen[side].append(float(self.head()[index] + top_fit.apply(uv)[0][index]))
            value = float(np.mean(seen[-1]) - np.mean(seen[1]))
            play[name] = max(0.0, value)
        self.log(f"backlash: x {play['x'] * 1e3:.2f} um, y {play['y'] * 1e3:.2f} um")
        return play

    def bottom_grid(self) -> tuple[PixelToStage, np.ndarray, np.ndarray]:
        """Nozzle-tip grid at theta 0: (pixel -> head fit, uv, heads)."""
        self.st.io.set_light("bottom", self.plan.light_bottom)
        nominal_bottom = self.nominal_cal.bottom.matrix
        self.move_theta(0.0)
        start = np.array(self.g.bottom_camera_xy)
        self.move_xy(start, "bottom camera, nozzle tip search")
        uv0 = self.look("bottom", self.tip, "bottom camera: nozzle tip at the start position")
        centre_head = start - nominal_bottom @ (uv0 - self.bottom_centre)
        grid = self.visit_grid("bottom", self.tip, "nozzle tip", self.bottom_centre,
                               self.bottom_half * self.plan.bottom_span,
                               lambda offset: centre_head + nominal_bottom @ offset)
        # the tip finder fits a circle, which the lens leaves centred: nothing to straighten
        fit, uv = self.grid_fit("bottom camera", "nozzle-tip", grid, self.tip, grid.heads,
                                self.bottom_centre, self.bottom_half[0], 0)
        return fit, uv, grid.heads

    def theta_turn(self, bottom_fit: PixelToStage) -> dict[str, Any]:
        """Full turn over the bottom camera: run-out vector at theta 0 and fit residuals."""
        centre_head = bottom_fit.apply(self.bottom_centre)[0]
        self.move_xy(centre_head, "theta turn")
        head = self.head()
        thetas = np.linspace(-180.0, 180.0, self.plan.theta_steps, endpoint=False)
        points = []
        for k, theta in enumerate(thetas):
            self.move_theta(float(theta))
            what = (f"bottom camera: nozzle tip at theta step {k + 1} of {len(thetas)} "
                    f"({theta:.1f} deg)")
            uv = self.look("bottom", self.tip, what, self.bottom_centre)
            points.append(bottom_fit.apply(uv)[0])
        self.move_theta(0.0)
        q = np.array(points)
        a = np.radians(thetas)
        cos, sin = np.cos(a), np.sin(a)
        one, zero = np.ones_like(a), np.zeros_like(a)
        design = np.vstack([np.column_stack([one, zero, cos, -sin]),
                            np.column_stack([zero, one, sin, cos])])
        sol, *_ = np.linalg.lstsq(design, np.concatenate([q[:, 0], q[:, 1]]), rcond=None)
        resid = np.concatenate([q[:, 0], q[:, 1]]) - design @ sol
        axis_in_fit, runout = sol[:2], sol[2:]
        # with theta at 0 the tip is at head + runout, and the grid fit says it is at head
        closure = (axis_in_fit + runout) - head
        cx, cy, radius, circle_res = fit_circle(q)
        self.log(f"theta: run-out {np.linalg.norm(runout) * 1e3:.2f} um at "
                 f"{math.degrees(math.atan2(runout[1], runout[0])):.1f} deg, circle fit "
                 f"r = {radius * 1e3:.2f} um")
        return {
            "runout": runout, "thetas": thetas, "points": q,
            "rms_mm": float(np.sqrt(np.mean(resid**2)) * math.sqrt(2.0)),
            "closure_mm": float(np.linalg.norm(closure)),
            "circle": (cx, cy, radius, float(np.sqrt(np.mean(circle_res**2)))),
        }

    def reticle(self, top_rel: PixelToStage, reticle_xy: np.ndarray) -> dict[str, Any]:
        """Camera offset from the reticle, located twice (the second time re-centred)."""
        self.st.io.set_light("top", self.plan.light_top)
        offset = np.array(self.g.top_camera_offset)
        seen = []
        for attempt in ("first look", "re-centred"):
            head = reticle_xy - offset
            what = f"top camera: reticle on the bottom camera window ({attempt})"
            self.move_xy(head, what)
            uv = self.look("top", self.cross, what)
            offset = reticle_xy - self.head() - top_rel.apply(uv)[0]
            seen.append((uv, offset))
        shift = float(np.linalg.norm(seen[1][1] - seen[0][1]))
        return {"offset": seen[1][1], "uv": seen[1][0], "recentre_shift_mm": shift}

    def fiducial(self, top: PixelToStage, grid_estimate: np.ndarray) -> tuple[np.ndarray, float]:
        """The fiducial's position (mm), seen at the image centre right after the reticle, and
        its distance (mm) from the top grid's estimate. The grid gives the fiducial less the
        camera offset at the grid's time, the reticle the offset now: on a machine still
        warming up the camera drifts between the two (2.5-3 um on realistic's first two
        minutes), so the fiducial is seen again with the offset it is combined with."""
        head = grid_estimate - top.offset  # the camera's axis over the estimate
        what = "top camera: machine fiducial at the image centre, after the reticle"
        self.move_xy(head, what)
        uv = self.look("top", self.cross, what, self.top_centre)
        seen = top.apply(uv)[0] + self.head()
        return seen, float(np.linalg.norm(seen - grid_estimate))

    def _step_done(self, name: str) -> None:
        """Record the wall time (s since the routine started) at which step ``name`` ended."""
        self.step_end_s[name] = round(time.monotonic() - self._started, 3)

    def theta_backlash(self, cal: StationCalibration) -> float:
        """Play of theta (deg) with a borrowed die (step 6 of the module doc); the die is put
        back where it was picked."""
        from controller.die_vision import TeachError, square_pose

        die_xy = self.plan.theta_die
        if die_xy is None:
            raise CalibrationError("theta backlash: no plan.theta_die to borrow")
        io = self.st.io
        self.st.io.set_light("top", self.plan.light_top)
        self.move_theta(0.0)
        self.move_xy(cal.head_for_camera_at(*die_xy), "theta backlash: top camera over the die")
        image = self.st.cameras["top"].grab(timeout=self.plan.grab_timeout_s).image
        side_top = self.plan.theta_die_mm / self.g.top_pixel_mm
        side_bottom = self.plan.theta_die_mm / self.g.bottom_pixel_mm
        try:
            u, v, _ = square_pose(image, side_top)
        except TeachError as exc:
            raise CalibrationAbortedError(
                f"theta backlash: no die of {self.plan.theta_die_mm:g} mm at x={die_xy[0]:.3f}, "
                f"y={die_xy[1]:.3f} mm ({exc}); calibration aborted, nothing moved after "
                "this point") from exc
        head = self.head()
        x, y = cal.top_point(u, v, float(head[0]), float(head[1]))
        pick_head = cal.head_for_tip_at(x, y, 0.0)
        self.move_xy(pick_head, "theta backlash: nozzle over the die")
        self._z_to(self.g.z_pick)
        io.set_vacuum(True)
        held = self._wait_vacuum()
        self.z_safe_travel()
        if not held:
            io.set_vacuum(False)
            raise CalibrationAbortedError(
                f"theta backlash: the die at x={x:.3f}, y={y:.3f} mm was not picked (vacuum "
                f"below {self.plan.vacuum_sealed_kpa:g} kPa); calibration aborted")
        try:
            self.st.io.set_light("bottom", self.plan.light_bottom)
            cam_xy = cal.reticle if cal.reticle is not None else self.g.bottom_camera_xy
            self.move_xy(cal.head_for_tip_at(cam_xy[0], cam_xy[1], 0.0),
                         "theta backlash: die over the up-looking camera")

            first: list[float] = []

            def read_angle() -> float:
                """The die outline's machine angle (deg), unwrapped near the first reading."""
                frame = self.st.cameras["bottom"].grab(timeout=self.plan.grab_timeout_s)
                try:
                    angle = cal.bottom_angle(square_pose(frame.image, side_bottom)[2])
                except TeachError as exc:
                    raise CalibrationAbortedError(
                        f"theta backlash: die outline not seen on the nozzle ({exc})") from exc
                if not first:
                    first.append(angle)
                return first[0] + fold90(angle - first[0])

            play = theta_play(self.move_theta, read_angle, 0.0,
                              self.plan.theta_backlash_travel_deg, self.plan.backlash_repeats)
        finally:
            self.move_theta(-self.plan.theta_backlash_travel_deg)
            self.move_theta(0.0)
            self.move_xy(pick_head, "theta backlash: the die back where it was")
            self._z_to(self.g.z_pick)
            io.set_vacuum(False)
            self.z_safe_travel()
        self.log(f"backlash: theta {play:.4f} deg (die at {x:.3f}, {y:.3f} mm, put back)")
        return play

    def vibration(self) -> dict[str, dict[str, Any]]:
        """Structural mode per axis of ``plan.vibration_axes`` (step 7): the mode's fields and
        the fit's quality, or ``{"not_measured": reason}``."""
        out: dict[str, dict[str, Any]] = {}
        for name in self.plan.vibration_axes:
            axis = self.axis(name)
            travel = (self.plan.vibration_travel_deg if name == "theta"
                      else self.plan.vibration_travel_mm)
            velocity = getattr(axis, "default_velocity", None)
            accel = getattr(axis, "default_accel", None)
            limits = getattr(axis, "limits", None)  # a guarded axis: soft limits and maxima
            if limits is not None:
                if axis.position + travel > limits.maximum:
                    travel = -travel
                velocity = min(velocity or math.inf, limits.max_velocity)
                accel = min(accel or math.inf, limits.max_accel)
            if not (velocity and accel and math.isfinite(velocity) and math.isfinite(accel)):
                out[name] = {"not_measured": f"axis {name} has no default velocity and "
                                             "acceleration"}
                continue
            try:
                mode, fit = measure_mode(
                    axis, travel, float(velocity), float(accel),
                    self.time_scale, self.plan.vibration_record_s,
                    self.plan.move_timeout_s)
            except VibrationMeasurementError as exc:
                out[name] = {"not_measured": str(exc)}
                self.log(f"vibration of {name}: not measured: {exc}")
                continue
            unit = "deg" if name == "theta" else "mm"
            out[name] = {**mode.to_dict(), "r2": fit.r2,
                         "samples_per_period": fit.samples_per_period,
                         "amplitude": fit.amplitude, "travel": travel, "unit": unit}
            small = "mdeg" if unit == "deg" else "um"  # thousandths of the axis unit
            self.log(f"vibration of {name}: {mode.frequency_hz:.1f} Hz, damping "
                     f"{mode.damping_ratio:.3f}, ringing {fit.amplitude * 1e3:.1f} {small} after "
                     f"a {abs(travel):g} {unit} move (fit R^2 {fit.r2:.3f})")
        self._forget_direction()
        return out

    def _z_to(self, height: float) -> None:
        z = self.axis("z")
        move_together({z: float(height)})
        wait_all([z], self.plan.move_timeout_s)

    def _wait_vacuum(self) -> bool:
        """Poll the nozzle vacuum until it reads sealed (True) or a second passes (False)."""
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            if float(self.st.io.vacuum_kpa()) >= self.plan.vacuum_sealed_kpa:
                return True
            time.sleep(0.005)
        return False

    def fit(self, uv: np.ndarray, xy: np.ndarray, centre: np.ndarray,
            norm: float) -> PixelToStage:
        terms = self.plan.radial_terms
        return fit_pixel_to_stage(uv, xy, centre=centre, norm_px=float(norm),
                                  distortion=terms > 0, radial_terms=max(terms, 1))

    # --- the whole routine -------------------------------------------------------------------
    def run(self, station_id: str) -> StationCalibration:
        self.plan.check()
        self.log("calibration: z to travel height")
        self.z_safe_travel()
        top_fit, top_uv, top_heads, fid_minus_cam = self.top_grid()
        self._step_done("top grid")
        play = self.backlash(top_fit)
        self._step_done("backlash")
        vibration = self.vibration()
        self._step_done("vibration")
        bottom_fit, bottom_uv, bottom_heads = self.bottom_grid()
        self._step_done("bottom grid")
        theta = self.theta_turn(bottom_fit)
        self._step_done("theta turn")
        runout = theta["runout"]
        bottom = bottom_fit.with_offset(bottom_fit.offset + runout)
        reticle_xy = bottom.apply(self.bottom_centre)[0]
        top_rel = top_fit.with_offset((0.0, 0.0))
        ret = self.reticle(top_rel, reticle_xy)
        top = top_fit.with_offset(ret["offset"])
        fiducial, fiducial_shift = self.fiducial(top, fid_minus_cam + ret["offset"])
        self._step_done("reticle and fiducial")
        skew_top, skew_bottom = -top.shear_deg, -bottom.shear_deg
        skew = 0.5 * (skew_top + skew_bottom)
        self.log(f"camera offset {ret['offset'][0]:.4f}, {ret['offset'][1]:.4f} mm; fiducial "
                 f"{fiducial[0]:.4f}, {fiducial[1]:.4f} mm; gantry skew ~{skew:.4f} deg")
        residuals = {
            "top_rms_um": top.rms_mm * 1e3, "top_max_um": top.max_mm * 1e3,
            "bottom_rms_um": bottom.rms_mm * 1e3, "bottom_max_um": bottom.max_mm * 1e3,
            "theta_rms_um": theta["rms_mm"] * 1e3,
            "theta_closure_um": theta["closure_mm"] * 1e3,
            "reticle_recentre_um": ret["recentre_shift_mm"] * 1e3,
            "fiducial_since_grid_um": fiducial_shift * 1e3,
            "skew_disagreement_deg": abs(skew_top - skew_bottom),
        }
        if self.plan.theta_die is not None:
            play["theta"] = self.theta_backlash(StationCalibration(
                version=CALIBRATION_VERSION, station_id=station_id, created=utc_now_iso(),
                software_version=software_version(), residuals={},
                fiducial=(float(fiducial[0]), float(fiducial[1])), top=top, bottom=bottom,
                runout=(float(runout[0]), float(runout[1])),
                reticle=(float(reticle_xy[0]), float(reticle_xy[1]))))
            self._step_done("theta backlash")
        cx, cy, radius, circle_rms = theta["circle"]
        details = {
            "plan": asdict(self.plan),
            "nominal_geometry": self.g.to_mapping(),
            "top_grid": {"uv_px": top_uv.tolist(), "head_mm": top_heads.tolist()},
            "bottom_grid": {"uv_px": bottom_uv.tolist(), "head_mm": bottom_heads.tolist()},
            "theta_turn": {"theta_deg": theta["thetas"].tolist(),
                           "tip_in_grid_frame_mm": theta["points"].tolist(),
                           "circle_centre_mm": [cx, cy], "circle_radius_um": radius * 1e3,
                           "circle_rms_um": circle_rms * 1e3},
            "reticle_uv_px": ret["uv"].tolist(),
            "gantry_skew_estimates_deg": {"top_camera": skew_top, "bottom_camera": skew_bottom},
            "runout_radius_um": float(np.linalg.norm(runout) * 1e3),
            "runout_phase_deg": math.degrees(math.atan2(runout[1], runout[0])),
            "backlash": play,
            "vibration": vibration,
            "flat_fields": flat_field_cameras(self.st),
            "flat_field_ids": flat_field_ids(self.st),
        }
        cal = StationCalibration(
            version=CALIBRATION_VERSION, station_id=station_id, created=utc_now_iso(),
            software_version=software_version(), residuals=residuals,
            fiducial=(float(fiducial[0]), float(fiducial[1])), top=top, bottom=bottom,
            runout=(float(runout[0]), float(runout[1])), theta_ref_deg=0.0,
            reticle=(float(reticle_xy[0]), float(reticle_xy[1])), gantry_skew_deg=skew,
            details=details,
        )
        details["drift_reference"] = self.drift_reference(cal)
        self._step_done("drift reference")
        details["step_end_s"] = dict(self.step_end_s)
        return cal

    def drift_reference(self, cal: StationCalibration) -> dict[str, Any]:
        """Step 9: the fiducial and the reticle seen as a drift check sees them (each at the
        image centre, approached from below in x and y as the one-sided approach does), in
        ``cal``'s model (mm): what the drift check's scale is measured against; with the IO
        board's temperature then (deg C, None without a sensor)."""
        self.st.io.set_light("top", self.plan.light_top)
        reference: dict[str, Any] = {"temperature_c": None}
        reader = getattr(self.st.io, "temperature_c", None)
        if reader is not None:
            try:
                reference["temperature_c"] = float(reader())
            except DriverError as exc:
                self.log(f"drift reference: temperature not read ({exc})")
        for name, mark in (("fiducial", cal.fiducial), ("reticle", cal.reticle)):
            if mark is None:
                continue
            head = np.array(cal.head_for_camera_at(*mark))
            what = f"drift reference: top camera over the {name}"
            self.move_xy(head, what)
            uv = self.look("top", self.cross, what, self.top_centre)
            hx, hy = self.head()
            reference[f"{name}_mm"] = list(cal.top_point(float(uv[0]), float(uv[1]),
                                                         float(hx), float(hy)))
        return reference


def run_calibration(
    station: Any,
    nominal: NominalGeometry,
    log: Log,
    plan: CalibrationPlan | None = None,
    station_id: str = "station",
    cross_finder: MarkFinder | None = None,
    tip_finder_fn: MarkFinder | None = None,
    time_scale: float = 1.0,
) -> StationCalibration:
    """Run the whole routine on a connected, homed ``station`` (drivers.station.Station).

    ``log`` receives one line per step. Raises :class:`CalibrationAbortedError` when a mark is not
    found (nothing moves after that), :class:`CalibrationError` on an unsafe state or a bad
    plan, and driver errors (drivers.errors.DriverError) as they come. ``time_scale``: machine
    s per wall s of the station (a simulator's; the ring-down of step 7 is timed with it).
    """
    routine = _Routine(station, nominal, log, plan or CalibrationPlan(),
                       cross_finder or find_cross, tip_finder_fn or tip_finder(nominal),
                       time_scale)
    return routine.run(station_id)


# --- drift check ---------------------------------------------------------------------------
@dataclass(frozen=True)
class DriftResult:
    """Outcome of a drift check: ``error_mm`` is the distance between the fiducial as seen now
    and as calibrated (``math.inf`` if it was not found)."""

    ok: bool
    error_mm: float
    message: str


def check_drift(
    station: Any,
    cal: StationCalibration,
    tolerance_mm: float,
    cross_finder: MarkFinder | None = None,
    move_timeout_s: float = 10.0,
    grab_timeout_s: float = 3.0,
    z_safe: float = -1.0,
) -> DriftResult:
    """Put the top camera over the calibrated fiducial, locate it once, compare.

    ``ok`` is False (with a message saying to recalibrate) when the error exceeds
    ``tolerance_mm`` or the fiducial is not found. z must already be at or above ``z_safe``.
    """
    if not tolerance_mm > 0:
        raise ValueError(f"tolerance_mm must be > 0, got {tolerance_mm}")
    finder = cross_finder or find_cross
    ax, ay, az = station.axes["x"], station.axes["y"], station.axes["z"]
    if az.position < z_safe:
        raise CalibrationError(
            f"drift check: z is at {az.position:.3f} mm, below the safe height {z_safe} mm"
        )
    hx, hy = cal.head_for_camera_at(*cal.fiducial)
    move_together({ax: hx, ay: hy})
    wait_all([ax, ay], move_timeout_s)
    frame = station.cameras["top"].grab(timeout=grab_timeout_s)
    found = finder(frame.image)
    if found is None:
        return DriftResult(False, math.inf, "drift check: machine fiducial not found where the "
                           "calibration puts it; recalibrate (chipcell calibrate)")
    x, y = cal.top_point(found[0], found[1], ax.position, ay.position)
    error = math.hypot(x - cal.fiducial[0], y - cal.fiducial[1])
    if error > tolerance_mm:
        return DriftResult(False, error, f"drift check: fiducial {error * 1e3:.1f} um from its "
                           f"calibrated position (tolerance {tolerance_mm * 1e3:.1f} um); "
                           "recalibrate (chipcell calibrate)")
    return DriftResult(True, error, f"drift check: fiducial within {error * 1e3:.1f} um")


# --- command line --------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="chipcell calibrate",
                                description="Calibrate the station's cameras, nozzle and theta.")
    p.add_argument("--config", required=True, help="station.toml")
    p.add_argument("--out", help="calibration file to write (default: [calibration] path)")
    p.add_argument("--ready", help="file with a running chipcell-sim's ready line: its "
                   "endpoints replace station.toml's [drivers], and its time scale is used")
    p.add_argument("--grid", type=int, default=CalibrationPlan.grid, help="grid size n (n x n)")
    p.add_argument("--theta-steps", type=int, default=CalibrationPlan.theta_steps)
    p.add_argument("--theta-die", metavar="X,Y", help="machine position (mm) of a spare or "
                   "inked die the routine may pick to measure theta's backlash (it is put back)")
    p.add_argument("--still-um", type=float, default=CalibrationPlan.still_um,
                   help="each XY move ends once x and y have stayed within this band (um, "
                        f"peak to peak) for {CalibrationPlan.still_hold_s * 1000:g} ms; wider "
                        "than the encoders' dither (0: the drives' in-position only)")
    p.add_argument("--no-home", action="store_true", help="axes are already homed")
    p.add_argument("--warm-up", type=float, metavar="K_PER_MIN",
                   help="first wait until the IO board's temperature changes by at most this "
                        "many K/min over --warm-up-window-s (controller.warm_up)")
    p.add_argument("--warm-up-window-s", type=float, default=WarmUpPlan.window_s,
                   help="machine s over which the warm-up rate is judged")
    p.add_argument("--warm-up-timeout-min", type=float, default=WarmUpPlan.timeout_s / 60.0,
                   help="machine minutes after which a machine still warming aborts (exit 4)")
    return p


def _warm_up_plan(args: argparse.Namespace) -> WarmUpPlan | None:
    """The --warm-up options as a checked plan (None without --warm-up)."""
    if args.warm_up is None:
        return None
    plan = WarmUpPlan(rate_k_per_min=args.warm_up, window_s=args.warm_up_window_s,
                      poll_s=min(WarmUpPlan.poll_s, args.warm_up_window_s),
                      timeout_s=args.warm_up_timeout_min * 60.0)
    plan.check()
    return plan


def _xy(text: str) -> tuple[float, float]:
    """``"X,Y"`` (mm) as a pair; ValueError naming --theta-die if it is not two numbers."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        x, y = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(f"--theta-die must be X,Y in mm, got {text!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"--theta-die must be finite, got {text!r}")
    return x, y


def home_axes(station: Any, log: Log) -> None:
    """Enable z, theta, x, y in that order and home each one not homed (``log`` says so)."""
    for name in ("z", "theta", "x", "y"):
        axis = station.axes[name]
        axis.enable()
        if not axis.status.homed:
            log(f"homing {name}")
            axis.home()


def main(argv: Sequence[str] | None = None) -> int:
    """`chipcell calibrate --config station.toml [--out FILE]`; returns the exit code
    (0 done, 2 bad config/arguments, 3 station/driver failure, 4 calibration aborted or the
    machine still warming after --warm-up-timeout-min)."""
    from controller.config import load_station_config
    from controller.demo.ready import connect_station, station_drivers
    from drivers.errors import DriverError

    args = _parser().parse_args(argv)

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    try:
        plan = CalibrationPlan(grid=args.grid, theta_steps=args.theta_steps,
                               theta_die=_xy(args.theta_die) if args.theta_die else None,
                               still_um=args.still_um)
        plan.check()
        warm_up = _warm_up_plan(args)
        config = load_station_config(args.config)
        drivers, time_scale = station_drivers(config.drivers, args.ready, args.config)
    except (ValueError, OSError, CalibrationError, WarmUpError) as exc:
        print(f"chipcell calibrate: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else config.calibration.path
    station = connect_station(drivers, "chipcell calibrate")
    if station is None:
        return 3
    try:
        corrected = install_flat_fields(station, config)
        if corrected:
            log(f"flat field divided out of camera {', '.join(corrected)}")
    except FlatFieldFileError as exc:
        station.close()
        print(f"chipcell calibrate: {exc}", file=sys.stderr)
        return 2
    try:
        if not args.no_home:
            home_axes(station, log)
        if warm_up is not None:
            wait_until_warm(station.io.temperature_c, warm_up, log, time_scale)
        cal = run_calibration(station, config.geometry, log, plan, config.station_id,
                              time_scale=time_scale)
    except (CalibrationAbortedError, WarmUpTimeoutError) as exc:
        print(f"chipcell calibrate: aborted: {exc}", file=sys.stderr)
        return 4
    except (CalibrationError, DriverError, ValueError, WarmUpError) as exc:
        print(f"chipcell calibrate: failed: {exc}", file=sys.stderr)
        return 3
    finally:
        station.close()
    try:
        save_calibration(cal, out)
    except OSError as exc:
        print(f"chipcell calibrate: cannot write {out}: {exc}", file=sys.stderr)
        return 3
    summary = {"file": str(out), "station_id": cal.station_id, "residuals": cal.residuals,
               "camera_offset_mm": list(cal.camera_offset), "fiducial_mm": list(cal.fiducial),
               "runout_mm": list(cal.runout), "gantry_skew_deg": cal.gantry_skew_deg,
               "top": {k: cal.top.to_dict()[k] for k in ("rotation_deg", "scale_x_um",
                                                         "scale_y_um", "shear_deg", "k1")},
               "bottom": {k: cal.bottom.to_dict()[k] for k in ("rotation_deg", "scale_x_um",
                                                               "scale_y_um", "shear_deg", "k1")}}
    print(json.dumps(summary, indent=1))
    return 0
