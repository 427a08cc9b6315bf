"""theta_play: theta's lost motion from readings of something the nozzle turns (issue 11)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.calibration import CalibrationError, CalibrationPlan, theta_play


class _Theta:
    """A theta axis with play: the load follows the motor through a dead band of ``play``
    deg (as sim.physics.backlash); the reading is the load's angle plus noise and an offset."""

    def __init__(self, play: float, noise: float = 0.0, seed: int = 1) -> None:
        self.play, self.noise = play, noise
        self.motor = self.load = 0.0
        self.rng = np.random.default_rng(seed)
        self.moves: list[float] = []

    def turn(self, angle: float) -> None:
        self.moves.append(angle)
        self.motor = angle
        self.load = min(max(self.load, angle - self.play / 2), angle + self.play / 2)

    def read(self) -> float:
        return 17.0 + self.load + float(self.rng.normal(0.0, self.noise)) if self.noise else (
            17.0 + self.load)


@pytest.mark.parametrize("play", [0.0, 0.02, 0.05])
def test_the_play_is_found_whatever_the_reading_offset(play: float) -> None:
    axis = _Theta(play)
    assert theta_play(axis.turn, axis.read, 0.0, 0.5, 3) == pytest.approx(play, abs=1e-12)
    # every reading comes after a move to the centre, from below and from above in turn
    assert axis.moves == [-0.5, 0.0, 0.5, 0.0] * 3


def test_noise_averages_over_the_repeats() -> None:
    found = [theta_play(a.turn, a.read, 0.0, 0.5, 5)
             for a in (_Theta(0.02, noise=0.002, seed=s) for s in range(20))]
    assert abs(float(np.mean(found)) - 0.02) < 0.001
    assert float(np.std(found)) < 0.002


def test_bad_arguments_and_plan_are_named() -> None:
    axis = _Theta(0.02)
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        theta_play(axis.turn, axis.read, 0.0, 0.5, 0)
    with pytest.raises(ValueError, match="travel must be > 0"):
        theta_play(axis.turn, axis.read, 0.0, 0.0, 3)
    with pytest.raises(CalibrationError, match="theta_backlash_travel_deg"):
        CalibrationPlan(theta_backlash_travel_deg=20.0).check()
    with pytest.raises(CalibrationError, match="theta_die_mm"):
        CalibrationPlan(theta_die_mm=0.0).check()
