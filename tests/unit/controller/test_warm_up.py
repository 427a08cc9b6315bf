"""The warm-up wait before a calibration (controller.warm_up), on an injected clock: it ends
when the temperature has settled, not before, and a machine still warming is a named error."""

from __future__ import annotations

import math

import pytest

from controller.warm_up import WarmUpError, WarmUpPlan, WarmUpTimeoutError, wait_until_warm


class Machine:
    """A warming machine on a fake wall clock: T = 22 + 6 (1 - exp(-t / tau)), t in machine s
    (``time_scale`` machine s per wall s)."""

    def __init__(self, tau_s: float = 1200.0, time_scale: float = 1.0) -> None:
        self.wall = 0.0
        self.tau_s = tau_s
        self.time_scale = time_scale
        self.reads = 0

    def clock(self) -> float:
        return self.wall

    def sleep(self, seconds: float) -> None:
        self.wall += seconds

    def temperature(self) -> float:
        self.reads += 1
        t = self.wall * self.time_scale
        return round(22.0 + 6.0 * (1.0 - math.exp(-t / self.tau_s)), 2)  # TEMP_C's 0.01 K

    def rate_k_per_min(self) -> float:
        t = self.wall * self.time_scale
        return 6.0 / self.tau_s * math.exp(-t / self.tau_s) * 60.0


@pytest.mark.parametrize("time_scale", [1.0, 10.0])
def test_the_wait_ends_once_the_temperature_has_settled(time_scale: float) -> None:
    machine = Machine(time_scale=time_scale)
    lines: list[str] = []
    rate = wait_until_warm(machine.temperature, WarmUpPlan(rate_k_per_min=0.02), lines.append,
                           time_scale, machine.clock, machine.sleep)
    waited_min = machine.wall * time_scale / 60.0
    # dT/dt = 0.3 exp(-t / 20 min) K/min falls to 0.02 at 54 min; judged over 5 min
    assert 48.0 < waited_min < 60.0
    assert rate <= 0.02
    assert machine.rate_k_per_min() < 0.025
    assert lines and "K/min" in lines[-1]


def test_a_machine_still_warming_at_the_timeout_is_a_named_error() -> None:
    machine = Machine()
    plan = WarmUpPlan(rate_k_per_min=0.02, timeout_s=1800.0)
    with pytest.raises(WarmUpTimeoutError, match=r"still warming after 30\.0 min"):
        wait_until_warm(machine.temperature, plan, lambda _: None, 1.0, machine.clock,
                        machine.sleep)
    assert machine.wall == pytest.approx(1800.0)


def test_a_warm_machine_is_judged_over_one_full_window() -> None:
    machine = Machine()
    wait_until_warm(lambda: 28.0, WarmUpPlan(rate_k_per_min=0.02, window_s=300.0),
                    lambda _: None, 1.0, machine.clock, machine.sleep)
    assert machine.wall == pytest.approx(300.0)


def test_a_step_in_the_window_is_judged_with_it() -> None:
    machine = Machine(tau_s=1.0)  # 22 C at the first reading, 28 C from the second on
    wait_until_warm(machine.temperature, WarmUpPlan(rate_k_per_min=0.02, window_s=300.0),
                    lambda _: None, 1.0, machine.clock, machine.sleep)
    assert machine.wall == pytest.approx(310.0)  # once the cold reading left the window


@pytest.mark.parametrize(("plan", "message"), [
    (WarmUpPlan(rate_k_per_min=0.0), "rate must be > 0"),
    (WarmUpPlan(rate_k_per_min=float("nan")), "rate must be > 0"),
    (WarmUpPlan(rate_k_per_min=0.02, window_s=-1.0), "window_s must be > 0"),
    (WarmUpPlan(rate_k_per_min=0.02, window_s=5.0, poll_s=10.0), "must not exceed"),
])
def test_a_bad_plan_is_refused_before_anything_is_read(plan: WarmUpPlan, message: str) -> None:
    machine = Machine()
    with pytest.raises(WarmUpError, match=message):
        wait_until_warm(machine.temperature, plan, lambda _: None, 1.0, machine.clock,
                        machine.sleep)
    assert machine.reads == 0


def test_a_temperature_that_is_not_a_number_is_refused() -> None:
    with pytest.raises(WarmUpError, match="not a number"):
        wait_until_warm(lambda: float("nan"), WarmUpPlan(rate_k_per_min=0.02), lambda _: None)
