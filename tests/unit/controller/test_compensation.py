"""Unit tests of the compensations of issue 11: backlash, settle booking and confirmation,
post-place feedback and SPC, local alignment, drift checks, magazine exchanges.

Fakes only, injected clocks, no sleeps.
"""

from __future__ import annotations

import math
import random
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from controller.cycle.backlash import AxisBacklash, BacklashPlan, plan_from_config
from controller.cycle.motion import AxisProfile, Motion
from controller.cycle.settle import SettleConfirm, frame_difference
from controller.job.drift import (
    DriftCheckError,
    DriftCorrectedCalibration,
    DriftMonitor,
    measure_drift,
)
from controller.job.feedback import PlaceFeedback, XbarChart, broken_rule, make_feedback
from controller.job.local_alignment import LocalAlignment
from controller.job.magazine import WaferExchangeError, chuck_wafer, exchange
from controller.vocabulary import FaultClass
from drivers.errors import IoBoardError


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


# --- backlash ---------------------------------------------------------------------------
def test_one_sided_approach_ends_every_move_travelling_up() -> None:
    plan = BacklashPlan({"x": AxisBacklash("one_sided", 0.02)})
    first, final = plan.approach({"x": 5.0}, {"x": 10.0})  # moving down
    assert first == {"x": pytest.approx(4.98)} and final == {"x": 5.0}
    first, final = plan.approach({"x": 7.0}, {"x": 5.0})  # moving up: no approach leg
    assert first is None and final == {"x": 7.0}


def test_one_sided_only_on_named_axes_and_other_axes_join_the_approach_leg() -> None:
    plan = BacklashPlan({"theta": AxisBacklash("one_sided", 0.1)})
    first, final = plan.approach({"x": 1.0, "theta": -3.0}, {"x": 2.0, "theta": 0.0})
    assert first == {"x": 1.0, "theta": pytest.approx(-3.1)}
    assert final == {"x": 1.0, "theta": -3.0}


def test_compensation_adds_half_the_play_in_the_direction_and_reads_back_the_load() -> None:
    plan = BacklashPlan({"x": AxisBacklash("compensate", 0.02, play=0.004)})
    _, final = plan.approach({"x": 10.0}, {"x": 0.0})
    assert final["x"] == pytest.approx(10.002)
    assert plan.load_position("x", 10.002) == pytest.approx(10.0)
    _, final = plan.approach({"x": 4.0}, {"x": 10.002})
    assert final["x"] == pytest.approx(3.998)
    assert plan.load_position("x", 3.998) == pytest.approx(4.0)


def test_plan_from_config_names_compensated_axes_without_a_measured_play() -> None:
    plan, missing = plan_from_config({"x": "compensate", "y": "one_sided", "theta": "off"},
                                     0.02, 0.1, {})
    assert missing == ["x"]
    assert plan is not None and set(plan.axes) == {"y"}
    assert plan_from_config({"x": "off"}, 0.02, 0.1, {}) == (None, [])
    with pytest.raises(ValueError, match="backlash mode"):
        AxisBacklash("sideways")


@dataclass(eq=False)
class FakeAxis:
    name: str
    clock: Clock
    position: float = 0.0
    settle_s: float = 0.0  # wall s the wait takes beyond the move
    speed: float = 100.0
    moves: list[float] = field(default_factory=list)

    def move_to(self, position: float, velocity: float | None = None,
                accel: float | None = None) -> None:
        self._from = self.position
        self.moves.append(position)
        self.position = position

    def wait_in_position(self, timeout: float, cancel: threading.Event | None = None) -> None:
        self.clock.t += abs(self.position - self._from) / self.speed + self.settle_s

    def quick_stop(self) -> None:
        pass


