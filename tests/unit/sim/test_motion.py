"""Motion model: analytic profiles and the axis state machine, on a manual clock."""

from __future__ import annotations

import itertools
import math

import pytest

from sim.clock import ManualClock
from sim.motion import (
    ALARM_EMERGENCY_STOP,
    ALARM_FOLLOWING_ERROR,
    ALARM_HARDWARE_OVERTRAVEL,
    ALARM_SOFTWARE_OVERTRAVEL,
    Axis,
    AxisConfig,
    AxisLimitError,
    AxisNotReadyError,
    Profile,
    move_time,
    plan_from_state,
    plan_move,
    plan_stop,
)


def _samples(profile: Profile, n: int = 4000) -> list[float]:
    t0, t1 = profile.t_start, profile.t_end
    return [t0 + (t1 - t0) * i / n for i in range(n + 1)]


# --- profiles -------------------------------------------------------------------------------
def test_trapezoid_move_time_matches_the_textbook_formula() -> None:
    d, v, a, dec = 100.0, 400.0, 4000.0, 2000.0
    expected = v / a + v / dec + (d - v * v / (2 * a) - v * v / (2 * dec)) / v
    assert move_time(d, v, a, dec) == pytest.approx(expected, rel=1e-12)
    assert move_time(-d, v, a, dec) == pytest.approx(expected, rel=1e-12)


def test_short_move_is_a_triangle() -> None:
    d, a = 0.5, 4000.0
    assert move_time(d, 400.0, a, a) == pytest.approx(2 * math.sqrt(d / a), rel=1e-12)
    p = plan_move(0.0, 0.0, d, 400.0, a, a)
    peak = max(p.velocity(t) for t in _samples(p))
    assert peak == pytest.approx(math.sqrt(d * a), rel=1e-3)


@pytest.mark.parametrize("jerk", [None, 2e4, 1e6])
def test_profile_reaches_target_within_limits(jerk: float | None) -> None:
    v, a, d = 400.0, 4000.0, 3000.0
    p = plan_move(2.0, 10.0, 110.0, v, a, d, jerk)
    assert p.t_end - 2.0 == pytest.approx(move_time(100.0, v, a, d, jerk), rel=1e-9)
    assert p.position(p.t_end - 1e-9) == pytest.approx(110.0, abs=1e-6)
    assert p.position(p.t_end + 1.0) == 110.0
    assert p.position(1.0) == 10.0
    times = _samples(p)
    assert max(p.velocity(t) for t in times) <= v * (1 + 1e-9)
    assert max(p.acceleration(t) for t in times) <= a * (1 + 1e-9)
    assert min(p.acceleration(t) for t in times) >= -d * (1 + 1e-9)
    # positions move monotonically, without jumps
    positions = [p.position(t) for t in times]
    assert all(b >= a_ - 1e-12 for a_, b in itertools.pairwise(positions))
    step = max(b - a_ for a_, b in itertools.pairwise(positions))
    assert step <= v * (times[1] - times[0]) * 1.01


def test_jerk_limit_lengthens_the_move_and_tends_to_the_trapezoid() -> None:
    base = move_time(50.0, 400.0, 4000.0, 4000.0)
    assert move_time(50.0, 400.0, 4000.0, 4000.0, jerk=1e4) > base
    assert move_time(50.0, 400.0, 4000.0, 4000.0, jerk=1e9) == pytest.approx(base, rel=1e-3)


def test_jerk_limited_velocity_is_continuous() -> None:
    p = plan_move(0.0, 0.0, 20.0, 400.0, 4000.0, 4000.0, jerk=1e5)
    times = _samples(p, 20000)
    dv = max(abs(p.velocity(b) - p.velocity(a)) for a, b in itertools.pairwise(times))
    assert dv < 4000.0 * (times[1] - times[0]) * 1.01


