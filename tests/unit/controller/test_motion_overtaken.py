"""A move whose send is overtaken by a stop (the drivers' MotionCancelled: a Hold lands between
:class:`controller.cycle.motion.Motion`'s check of its cancel event and the drive's turn on its
link) is the interruption it stands for, on every path through ``Motion.start``: outside a
unit (a wafer's mapping, a drift check) nothing else turns it into one, and before this it
reached the Execute routine as a driver fault and aborted the job (seen once in CI, 1 run in 8
under load locally)."""

from __future__ import annotations

from typing import Any

import pytest

from controller.cycle.backlash import AxisBacklash, BacklashPlan
from controller.cycle.model import CycleInterrupted
from controller.cycle.motion import AxisProfile, Motion
from drivers.errors import MotionCancelled
from tests.unit.controller.cycle_fakes import PlainAxis


def _overtaken(targets: Any, rates: Any = None) -> None:
    raise MotionCancelled("y", "drive y: direct data overtaken by a stop; not sent")


def _never_waited(axes: Any, timeout: float, cancel: Any = None) -> None:
    raise AssertionError("a move that was not sent is not waited for")


def _motion(**kwargs: Any) -> Motion:
    axes = {"x": PlainAxis("x"), "y": PlainAxis("y")}
    profiles = {n: AxisProfile(400.0, 4000.0) for n in axes}
    return Motion(axes, profiles, _overtaken, _never_waited, clock=lambda: 0.0, **kwargs)


def test_a_send_overtaken_by_a_stop_is_an_interruption_of_the_step() -> None:
    with pytest.raises(CycleInterrupted) as got:
        _motion().move({"x": 10.0, "y": 5.0}, "wafer_mapping", 1.0)
    assert got.value.step == "wafer_mapping"
    assert isinstance(got.value.__cause__, MotionCancelled)


def test_the_one_sided_approach_leg_overtaken_by_a_stop_is_an_interruption_too() -> None:
    motion = _motion(backlash=BacklashPlan({"x": AxisBacklash("one_sided", overshoot=0.05)}))
    with pytest.raises(CycleInterrupted) as got:
        motion.start({"x": -10.0}, "drift_check")
    assert got.value.step == "drift_check"
