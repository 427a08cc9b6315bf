"""What the cycle works on: a unit (die + site) and what is known of it, targets, settings, errors.

Machine frame mm, angles deg CCW seen from above; timings in wall seconds unless named.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.vocabulary import FaultClass, UnitResult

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
        fault_class: FaultClass,
        message: str,
        step: str,
        source: Mapping[str, Any] | None = None,
        outcome: UnitResult | None = None,
    ) -> None:
        super().__init__(message)
        self.fault_class = fault_class
        self.step = step
        self.source = dict(source or {})
        self.outcome = outcome  # what the fault made of the unit, if decided (e.g. "dropped")


class CycleInterrupted(Exception):  # noqa: N818 (an interruption, not an error)
    """A motion wait of ``step`` was cancelled: the state left Execute (Hold, Stop, Abort or an
    interlock) and the drives were stopped. Not a fault: the unit goes on after recovery."""

    def __init__(self, step: str) -> None:
        super().__init__(f"step {step} interrupted")
        self.step = step


class StepTimeoutError(TimeoutError):
    """A step ran past its own timeout."""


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
    #: post-place feedback correction applied to the place target (dx um, dy um, dangle deg)
    place_correction: tuple[float, float, float] = (0.0, 0.0, 0.0)
    outcome: UnitResult | None = None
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
            "place_correction": list(self.place_correction),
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
    #: soft landing at place: the last ``touchdown_mm`` of Z's descent at ``touchdown_speed``
    #: mm/s at most (0 mm: one move at Z's profile limits)
    touchdown_mm: float = 0.0
    touchdown_speed: float = 10.0
    poll_s: float = 0.001
    camera_retries: int = 2
    grab_timeout: float = 2.0
    overlap: bool = True  # start the nozzle move while a frame is analysed (then correct)
    search_radius_mm: float = 0.35
    cross_reach_mm: float = 0.7  # half-size of the window searched for the cross (arms + slack)
    pixel_mm: float = 0.005  # nominal top-camera pixel size, for the search radius
    bottom_die_px: float = 180.0  # die side in up-looking camera pixels (nominal)
    #: a die-on-nozzle correction (measured minus pick estimate) beyond these is refused
    max_nozzle_correction_mm: float = 0.15
    max_nozzle_correction_deg: float = 2.0
    #: look at the placed die; its post-place offset beyond these is a place_verify fault
    verify_place: bool = True
    place_tolerance_mm: float = 0.020
    place_tolerance_deg: float = 0.2
    timeouts: Mapping[str, float] = field(default_factory=dict)
    default_timeout: float = 10.0

    def timeout(self, step: str) -> float:
        return float(self.timeouts.get(step, self.default_timeout))


@dataclass
class NozzleReference:
    """Up-looking camera reference taught at job start: image + the die's pixel pose in it."""

    image: np.ndarray
    u: float
    v: float
    angle: float
    #: correction added to the up-looking reading (nozzle frame mm, deg); (0, 0, 0): that
    #: camera's readings are absolute (tied to the top camera by the calibration's reticle,
    #: its angle by the tip grid) and see the die's shift and turn at pick. Anchoring them
    #: to the top camera's pick estimate of the first die carried that die's own angle error
    #: and pick slip into every later die (the theta bias of issue 11); what systematic part
    #: is left is measured at verify and corrected by the post-place feedback
    #: (:mod:`controller.job.feedback`). On nominal geometry (no calibration ties the cameras)
    #: the first die's pick estimate minus its reading.
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)