def test_bad_rates_raise_value_error() -> None:
    with pytest.raises(ValueError, match="speed"):
        move_time(1.0, 0.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="jerk"):
        move_time(1.0, 1.0, 1.0, 1.0, jerk=-1.0)


def test_stop_from_speed() -> None:
    p = plan_stop(1.0, 5.0, -200.0, 4000.0)
    assert p.t_end == pytest.approx(1.05)
    assert p.final == pytest.approx(5.0 - 200.0**2 / (2 * 4000.0))


@pytest.mark.parametrize(("v0", "target"), [(300.0, 1.0), (300.0, 50.0), (-100.0, 20.0),
                                            (500.0, 100.0)])
def test_change_while_moving_ends_on_target_continuously(v0: float, target: float) -> None:
    p = plan_from_state(0.0, 0.0, v0, target, 400.0, 4000.0, 4000.0)
    assert p.velocity(0.0 + 1e-12) == pytest.approx(v0, abs=0.01)
    assert p.position(p.t_end - 1e-9) == pytest.approx(target, abs=1e-6)
    times = _samples(p)
    positions = [p.position(t) for t in times]
    step = max(abs(b - a) for a, b in itertools.pairwise(positions))
    assert step <= max(abs(v0), 400.0) * (times[1] - times[0]) * 1.01


# --- axis -----------------------------------------------------------------------------------
def _x_axis(clock: ManualClock, **kw: float) -> Axis:
    cfg = dict(soft_min=0.0, soft_max=300.0, hard_min=-2.0, hard_max=302.0, max_speed=400.0,
               max_accel=4000.0, quick_stop_decel=8000.0, home_speed=100.0, home_accel=1000.0,
               home_latch=0.2, start=150.0)
    cfg.update(kw)
    return Axis(AxisConfig(name="x", **cfg), clock)  # type: ignore[arg-type]


def test_counter_starts_at_zero_and_homing_zeroes_it_at_the_switch() -> None:
    clock = ManualClock()
    axis = _x_axis(clock)
    assert axis.position(clock.now()) == 150.0
    assert axis.drive_position(clock.now()) == 0.0
    end = axis.home()
    expected = move_time(150.0, 100.0, 1000.0, 1000.0) + 0.2
    assert end == pytest.approx(expected)
    clock.advance(expected - 0.01)
    axis.update()
    assert axis.homing and not axis.homed
    clock.advance(0.02)
    axis.update()
    assert axis.homed and not axis.homing
    assert axis.position(clock.now()) == 0.0
    assert axis.drive_position(clock.now()) == 0.0


def test_move_position_follows_the_profile() -> None:
    clock = ManualClock()
    axis = _x_axis(clock, start=0.0)
    axis.home()
    clock.advance(1.0)
    axis.update()
    t0 = clock.now()
    end = axis.move_to(100.0, 400.0, 4000.0, 4000.0)
    ref = plan_move(t0, 0.0, 100.0, 400.0, 4000.0, 4000.0)
    assert end == pytest.approx(ref.t_end)
    for dt in (0.05, 0.1, 0.2):
        assert axis.position(t0 + dt) == pytest.approx(ref.position(t0 + dt))
        assert axis.velocity(t0 + dt) == pytest.approx(ref.velocity(t0 + dt))
    assert axis.is_moving(t0 + 0.1)
    clock.advance(end - t0 + 1e-6)
    assert axis.in_position(clock.now())


def test_axis_move_time_uses_its_limits_and_jerk() -> None:
    clock = ManualClock()
    plain = _x_axis(clock)
    assert plain.move_time(100.0) == pytest.approx(move_time(100.0, 400.0, 4000.0, 4000.0))
    assert plain.move_time(100.0, 200.0, 1000.0) == pytest.approx(
        move_time(100.0, 200.0, 1000.0, 1000.0))
    jerky = Axis(AxisConfig(name="x", jerk=2e4), clock)
    assert jerky.move_time(100.0) == pytest.approx(move_time(100.0, 400.0, 4000.0, 4000.0,
                                                             2e4))
    assert jerky.move_time(100.0) > plain.move_time(100.0)


