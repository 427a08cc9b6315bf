"""Cycle observer that writes every step to the journal before it acts (write-ahead).

``step_started`` commits a ``begun`` step row (the release step names its site, so the journal's
site guard refuses a second placement on a site); ``step_done`` closes it and copies what the
step measured into the unit row (pick pose, nozzle offset, site pose, post-place offset).
Rebuilding a :class:`controller.cycle.UnitState` from the journal (:func:`unit_from_record`)
is what resume and in-process recovery use.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from controller.cycle import DieTarget, Pose, SiteTarget, UnitState
from controller.journal import Journal, StepStatus, UnitRecord

#: the step that may leave a die on its site (journaled with the site id)
RELEASE_STEP = "place"


def _unit_fields(unit: UnitState, step: str) -> dict[str, Any]:
    fields: dict[str, Any] = {}
    if step == "locate_die" and unit.die_pose is not None:
        fields.update(pick_x_mm=unit.die_pose.x, pick_y_mm=unit.die_pose.y,
                      pick_theta_deg=unit.die_pose.angle)
    if step in ("pick", "move_to_site") and unit.nozzle_offset is not None:
        fields.update(nozzle_dx_mm=unit.nozzle_offset[0], nozzle_dy_mm=unit.nozzle_offset[1],
                      nozzle_dtheta_deg=unit.nozzle_offset[2])
    if step == "locate_site" and unit.site_pose is not None:
        fields.update(site_id=unit.site.site_id, target_x_mm=unit.site_pose.x,
                      target_y_mm=unit.site_pose.y, target_theta_deg=unit.site_pose.angle)
    return fields


class JournalObserver:
    """Writes the cycle's steps to ``journal``; ``also`` observers hear the same hooks."""

    def __init__(self, journal: Journal, also: list[Any] | None = None) -> None:
        self.journal = journal
        self.also = list(also or [])
        self.open_step: int | None = None
        self.open_name: str | None = None

    def step_started(self, unit: UnitState, step: str) -> None:
        if unit.unit_id is None:
            raise ValueError(f"unit {unit.die.die_id} has no journal row")
        site = unit.site.site_id if step == RELEASE_STEP else None
        data = {"die": unit.die.die_id, "site": unit.site.site_id,
                "place_target": list(unit.place_target) if unit.place_target else None,
                "pick_theta": unit.pick_theta}
        self.open_step = self.journal.begin_step(unit.unit_id, step, data, site_id=site)
        self.open_name = step
        for obs in self.also:
            obs.step_started(unit, step)

    def frame(self, camera: str, step: str, image: Any) -> None:
        """Pass a grabbed frame on to the ``also`` observers that take frames (not journaled)."""
        for obs in self.also:
            hook = getattr(obs, "frame", None)
            if hook is not None:
                hook(camera, step, image)

    def step_done(self, unit: UnitState, step: str, seconds: float) -> None:
        if self.open_step is not None:
            self.journal.end_step(self.open_step, StepStatus.DONE, {"seconds": seconds})
            self.open_step = None
        fields = _unit_fields(unit, step)
        if fields and unit.unit_id is not None:
            self.journal.update_unit(unit.unit_id, **fields)
        for obs in self.also:
            obs.step_done(unit, step, seconds)

    def step_failed(self, unit: UnitState, message: str) -> None:
        """Close the open step after a fault: a release that happened stays ``done``."""
        if self.open_step is None:
            return
        happened = self.open_name == RELEASE_STEP and unit.released
        status = StepStatus.DONE if happened else StepStatus.FAILED
        self.journal.end_step(self.open_step, status, {"error": message})
        self.open_step = None

    def unit_verified(self, unit: UnitState) -> None:
        if unit.unit_id is not None and unit.post_place is not None:
            dx, dy, da = unit.post_place
            self.journal.update_unit(unit.unit_id, post_dx_mm=dx / 1000.0,
                                     post_dy_mm=dy / 1000.0, post_dtheta_deg=da)
        for obs in self.also:
            obs.unit_verified(unit)


def unit_from_record(
    rec: UnitRecord,
    site: SiteTarget,
    position: Callable[[int, int], tuple[float, float]],
) -> UnitState:
    """A UnitState carrying what the journal knows about ``rec`` (for resume)."""
    row, col = int(rec.wafer_row or 0), int(rec.wafer_col or 0)
    x, y = position(row, col)
    unit = UnitState(DieTarget(rec.die_id, row, col, x, y), site, unit_id=rec.unit_id)
    if rec.pick_x_mm is not None and rec.pick_y_mm is not None:
        unit.die_pose = Pose(rec.pick_x_mm, rec.pick_y_mm, rec.pick_theta_deg or 0.0)
    if rec.nozzle_dx_mm is not None and rec.nozzle_dy_mm is not None:
        unit.nozzle_offset = (rec.nozzle_dx_mm, rec.nozzle_dy_mm, rec.nozzle_dtheta_deg or 0.0)
    if rec.target_x_mm is not None and rec.target_y_mm is not None:
        unit.site_pose = Pose(rec.target_x_mm, rec.target_y_mm, rec.target_theta_deg or 0.0)
    return unit