def _motion(clock: Clock, axes: dict[str, FakeAxis], **kw: Any) -> Motion:
    def together(targets: Any, rates: Any = None) -> None:
        for axis, t in targets.items():
            axis.move_to(t)

    def wait_all(axes_: Any, timeout: float, cancel: Any = None) -> None:
        longest = 0.0
        for a in axes_:
            before = clock.t
            a.wait_in_position(timeout)
            longest = max(longest, clock.t - before)
            clock.t = before
        clock.t += longest

    return Motion(axes, {n: AxisProfile(100.0, 1e9) for n in axes}, together, wait_all,
                  clock=clock, **kw)


def test_motion_books_the_wait_beyond_the_profile_as_settle_time_in_machine_seconds() -> None:
    clock = Clock()
    x = FakeAxis("x", clock, settle_s=0.015)
    motion = _motion(clock, {"x": x}, time_scale=4.0)
    motion.move({"x": 10.0}, "move_to_die", 5.0)
    booked = motion.ledger.take()
    # the profile: 10 mm at 100 mm/s ~ 0.1 s machine; the wait took 0.1 + 0.015 wall s = 0.46
    # machine s, so 0.36 machine s beyond the profile
    assert booked["move_to_die"] == pytest.approx(0.1, rel=1e-3)
    assert booked["settle:move_to_die"] == pytest.approx(0.46 - 0.1, rel=1e-2)


def test_motion_one_sided_makes_the_approach_leg_and_waits_for_it() -> None:
    clock = Clock()
    x = FakeAxis("x", clock, position=10.0)
    plan = BacklashPlan({"x": AxisBacklash("one_sided", 0.05)})
    motion = _motion(clock, {"x": x}, backlash=plan)
    motion.move({"x": 5.0}, "move_to_pick", 5.0)
    assert x.moves == [pytest.approx(4.95), 5.0]
    motion.move({"x": 6.0}, "move_to_pick", 5.0)
    assert x.moves[-1] == 6.0 and len(x.moves) == 3


# --- settle confirmation ----------------------------------------------------------------
@dataclass
class FakeFrames:
    frames: list[np.ndarray]
    incidents: list[Any] = field(default_factory=list)
    grabs: int = 0

    def grab(self, camera: Any, deadline: Any, step: str, what: str) -> np.ndarray:
        frame = self.frames[min(self.grabs, len(self.frames) - 1)]
        self.grabs += 1
        return frame


