"""The pick-then-place cycle against fakes of the driver interfaces (manual clock)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import pytest

from controller.cycle import (
    STEP_NAMES,
    Cycle,
    CycleError,
    CycleSettings,
    UnitState,
)
from controller.vocabulary import FaultClass, UnitResult
from drivers.errors import CommunicationTimeout
from tests.unit.controller.cycle_fakes import (
    World,
    make_context,
    standard_world,
    unit_for,
)


class Recorder:
    def __init__(self, world: World) -> None:
        self.world = world
        self.log: list[tuple[str, str, int]] = []  # (hook, step, events seen so far)
        self.verified: list[UnitState] = []

    def step_started(self, unit: UnitState, step: str) -> None:
        self.log.append(("start", step, len(self.world.events)))

    def step_done(self, unit: UnitState, step: str, seconds: float) -> None:
        self.log.append(("done", step, len(self.world.events)))

    def unit_verified(self, unit: UnitState) -> None:
        self.verified.append(unit)


def run_one(world: World, die_id: str, site_id: str, **kw: Any) -> tuple[Cycle, UnitState]:
    cx = make_context(world, **kw)
    die = world.dies[die_id].pose
    site = world.crosses[site_id]
    # mapped / nominal positions a little off the truth, as from a wafer map
    unit = unit_for(die_id, site_id, (die.x + 0.02, die.y - 0.015), (site.x - 0.03, site.y + 0.02))
    cycle = Cycle(cx)
    cycle.run_unit(unit)
    cycle.finish()
    return cycle, unit


def test_good_die_lands_on_its_cross_with_runout_and_angles() -> None:
    world = standard_world()
    _, unit = run_one(world, "W1-R00C00", "S1-00")
    die = world.dies["W1-R00C00"]
    cross = world.crosses["S1-00"]
    assert unit.outcome == UnitResult.PLACED and die.state == "placed" and die.placed is not None
    assert math.hypot(die.placed.x - cross.x, die.placed.y - cross.y) < 1e-9
    assert die.placed.angle == pytest.approx(cross.angle, abs=1e-9)
    # the verify step saw it there: post-place offset ~0 um
    assert unit.post_place is not None
    assert max(abs(unit.post_place[0]), abs(unit.post_place[1])) < 1e-6
    assert world.violations == []


def test_every_step_runs_in_order_and_is_announced_before_it_acts() -> None:
    world = standard_world()
    rec = Recorder(world)
    cx = make_context(world, observer=rec)
    d, c = world.dies["W1-R00C02"].pose, world.crosses["S1-01"]
    unit = unit_for("W1-R00C02", "S1-01", (d.x, d.y), (c.x, c.y))
    cycle = Cycle(cx)
    cycle.run_unit(unit)
    starts = [s for hook, s, _ in rec.log if hook == "start"]
    assert starts == list(STEP_NAMES)
    # write-ahead: nothing physical happened for 'pick' before its start was announced
    pick_start = next(n for hook, s, n in rec.log if hook == "start" and s == "pick")
    assert "vacuum 1" not in world.events[:pick_start]
    place_start = next(n for hook, s, n in rec.log if hook == "start" and s == "place")
    assert "vacuum 0" not in world.events[pick_start:place_start]
    assert "vacuum 0" in world.events[place_start:]
    # the verify locate is deferred until the next move (or finish)
    assert rec.verified == []
    cycle.finish()
    assert rec.verified == [unit]
    assert set(unit.step_times) == set(STEP_NAMES)


def test_verify_locate_runs_while_the_next_move_is_under_way() -> None:
    world = standard_world()
    rec = Recorder(world)
    cx = make_context(world, observer=rec)
    cycle = Cycle(cx)
    d, c = world.dies["W1-R00C00"].pose, world.crosses["S1-00"]
    cycle.run_unit(unit_for("W1-R00C00", "S1-00", (d.x, d.y), (c.x, c.y)))
    d2 = world.dies["W1-R00C02"].pose
    events_before = len(world.events)
    cycle.run_unit(unit_for("W1-R00C02", "S1-01", (d2.x, d2.y), (c.x + 4, c.y)))
    assert len(rec.verified) == 1
    # the first unit's verification came after the second unit's first move started
    assert world.events[events_before].startswith("move")


def test_inked_die_is_skipped_without_touching_it() -> None:
    world = standard_world()
    _, unit = run_one(world, "W1-R00C01", "S1-00")
    assert unit.outcome == UnitResult.SKIPPED_BAD
    assert world.dies["W1-R00C01"].state == "on_wafer"
    assert "vacuum 1" not in world.events


def test_missing_die_is_a_die_not_found_fault_for_the_policy_to_retry() -> None:
    world = standard_world()
    world.dies["W1-R00C00"].missing = True
    with pytest.raises(CycleError) as info:
        run_one(world, "W1-R00C00", "S1-00")
    assert info.value.fault_class is FaultClass.DIE_NOT_FOUND
    assert info.value.step == "locate_die" and info.value.source == {"die": "W1-R00C00"}
    assert "vacuum 1" not in world.events


def test_no_vacuum_after_pick_raises_with_the_die_as_source_and_leaves_z_up() -> None:
    world = standard_world()
    world.dies["W1-R00C00"].gone_at_pick = True
    with pytest.raises(CycleError) as info:
        run_one(world, "W1-R00C00", "S1-00")
    assert info.value.fault_class == FaultClass.VACUUM_NOT_REACHED
    assert info.value.source["die"] == "W1-R00C00"
    assert world.pos["z"] >= -1.0 and world.vacuum is False


def test_a_lost_reply_to_the_release_command_counts_as_released() -> None:
    """The valve opened but its reply was lost (a communication fault): the die lies on its
    site, so the unit must be known as released (its place step then stays done and recovery
    looks at the site instead of writing the die off)."""
    world = standard_world()
    cx = make_context(world)
    d, c = world.dies["W1-R00C00"].pose, world.crosses["S1-00"]
    unit = unit_for("W1-R00C00", "S1-00", (d.x, d.y), (c.x, c.y))
    acting = cx.io.set_vacuum

    def lost_reply(on: bool) -> None:
        acting(on)
        if not on:
            raise CommunicationTimeout("io: no reply to SET VAC 0 within 0.2 s after 3 tries")

    cx.io.set_vacuum = lost_reply  # type: ignore[method-assign]
    with pytest.raises(CycleError) as info:
        Cycle(cx).run_unit(unit)
    assert info.value.step == "place"
    assert world.dies["W1-R00C00"].state == "placed"
    assert unit.released is True


def test_vacuum_lost_in_the_air_drops_the_die_and_says_so() -> None:
    world = standard_world()
    cx = make_context(world)
    d, c = world.dies["W1-R00C00"].pose, world.crosses["S1-00"]
    unit = unit_for("W1-R00C00", "S1-00", (d.x, d.y), (c.x, c.y))
    cycle = Cycle(cx, gate=lambda step: setattr(world, "leak", step == "move_to_site"))
    with pytest.raises(CycleError) as info:
        cycle.run_unit(unit)
    assert info.value.fault_class == FaultClass.VACUUM_LOST
    assert info.value.outcome == UnitResult.DROPPED
    assert world.dies["W1-R00C00"].state == "dropped"


def test_lost_camera_frame_is_grabbed_again() -> None:
    world = standard_world()
    world.frame_loss = 1
    _, unit = run_one(world, "W1-R00C00", "S1-00")
    assert unit.outcome == UnitResult.PLACED


def test_camera_loss_beyond_the_retries_is_a_camera_fault() -> None:
    world = standard_world()
    world.frame_loss = 3
    with pytest.raises(CycleError) as info:
        run_one(world, "W1-R00C00", "S1-00", settings=CycleSettings(camera_retries=2))
    assert info.value.fault_class == FaultClass.CAMERA_FRAME and info.value.step == "locate_die"


def test_a_step_that_overruns_its_timeout_is_a_step_timeout() -> None:
    world = standard_world()
    world.move_seconds = 0.6  # each axis move takes 0.6 s of the manual clock
    settings = CycleSettings(timeouts={"move_to_pick": 1.0})
    with pytest.raises(CycleError) as info:
        run_one(world, "W1-R00C00", "S1-00", settings=settings)
    assert info.value.fault_class == FaultClass.STEP_TIMEOUT and info.value.step == "move_to_pick"


def test_resume_from_a_later_step_uses_what_the_unit_already_knows() -> None:
    world = standard_world()
    cx = make_context(world)
    d, c = world.dies["W1-R00C00"].pose, world.crosses["S1-00"]
    unit = unit_for("W1-R00C00", "S1-00", (d.x, d.y), (c.x, c.y))

    def stop_before_site(step: str) -> None:
        if step == "move_to_site":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        Cycle(cx, gate=stop_before_site).run_unit(unit)
    assert world.dies["W1-R00C00"].state == "on_nozzle"
    again = replace(unit)
    Cycle(cx).run_unit(again, start_at="move_to_site")
    assert world.dies["W1-R00C00"].state == "placed"


def test_motion_limited_time_is_booked_per_step() -> None:
    world = standard_world()
    world.pos.update({"x": 240.0, "y": 120.0})  # coming from the substrate
    _, unit = run_one(world, "W1-R00C00", "S1-00")
    assert unit.motion_times["move_to_site"] > unit.motion_times["move_to_pick"] > 0
    # ~140 mm in x at 400 mm/s, 4000 mm/s^2: d/v + v/a; y moves 20 mm, less: x sets the time
    d = world.dies["W1-R00C00"].pose
    assert unit.motion_times["move_to_die"] == pytest.approx(
        abs((d.x + 0.02 + 40.0) - 240.0) / 400.0 + 0.1, rel=1e-9
    )


def test_the_nozzle_starts_towards_the_die_while_its_frame_is_analysed() -> None:
    world = standard_world()
    run_one(world, "W1-R00C00", "S1-00")
    first_locate = world.events.index("locate die")
    grab = max(i for i, e in enumerate(world.events[:first_locate]) if e == "grab")
    assert any(e.startswith("move") for e in world.events[grab:first_locate])
    # without overlap nothing moves between the grab and the analysis
    world2 = standard_world()
    run_one(world2, "W1-R00C00", "S1-00", settings=CycleSettings(overlap=False))
    first_locate = world2.events.index("locate die")
    grab = max(i for i, e in enumerate(world2.events[:first_locate]) if e == "grab")
    assert not any(e.startswith("move") for e in world2.events[grab:first_locate])
    assert world2.dies["W1-R00C00"].state == "placed"


def test_deferred_verify_uses_the_model_its_site_was_measured_with() -> None:
    # a drift check between units updates the live calibration before the deferred verify
    # locate runs: the die must be measured with the camera offset the cross was measured
    # with, else the update shows as a post-place offset (3 um on realistic, issue 11)
    from controller.job.drift import DriftCorrectedCalibration

    world = standard_world()
    cx = make_context(world)
    live = DriftCorrectedCalibration(cx.calibration)
    cx.calibration = live
    cycle = Cycle(cx)
    d, c = world.dies["W1-R00C00"].pose, world.crosses["S1-00"]
    unit = unit_for("W1-R00C00", "S1-00", (d.x, d.y), (c.x, c.y))
    cycle.run_unit(unit)
    assert unit.post_place is None  # deferred
    live.top_mm = (0.003, 0.0015)  # the drift update
    cycle.finish()
    assert unit.post_place is not None
    assert abs(unit.post_place[0]) < 0.1 and abs(unit.post_place[1]) < 0.1, unit.post_place
