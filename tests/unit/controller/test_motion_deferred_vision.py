"""Deferred vision runs on a worker thread during the flushing step's move, and is in by the
step's end (controller.cycle.context / runner: ``background``)."""

from __future__ import annotations

import threading
from typing import Any

import pytest

from controller.cycle import Cycle, CycleError
from controller.cycle.context import CycleContext, Deadline
from controller.cycle.model import StepTimeoutError, UnitState
from controller.cycle.steps import Step
from controller.vocabulary import UnitResult
from tests.unit.controller.cycle_fakes import make_context, standard_world, unit_for


class _MoveWhileAnalysing(Step):
    """Defers a job that needs the move to be under way, then moves and waits (as move_to_site
    does: start, flush, wait)."""

    name = "move_to_site"

    def __init__(self, moving: threading.Event, seen: dict[str, Any]) -> None:
        super().__init__()
        self.moving, self.seen = moving, seen

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        def analyse() -> None:
            # a job run inline would wait here before the move's wait began: it times out
            self.seen["overlapped"] = self.moving.wait(2.0)
            self.seen["thread"] = threading.current_thread().name
            unit.nozzle_measured = True

        cx.defer(unit, self.name, analyse)
        cx.motion.start({"x": 1.0}, self.name)
        cx.flush_pending()
        self.moving.set()  # stands for the drives' in-position wait under way
        cx.motion.wait(deadline.remaining())
        return None


class _Check(Step):
    name = "locate_site"

    def __init__(self, seen: dict[str, Any]) -> None:
        super().__init__()
        self.seen = seen

    def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline) -> UnitResult | None:
        self.seen["measured_by_next_step"] = unit.nozzle_measured
        return UnitResult.PLACED


def _unit(world: Any) -> UnitState:
    d, c = world.dies["W1-R00C00"].pose, world.crosses["S1-00"]
    return unit_for("W1-R00C00", "S1-00", (d.x, d.y), (c.x, c.y))


@pytest.mark.parametrize("background", [True, False])
def test_the_job_overlaps_the_move_only_in_the_background(background: bool) -> None:
    world = standard_world()
    cx = make_context(world)
    seen: dict[str, Any] = {}
    cycle = Cycle(cx, [_MoveWhileAnalysing(threading.Event(), seen), _Check(seen)],
                  background_vision=background)
    cycle.run_unit(_unit(world))
    assert seen["overlapped"] is background
    assert (seen["thread"] == "cycle-deferred-vision") is background
    assert seen["measured_by_next_step"] is True  # joined before the next step ran


def test_a_failing_background_job_is_the_units_fault_once_the_step_is_over() -> None:
    world = standard_world()
    cx = make_context(world)

    class _Failing(_MoveWhileAnalysing):
        def run(self, cx: CycleContext, unit: UnitState, deadline: Deadline
                ) -> UnitResult | None:
            def analyse() -> None:
                raise ValueError("no outline")

            cx.defer(unit, self.name, analyse)
            cx.motion.start({"x": 1.0}, self.name)
            cx.flush_pending()
            cx.motion.wait(deadline.remaining())
            return None

    seen: dict[str, Any] = {}
    cycle = Cycle(cx, [_Failing(threading.Event(), seen), _Check(seen)])
    with pytest.raises(CycleError, match="no outline"):
        cycle.run_unit(_unit(world))
    assert "measured_by_next_step" not in seen


def test_a_job_still_running_after_the_step_time_is_a_step_timeout() -> None:
    world = standard_world()
    cx = make_context(world)
    cx.background = True
    release = threading.Event()
    unit = _unit(world)
    def slow() -> None:
        release.wait(5.0)

    cx.defer(unit, "verify", slow)
    cx.flush_pending()
    try:
        with pytest.raises(StepTimeoutError, match=r"still runs after 0\.05 s"):
            cx.join_pending(0.05, "move_to_die")
    finally:
        release.set()
        cx.join_pending(5.0)