def _frame(level: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(level + rng.normal(0, 0.5, (40, 40)), 0, 255).astype(np.uint8)


def test_settle_confirmation_grabs_until_two_frames_agree() -> None:
    # a ringing stage: the picture shifts between frames, then stays
    frames = [_frame(60), _frame(120), _frame(90, 1), _frame(90, 2), _frame(90, 3)]
    cx = FakeFrames(frames)
    confirm = SettleConfirm(level=3.0, max_grabs=5)
    image = confirm.grab(cx, None, None, "locate_die", "top")  # type: ignore[arg-type]
    assert confirm.last_grabs == 4 and cx.grabs == 4
    assert frame_difference(image, frames[3]) == 0.0
    assert not cx.incidents


def test_settle_confirmation_gives_up_after_max_grabs_with_an_incident() -> None:
    frames = [_frame(40 * k % 250) for k in range(1, 8)]
    cx = FakeFrames(frames)
    confirm = SettleConfirm(level=1.0, max_grabs=3)
    confirm.grab(cx, None, None, "locate_site", "top")  # type: ignore[arg-type]
    assert cx.grabs == 3 and confirm.last_grabs == 3
    assert cx.incidents and cx.incidents[0][0] is FaultClass.CAMERA_FRAME
    assert "no two of 3 frames agreed" in cx.incidents[0][1]


def test_frame_difference_refuses_frames_of_different_shape() -> None:
    with pytest.raises(ValueError, match="shape"):
        frame_difference(np.zeros((2, 2)), np.zeros((3, 3)))


# --- post-place feedback and SPC ----------------------------------------------------------
def _place(bias: tuple[float, float, float], fb: PlaceFeedback, rng: random.Random,
           noise: float = 0.3) -> tuple[float, float, float]:
    c = fb.correction()
    off = (bias[0] + c[0] + rng.gauss(0, noise), bias[1] + c[1] + rng.gauss(0, noise),
           bias[2] + c[2] + rng.gauss(0, noise / 100))
    fb.observe(off, c)
    return off


def test_feedback_learns_the_bias_and_the_offsets_centre_on_zero() -> None:
    rng = random.Random(1)
    fb = PlaceFeedback(alpha=0.2, max_um=10.0, max_deg=0.1)
    bias = (4.0, -3.0, 0.03)
    offsets = [_place(bias, fb, rng) for _ in range(80)]
    late = offsets[40:]
    for axis, b in enumerate(bias):
        mean = sum(o[axis] for o in late) / len(late)
        assert abs(mean) < abs(b) / 4, (axis, mean)
    assert fb.correction()[0] == pytest.approx(-4.0, abs=0.5)


def test_the_first_offsets_are_averaged_evenly_then_weighted() -> None:
    fb = PlaceFeedback(alpha=0.25)
    offsets = [2.0, 6.0, 1.0, 3.0, 10.0]
    for o in offsets:
        fb.observe((o, 0.0, 0.0), (0.0, 0.0, 0.0))
        if fb.count <= 4:
            assert fb.estimate["x"] == pytest.approx(sum(offsets[:fb.count]) / fb.count)
    assert fb.estimate["x"] == pytest.approx(3.0 + 0.25 * (10.0 - 3.0))


def test_a_model_change_moves_the_feedback_by_the_drift_its_offsets_had_seen() -> None:
    """Drift linear in time, 0.05 um/s in x from t = 0, corrected by a drift update at 300 s.
    Placed all along, the estimate had followed it (lagging): it moves by that part, and the
    next die lands on target. Placed only in the first 30 s, then a supply wait: it had seen a
    fifteenth of it and keeps the rest, where moving it by the whole update lands the die off."""
    rate, bias = 0.05, 4.0

    def run(times: list[float], update_at: float) -> tuple[float, tuple[float, float]]:
        now = [0.0]
        fb = PlaceFeedback(alpha=0.2, max_um=20.0, clock=lambda: now[0])
        for t in times:
            now[0] = t
            c = fb.correction()
            fb.observe((bias + rate * t + c[0], 0.0, 0.0), c)
        now[0] = update_at
        drift = rate * update_at
        moved = fb.model_moved(-drift, 0.0)  # every die now lands that much less far
        # the next die: the model has the drift, the estimate has the bias
        landed = bias + rate * update_at - drift + fb.correction()[0]
        return landed, moved

    placed_all_along = [3.0 * i for i in range(1, 101)]
    landed, moved = run(placed_all_along, 300.0)
    assert abs(landed) < 0.1, landed
    assert -15.0 < moved[0] < -12.0  # most of the 15 um: the estimate lagged a few dies
    landed, moved = run([3.0 * i for i in range(1, 11)], 300.0)
    assert abs(landed) < 0.2, landed
    assert -1.5 < moved[0] < -0.5
    # the whole update moved the estimate before: that die landed 14 um off
    with pytest.raises(ValueError, match="finite"):
        PlaceFeedback().model_moved(math.inf, 0.0)


def test_feedback_correction_is_bounded_and_off_corrects_nothing() -> None:
    fb = PlaceFeedback(alpha=1.0, max_um=2.0, max_deg=0.01)
    fb.observe((50.0, -50.0, 1.0), (0.0, 0.0, 0.0))
    assert fb.correction() == (-2.0, 2.0, -0.01)
    off = PlaceFeedback(enabled=False)
    off.observe((50.0, -50.0, 1.0), (0.0, 0.0, 0.0))
    assert off.correction() == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        fb.observe((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0))


@pytest.mark.parametrize("points, rule", [
    ([0.1, 0.2, 3.5], 1),
    ([0.0, 2.5, 0.3, 2.2], 2),
    ([1.5, 1.2, 0.2, 1.1, 1.3], 3),
    ([0.3, 0.2, 0.5, 0.1, 0.4, 0.2, 0.6, 0.3], 4),
    ([0.3, -0.2, 0.5, 0.1, -0.4, 0.2, 0.6, 0.3], None),
    ([2.5, -2.5, 0.0], None),
])
def test_western_electric_rules(points: list[float], rule: int | None) -> None:
    assert broken_rule(points) == rule


def test_only_the_chosen_rules_are_checked() -> None:
    assert broken_rule([0.3, 0.2, 0.5, 0.1, 0.4, 0.2, 0.6, 0.3], rules=(1, 2, 3)) is None
    with pytest.raises(ValueError, match="Western Electric"):
        XbarChart("x", rules=(5,))


def test_xbar_chart_signals_a_step_after_its_baseline_naming_the_rule() -> None:
    rng = random.Random(3)
    chart = XbarChart("x", subgroup=5, baseline=10)
    for _ in range(50):
        assert chart.add(rng.gauss(0, 1.0)) is None
    assert chart.sigma == pytest.approx(1.0 / math.sqrt(5), rel=0.35)
    signal = None
    for _ in range(40):
        signal = signal or chart.add(rng.gauss(3.0, 1.0))  # a 3 um step (6.7 sigma of a mean)
    assert signal is not None and signal.axis == "x" and signal.rule in (1, 2, 3)
    assert f"rule {signal.rule}" in signal.message()


def test_feedback_keeps_spc_signals_until_taken() -> None:
    fb = make_feedback(0.2, 10.0, 0.1, True, True, subgroup=2, baseline=2, rules=[1])
    rng = random.Random(5)
    for _ in range(4):
        fb.observe((rng.gauss(0, 0.2), rng.gauss(0, 0.2), 0.0), (0.0, 0.0, 0.0))
    for _ in range(2):
        fb.observe((0.0, 0.0, 0.5), (0.0, 0.0, 0.0))  # theta jumps by 0.5 deg
    signals = fb.take_signals()
    assert signals and signals[0].axis == "theta" and signals[0].rule == 1
    assert fb.take_signals() == []


# --- local alignment ----------------------------------------------------------------------
def test_local_alignment_predicts_from_near_dies_and_ignores_far_and_wild_ones() -> None:
    local = LocalAlignment(window=4, radius_mm=3.0, max_residual_mm=0.1)
    assert local.refine((10.0, 10.0)) == (10.0, 10.0)
    local.observe((10.0, 10.0), (10.02, 9.99))
    local.observe((11.2, 10.0), (11.22, 9.99))
    assert local.observe((12.4, 10.0), (12.9, 10.0)) is False  # 0.5 mm: not learned
    x, y = local.refine((12.4, 10.0))
    assert x == pytest.approx(12.42) and y == pytest.approx(9.99)
    assert local.refine((30.0, 30.0)) == (30.0, 30.0)  # no die near
    local.reset()
    assert local.shift((10.0, 10.0)) == (0.0, 0.0)


def test_local_alignment_keeps_only_its_window_and_can_be_off() -> None:
    local = LocalAlignment(window=2, radius_mm=10.0)
    for k in range(5):
        local.observe((float(k), 0.0), (float(k) + 0.01 * k, 0.0))
    dx, _ = local.shift((4.0, 0.0))
    assert 0.03 < dx < 0.04  # only dies 3 and 4 count
    off = LocalAlignment(enabled=False)
    off.observe((0.0, 0.0), (0.05, 0.0))
    assert off.refine((0.0, 0.0)) == (0.0, 0.0)


# --- drift ------------------------------------------------------------------------------
def test_drift_monitor_triggers_by_units_time_and_temperature() -> None:
    clock = Clock()
    mon = DriftMonitor(every_units=10, every_s=300.0, temperature_k=0.5, clock=clock,
                       time_scale=10.0)
    assert mon.due(0, 22.0) == "first check"
    mon.checked(0, 22.0)
    assert mon.due(9, 22.1) is None
    assert "10 units" in (mon.due(10, 22.0) or "")
    clock.t = 30.0  # 300 machine s at time scale 10
    assert "300 s" in (mon.due(1, 22.0) or "")
    mon.checked(1, 22.0)
    assert "+0.60 K" in (mon.due(2, 22.6) or "")
    off = DriftMonitor(0, 0.0, 0.0, clock=clock)
    off.checked(0, 22.0)
    clock.t = 1e6
    assert off.due(10**6, 40.0) is None


class FakeCal:
    """Top camera: 0.005 mm/px, centre (50, 50), camera offset (-40, 0); bottom: 0.005 mm/px
    centred on (150, 20); no run-out."""

    reticle = (150.0, 20.0)
    nominal = False
    created = "t0"

    @property
    def camera_offset(self) -> tuple[float, float]:
        return (-40.0, 0.0)

    def top_point(self, u: float, v: float, hx: float, hy: float) -> tuple[float, float]:
        return (hx - 40.0 + (u - 50) * 0.005, hy - (v - 50) * 0.005)

    def top_pixel(self, x: float, y: float, hx: float, hy: float) -> tuple[float, float]:
        return (50 + (x - hx + 40.0) / 0.005, 50 - (y - hy) / 0.005)

    def head_for_camera_at(self, x: float, y: float) -> tuple[float, float]:
        return (x + 40.0, y)

    def bottom_point(self, u: float, v: float) -> tuple[float, float]:
        return (150.0 + (u - 50) * 0.005, 20.0 + (v - 50) * 0.005)

    def bottom_pixel(self, x: float, y: float) -> tuple[float, float]:
        return (50 + (x - 150.0) / 0.005, 50 + (y - 20.0) / 0.005)

    def head_for_tip_at(self, x: float, y: float, theta: float) -> tuple[float, float]:
        return (x, y)

    def tip_position(self, hx: float, hy: float, theta: float) -> tuple[float, float]:
        return (hx, hy)


def test_drift_corrected_calibration_shifts_every_conversion_consistently() -> None:
    cal = DriftCorrectedCalibration(FakeCal())
    cal.top_mm, cal.bottom_mm = (0.010, -0.004), (0.002, 0.003)
    hx, hy = cal.head_for_camera_at(100.0, 50.0)
    assert cal.top_point(50.0, 50.0, hx, hy) == pytest.approx((100.0, 50.0))
    assert cal.top_pixel(100.0, 50.0, hx, hy) == pytest.approx((50.0, 50.0))
    assert cal.camera_offset == pytest.approx((-39.99, -0.004))
    assert cal.bottom_pixel(*cal.bottom_point(10.0, 20.0)) == pytest.approx((10.0, 20.0))
    assert cal.created == "t0"  # the rest is the wrapped calibration's
    assert cal.total_mm == pytest.approx(math.hypot(0.010, 0.004))


@dataclass
class Frame:
    image: np.ndarray


class DriftedMachine:
    """The top camera really sits ``top`` mm off its calibrated offset, the up-looking camera
    ``bottom`` mm off; the finders report the marks' true pixels."""

    def __init__(self, top: tuple[float, float], bottom: tuple[float, float]) -> None:
        self.top, self.bottom = top, bottom
        self.pos = {"x": 0.0, "y": 0.0, "theta": 0.0}
        self.cal = FakeCal()

    # motion
    def move(self, targets: dict[str, float], label: str, timeout: float,
             still: bool = False) -> None:
        self.pos.update(targets)

    def position(self, name: str) -> float:
        return self.pos[name]

    def cross(self, image: np.ndarray) -> tuple[float, float]:
        # the reticle's true position in the drifted top camera
        return self.cal.top_pixel(150.0 - self.top[0], 20.0 - self.top[1],
                                  self.pos["x"], self.pos["y"])

    def tip(self, image: np.ndarray) -> tuple[float, float]:
        return self.cal.bottom_pixel(self.pos["x"] - self.bottom[0],
                                     self.pos["y"] - self.bottom[1])


class Cam:
    def grab(self, timeout: float = 2.0) -> Frame:
        return Frame(np.zeros((4, 4), np.uint8))


def test_measure_drift_recovers_both_cameras_shifts() -> None:
    machine = DriftedMachine(top=(0.012, -0.007), bottom=(0.004, 0.002))
    cal = DriftCorrectedCalibration(machine.cal)
    found = measure_drift(machine, Cam(), Cam(), cal, (50.0, 50.0), machine.cross,
                          machine.tip, 5.0, 2.0)
    assert found.top == pytest.approx((0.012, -0.007), abs=1e-9)
    assert found.bottom == pytest.approx((0.004, 0.002), abs=1e-9)
    # applied, the corrected calibration sees the reticle where it is
    cal.top_mm = found.top
    u, v = machine.cross(np.zeros(1))
    assert cal.top_point(u, v, machine.pos["x"], machine.pos["y"]) == pytest.approx(
        (150.0, 20.0), abs=1e-9)


def test_measure_drift_names_a_mark_not_found() -> None:
    machine = DriftedMachine((0.0, 0.0), (0.0, 0.0))
    cal = DriftCorrectedCalibration(machine.cal)
    with pytest.raises(DriftCheckError, match="reticle was not found"):
        measure_drift(machine, Cam(), Cam(), cal, (50.0, 50.0), lambda im: None,
                      machine.tip, 5.0, 2.0)
    with pytest.raises(DriftCheckError, match="nozzle tip was not found"):
        measure_drift(machine, Cam(), Cam(), cal, (50.0, 50.0), machine.cross,
                      lambda im: None, 5.0, 2.0)


# --- magazine ---------------------------------------------------------------------------
class FakeMagazine:
    def __init__(self, clock: Clock, exchange_s: float, slots: int = 4) -> None:
        self.clock, self.exchange_s, self.slots = clock, exchange_s, slots
        self.slot, self.done_at = 1, 0.0

    def load_wafer(self, slot: int) -> None:
        if not 1 <= slot <= self.slots:
            raise IoBoardError("io: ERR E03 no such slot", "E03")
        self.slot, self.done_at = slot, self.clock.t + self.exchange_s

    def wafer_slot(self) -> int:
        return self.slot

    def wafer_done(self) -> bool:
        return self.clock.t >= self.done_at


def test_exchange_loads_the_slot_and_waits_for_wafer_done() -> None:
    clock = Clock()
    io = FakeMagazine(clock, exchange_s=14.0)
    took = exchange(io, 2, 60.0, clock, clock.sleep, poll_s=0.5)
    assert io.slot == 2 and took == pytest.approx(14.0, abs=0.5)
    assert chuck_wafer(io, 5.0, clock, clock.sleep) == 2


def test_exchange_refused_or_too_slow_is_a_wafer_exchange_error() -> None:
    clock = Clock()
    io = FakeMagazine(clock, exchange_s=14.0)
    with pytest.raises(WaferExchangeError, match="slot 9 refused") as exc:
        exchange(io, 9, 60.0, clock, clock.sleep)
    assert isinstance(exc.value.__cause__, IoBoardError)
    with pytest.raises(WaferExchangeError, match="not finished after"):
        exchange(io, 3, 10.0, clock, clock.sleep, poll_s=0.5)


# --- backlash measured by the calibration -------------------------------------------------
def test_calibration_measures_the_play_of_x_and_y() -> None:
    from controller.calibration import run_calibration
    from controller.geometry import NominalGeometry
    from tests.unit.controller.test_calibration_routine import FakeStation

    play = {"x": 0.004, "y": 0.0025}

    class PlayAxis:
        """The load of an axis with ``p`` of play: half of it behind the motor's last
        direction of travel (told by every move the controller commands)."""

        def __init__(self, axis: Any, p: float) -> None:
            self.axis, self.p, self.dir = axis, p, 0
            command = axis.move_to

            def move_to(position: float, velocity: float | None = None,
                        accel: float | None = None) -> None:
                if position != self.axis.pos:
                    self.dir = 1 if position > self.axis.pos else -1
                command(position, velocity, accel)

            axis.move_to = move_to

        def position(self, t: float) -> float:
            return float(self.axis.pos - self.dir * self.p / 2.0)

        def planned_position(self, t: float) -> float:
            return float(self.axis.pos)

        def velocity(self, t: float) -> float:
            return 0.0

    station = FakeStation(seed=11)
    for name, p in play.items():
        station.world.axes[name] = PlayAxis(station.axes[name], p)
    cal = run_calibration(station, NominalGeometry(), lambda line: None, station_id="sim-1")
    measured = cal.details["backlash"]
    assert measured["x"] == pytest.approx(play["x"], abs=0.0006)
    assert measured["y"] == pytest.approx(play["y"], abs=0.0006)


def test_a_drift_update_moves_the_feedback_by_the_top_shift_less_the_bottom_shift(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A site is seen where the top camera's model puts it and the die is moved against where
    the up-looking camera's model puts it: a drift update of +5 um top and +2 um bottom in x
    moves every landing +3 um, and the feedback's estimate with it."""
    from types import SimpleNamespace

    import controller.job.drift_keeper as keeper_module
    from controller.job.drift import DriftMeasurement, DriftMonitor
    from controller.job.drift_keeper import DriftKeeper

    cal = DriftCorrectedCalibration(SimpleNamespace())
    cal.top_mm, cal.bottom_mm = (0.001, 0.0), (0.0, 0.0)
    now = [0.0]
    fb = PlaceFeedback(alpha=0.2, clock=lambda: now[0])
    now[0] = 10.0  # the offset is as young as the update: it saw the whole drift
    fb.observe((4.0, -3.0, 0.0), (0.0, 0.0, 0.0))
    events: list[tuple[str, dict]] = []
    ctx = SimpleNamespace(
        cal=cal, feedback=fb, time_scale=1.0, motion=None,
        station=SimpleNamespace(cameras={"top": None, "bottom": None}),
        settings=SimpleNamespace(timeout=lambda step: 5.0, grab_timeout=1.0),
        config=SimpleNamespace(geometry=SimpleNamespace(bottom_image_size=(640, 640)),
                               compensation=SimpleNamespace(drift_limit_mm=0.080,
                                                            drift_scale="xy")),
        journal=SimpleNamespace(record_event=lambda kind, data: events.append((kind, data))))
    monkeypatch.setattr(keeper_module, "measure_drift", lambda *a, **k: DriftMeasurement(
        (0.006, 0.0), (0.002, 0.0), (0.0, 0.0), (0.0, 0.0)))
    keeper = DriftKeeper(ctx, DriftMonitor(), lambda: 1, None, None, lambda: 0.0)
    assert keeper.measure_now("test") is None
    assert cal.top_mm == (0.006, 0.0) and cal.bottom_mm == (0.002, 0.0)
    assert fb.estimate["x"] == pytest.approx(4.0 + 5.0 - 2.0)
    assert fb.estimate["y"] == pytest.approx(-3.0)
    assert events[0][0] == "drift_update" and events[0][1]["applied"]
    assert events[0][1]["feedback_moved_um"] == pytest.approx([3.0, 0.0])
