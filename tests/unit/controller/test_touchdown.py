"""The soft landing (:meth:`controller.cycle.motion.Motion.touch_down`): a fast leg to a height
short of the target, then the rest at the capped speed, started when the fast leg's profile
ends (an injected pause, no sleeping)."""

from __future__ import annotations

from typing import Any

import pytest

from controller.cycle.model import CycleInterrupted
from controller.cycle.motion import AxisProfile, Motion
from tests.unit.controller.cycle_fakes import PlainAxis


class _Rig:
    """A Z axis at 0 mm (100 mm/s, 2000 mm/s^2) with every command and pause recorded."""

    def __init__(self, profiles: dict[str, AxisProfile] | None = None) -> None:
        self.z = PlainAxis("z")
        self.sent: list[tuple[float, tuple[float, float] | None]] = []
        self.events: list[str] = []
        self.pauses: list[float] = []

        def together(targets: Any, rates: Any = None) -> None:
            for axis, target in targets.items():
                self.sent.append((target, (rates or {}).get(axis)))
                self.events.append("move")
                axis.move_to(target)

        def wait_all(axes: Any, timeout: float, cancel: Any = None) -> None:
            self.events.append("wait")

        if profiles is None:
            profiles = {"z": AxisProfile(100.0, 2000.0)}
        self.motion = Motion({"z": self.z}, profiles, together, wait_all, clock=lambda: 0.0)
        self.motion.pause = self._pause

    def _pause(self, seconds: float) -> bool:
        self.pauses.append(seconds)
        self.events.append("pause")
        return False


def test_the_last_height_is_driven_at_the_capped_speed_after_the_fast_legs_profile() -> None:
    rig = _Rig()
    rig.motion.touch_down("z", -8.0, 0.2, 10.0, "place", 1.0)
    # fast leg to 0.2 mm above the target at the drive's own limits, then the slow leg
    assert rig.sent == [(pytest.approx(-7.8), None), (-8.0, (10.0, 2000.0))]
    # the slow leg starts when the fast leg's profile ends (7.8 mm: 0.078 + 0.05 s), not after
    # an in-position wait; only the slow leg is waited for
    assert rig.pauses == [pytest.approx(0.128)]
    assert rig.events == ["move", "pause", "move", "wait"]
    booked = rig.motion.ledger.take()
    assert booked["moves:place:z"] == 2.0
    # profile time: the fast leg plus 0.2 mm at 10 mm/s (0.02 s + 0.005 s ramps)
    assert booked["place"] == pytest.approx(0.128 + 0.02 + 10.0 / 2000.0)
    # the cap is the leg's limit: nothing is booked against the controller for it
    assert booked["limit:place"] == pytest.approx(booked["place"])


def test_starting_within_the_height_is_one_slow_move_and_zero_height_one_fast_move() -> None:
    rig = _Rig()
    rig.z._position = -7.9
    rig.motion.touch_down("z", -8.0, 0.2, 10.0, "place", 1.0)
    assert rig.sent == [(-8.0, (10.0, 2000.0))] and rig.pauses == []
    rig = _Rig()
    rig.motion.touch_down("z", -8.0, 0.0, 10.0, "place", 1.0)
    assert rig.sent == [(-8.0, None)] and rig.pauses == []


def test_going_up_to_a_target_the_slow_leg_is_the_last_height_below_it() -> None:
    rig = _Rig()
    rig.z._position = -8.0
    rig.motion.touch_down("z", 0.0, 0.5, 10.0, "rise", 1.0)
    assert rig.sent[0][0] == pytest.approx(-0.5) and rig.sent[1] == (0.0, (10.0, 2000.0))


def test_a_stop_during_the_fast_leg_sends_no_slow_leg() -> None:
    rig = _Rig()
    rig.motion.pause = lambda seconds: True  # the stop listener set the cancel event
    with pytest.raises(CycleInterrupted):
        rig.motion.touch_down("z", -8.0, 0.2, 10.0, "place", 1.0)
    assert len(rig.sent) == 1


def test_a_soft_landing_needs_a_positive_speed_and_an_axis_profile_before_anything_moves(
) -> None:
    for rig, speed in ((_Rig(), 0.0), (_Rig(profiles={}), 10.0)):
        with pytest.raises(ValueError, match="nothing was sent"):
            rig.motion.touch_down("z", -8.0, 0.2, speed, "place", 1.0)
        assert rig.sent == []
    # a plain move with a cap checks it too
    with pytest.raises(ValueError, match="must be > 0"):
        _Rig().motion.start({"z": -1.0}, "place", speeds={"z": -1.0})
