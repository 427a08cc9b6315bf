"""The motion ledger: profile seconds and one ``moves:<step>:<axes>`` count per move started."""

from __future__ import annotations

from typing import Any

import pytest

from controller.cycle.backlash import AxisBacklash, BacklashPlan
from controller.cycle.motion import AxisProfile, Motion, profile_seconds
from tests.unit.controller.cycle_fakes import PlainAxis


def _motion(**kw: Any) -> Motion:
    axes = {n: PlainAxis(n) for n in ("x", "y", "theta")}

    def together(targets: Any, rates: Any = None) -> None:
        for axis, t in targets.items():
            axis.move_to(t)

    def wait_all(axes_: Any, timeout: float, cancel: Any = None) -> None:
        pass

    return Motion(axes, {n: AxisProfile(100.0, 1000.0) for n in axes}, together, wait_all,
                  clock=lambda: 0.0, **kw)


def test_each_move_is_counted_under_its_step_and_sorted_axes() -> None:
    motion = _motion()
    motion.move({"y": 10.0, "x": 5.0}, "move_to_die", 1.0)
    motion.move({"x": 6.0, "y": 11.0, "theta": 3.0}, "move_to_site", 1.0)
    motion.move({"x": 7.0}, "move_to_die", 1.0)
    booked = motion.ledger.take()
    assert booked["moves:move_to_die:x+y"] == 1.0
    assert booked["moves:move_to_die:x"] == 1.0
    assert booked["moves:move_to_site:theta+x+y"] == 1.0
    # 10 mm at 100 mm/s, 1000 mm/s^2: 0.1 + 0.1 s; then 1 mm (triangle: 2 sqrt(1/1000))
    assert booked["move_to_die"] == pytest.approx(0.2 + 2 * (1 / 1000) ** 0.5)
    # the counts and settle times are not profile seconds
    booked["settle:move_to_die"] = 5.0
    booked["cpu:move_to_die"] = 7.0
    assert profile_seconds(booked) == pytest.approx(booked["move_to_die"]
                                                    + booked["move_to_site"])


def test_a_one_sided_approach_leg_is_a_move_of_its_own() -> None:
    plan = BacklashPlan({"x": AxisBacklash("one_sided", 0.05)})
    motion = _motion(backlash=plan)
    motion.move({"x": 5.0}, "move_to_pick", 1.0)
    motion.move({"x": 4.0}, "move_to_pick", 1.0)  # against the approach side: leg + final
    assert motion.ledger.take()["moves:move_to_pick:x"] == 3.0
