"""The ring-down of ``chipcell calibrate`` against ``chipcell-sim --profile realistic`` at
time scale 1 (Modbus feedback reads over loopback, CANopen SDO uploads of 0x6064 for theta),
judged by the truth file's settling
parameters; then a short shaped move settles into the window where the drive's own
trapezoid rings for longer (in-position waits timed over the wire), and a still move ends
only once the encoder has stopped ringing."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest

from controller.cycle.motion import AxisProfile, Motion
from controller.cycle.shaping import shape
from controller.demo.ready import sim_drivers
from controller.vibration import measure_mode
from drivers.axis import move_together, wait_all
from drivers.station import Station
from tests.support.simproc import SimProcess


@pytest.fixture(scope="module")
def station() -> Iterator[tuple[Station, dict]]:
    with SimProcess("--profile", "realistic", "--seed", "2", truth=True) as sim:
        st = Station.connect(sim_drivers(sim.ready))
        try:
            for name in ("z", "theta", "x", "y"):
                st.axes[name].enable()
                st.axes[name].home()
            move_together({st.axes["x"]: 60.0, st.axes["y"]: 30.0})
            wait_all([st.axes["x"], st.axes["y"]], 10.0)
            yield st, sim.truth()["imperfections"]["axes"]
        finally:
            st.close()


@pytest.mark.parametrize(("name", "travel"), [("x", 10.0), ("y", 10.0), ("theta", 30.0)])
def test_ring_down_measures_the_sims_mode(station: tuple[Station, dict], name: str,
                                          travel: float) -> None:
    st, truth = station
    axis = st.axes[name]
    mode, fit = measure_mode(axis, travel, axis.default_velocity, axis.default_accel)
    true = truth[name]["settling"]
    w = 2 * math.pi * true["frequency_hz"]
    assert fit.samples_per_period >= 6  # the measurement's own floor (fewer under load)
    assert mode.frequency_hz == pytest.approx(true["frequency_hz"], rel=0.02)
    assert mode.damping_ratio == pytest.approx(true["damping_ratio"], rel=0.15)
    assert mode.gain_s2 == pytest.approx(true["excitation"] / w ** 2, rel=0.15)


def _settle_s(axis: object, target: float, velocity: float, accel: float,
              profile_s: float) -> float:
    t0 = time.monotonic()
    move_together({axis: target}, rates={axis: (velocity, accel)})  # type: ignore[dict-item]
    wait_all([axis], 5.0)  # type: ignore[list-item]
    return time.monotonic() - t0 - profile_s


def test_a_shaped_short_move_settles_sooner(station: tuple[Station, dict]) -> None:
    st, _ = station
    axis = st.axes["y"]
    mode, _ = measure_mode(axis, 10.0, axis.default_velocity, axis.default_accel)
    here = axis.position
    own = shape(0.7, axis.default_velocity, axis.default_accel, None, axis.tolerance)
    shaped = shape(0.7, axis.default_velocity, axis.default_accel, mode, axis.tolerance)
    plain, tuned = [], []
    for _ in range(3):
        plain.append(_settle_s(axis, here + 0.7, own.velocity, own.accel, own.profile_s))
        _settle_s(axis, here, own.velocity, own.accel, own.profile_s)
        tuned.append(_settle_s(axis, here + 0.7, shaped.velocity, shaped.accel,
                               shaped.profile_s))
        _settle_s(axis, here, own.velocity, own.accel, own.profile_s)
    plain.sort()
    tuned.sort()
    # the drive's own 0.7 mm triangle rings ~0.3 s into the 1 um window (realistic y)
    assert plain[1] > 0.15, (plain, tuned)
    assert tuned[1] < 0.5 * plain[1], (plain, tuned, shaped)
    assert tuned[1] + shaped.profile_s < plain[1] + own.profile_s


def _largest_deviation(axis: object, target: float, seconds: float) -> float:
    """Largest |encoder - target| (axis units) over ``seconds`` of fresh feedback reads."""
    end, worst = time.monotonic() + seconds, 0.0
    while time.monotonic() < end:
        worst = max(worst, abs(axis.sample_position() - target))  # type: ignore[attr-defined]
    return worst


def test_a_still_move_ends_when_the_encoder_has_stopped_ringing(
        station: tuple[Station, dict]) -> None:
    """In position (1 um) the frame still rings; a still move (what an exposure waits for)
    ends once the predicted ringing is inside 0.2 um, seen on the encoder."""
    st, _ = station
    axis = st.axes["y"]
    mode, _ = measure_mode(axis, 10.0, axis.default_velocity, axis.default_accel)
    motion = Motion({"y": axis}, {"y": AxisProfile(axis.default_velocity, axis.default_accel)})
    motion.modes, motion.windows = {"y": mode}, {"y": axis.tolerance}
    motion.shaping = False  # the drive's own trapezoid: it rings the most
    motion.still_windows = {"y": 0.0002}
    here = axis.position
    plain, still = [], []
    for _ in range(2):
        motion.move({"y": here + 12.0}, "plain", 5.0)
        plain.append(_largest_deviation(axis, here + 12.0, 0.06))  # two periods of 35 Hz
        motion.move({"y": here}, "back", 5.0)
        motion.move({"y": here + 12.0}, "still", 5.0, still=True)
        still.append(_largest_deviation(axis, here + 12.0, 0.06))
        motion.move({"y": here}, "back", 5.0, still=True)
    # 0.1 um counts and the servo's lag on top of the 0.2 um window
    assert max(still) <= 0.00035, (plain, still)
    assert min(plain) > 0.0005, (plain, still)
    assert motion.ledger.seconds["still:still"] > 0.1