def test_limits_once_homed() -> None:
    clock = ManualClock()
    axis = _x_axis(clock, start=0.0)
    axis.home()
    clock.advance(1.0)
    with pytest.raises(AxisLimitError, match="hard limits"):
        axis.move_to(303.0, 100.0, 1000.0, 1000.0)
    axis.move_to(301.0, 100.0, 1000.0, 1000.0)  # beyond soft, within hard
    assert axis.alarm == ALARM_SOFTWARE_OVERTRAVEL
    assert not axis.is_moving(clock.now())
    with pytest.raises(AxisNotReadyError, match="alarm"):
        axis.move_to(10.0, 100.0, 1000.0, 1000.0)
    assert axis.reset_alarm()
    axis.move_to(10.0, 100.0, 1000.0, 1000.0)


def test_unhomed_axis_trips_the_hard_limit_switch_at_the_crossing_time() -> None:
    clock = ManualClock()
    axis = _x_axis(clock, start=290.0)  # drive counter 0 at physical 290
    t0 = clock.now()
    axis.move_to(20.0, 100.0, 1000.0, 1000.0)  # physical 310: beyond the switch at 302
    ref = plan_move(t0, 290.0, 310.0, 100.0, 1000.0, 1000.0)
    t_cross = ref.crossing_time(302.0)
    assert t_cross is not None
    clock.advance(t_cross - t0 - 1e-4)
    assert axis.update() == []
    clock.advance(2e-4)
    assert axis.update() == [ALARM_HARDWARE_OVERTRAVEL]
    clock.advance(1.0)
    stop_pos = axis.position(clock.now())
    v = ref.velocity(t_cross)
    assert stop_pos == pytest.approx(302.0 + v * v / (2 * 8000.0), abs=1e-3)


def test_following_error_when_asked_beyond_capability() -> None:
    clock = ManualClock()
    axis = _x_axis(clock, start=0.0, max_accel=1000.0)
    axis.home()
    clock.advance(1.0)
    axis.move_to(200.0, 400.0, 20000.0, 20000.0)
    clock.advance(0.5)
    assert axis.update() == [ALARM_FOLLOWING_ERROR]
    assert axis.alarm == ALARM_FOLLOWING_ERROR


def test_quick_stop_and_stop() -> None:
    clock = ManualClock()
    axis = _x_axis(clock, start=0.0)
    axis.home()
    clock.advance(1.0)
    axis.move_to(250.0, 400.0, 4000.0, 4000.0)
    clock.advance(0.2)
    v = axis.velocity(clock.now())
    p = axis.position(clock.now())
    axis.quick_stop()
    assert axis.position(clock.now() + 1.0) == pytest.approx(p + v * v / (2 * 8000.0))
    clock.advance(1.0)
    assert not axis.is_moving(clock.now())


def test_estop_holds_the_alarm_until_released() -> None:
    clock = ManualClock()
    axis = _x_axis(clock)
    axis.hold_estop(True)
    assert axis.alarm == ALARM_EMERGENCY_STOP
    assert not axis.reset_alarm()
    axis.hold_estop(False)
    assert axis.alarm == ALARM_EMERGENCY_STOP
    assert axis.reset_alarm()
    assert axis.alarm == 0


def test_disabled_axis_refuses_moves_and_homing() -> None:
    clock = ManualClock()
    axis = _x_axis(clock)
    axis.disable()
    with pytest.raises(AxisNotReadyError, match="disabled"):
        axis.move_to(1.0, 10.0, 100.0, 100.0)
    with pytest.raises(AxisNotReadyError, match="disabled"):
        axis.home()
    axis.enable()
    axis.home()


def test_config_checks_limit_order() -> None:
    with pytest.raises(ValueError, match="hard_min <= soft_min"):
        AxisConfig(name="x", soft_min=5.0, soft_max=1.0)
