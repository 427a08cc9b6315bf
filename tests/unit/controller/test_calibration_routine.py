"""The calibration routine against the simulator's world, in process (no wires, no threads).

A small fake station moves its axes instantly and renders frames with ``sim.world.World``
(the same geometry, imperfections and image chain as ``chipcell-sim``); the calibration is
then compared with the world's ground truth (benchmarks/calibration_truth.py).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from benchmarks.calibration_truth import calibration_errors, misses
from controller.calibration import (
    CalibrationAbortedError,
    CalibrationError,
    CalibrationPlan,
    check_drift,
    run_calibration,
)
from controller.calibration_model import nominal_calibration
from controller.geometry import NominalGeometry
from sim.clock import ManualClock
from sim.faults import FaultBoard
from sim.world import World
from sim.world_config import WorldConfig


class FakeAxis:
    """Controller side: move_to/wait/position; world side: position(t)/velocity(t)."""

    def __init__(self, name: str, moves: list[tuple[str, float]]) -> None:
        self.name = name
        self.pos = 0.0
        self._moves = moves

    # controller side
    def check_move(self, position: float, velocity: float | None = None) -> None:
        if not math.isfinite(position):
            raise ValueError(position)

    def move_to(self, position: float, velocity: float | None = None,
                accel: float | None = None) -> None:
        self._moves.append((self.name, float(position)))
        self.pos = float(position)

    def wait_in_position(self, timeout: float, cancel: object = None) -> None:
        return None

    # world side (AxisState) and controller side share the attribute name "position":
    # the world calls position(t); the controller reads .position -> see _ControllerAxis
    def at(self, t: float) -> float:
        return self.pos


class _WorldAxis:
    def __init__(self, axis: FakeAxis) -> None:
        self._axis = axis

    def position(self, t: float) -> float:
        return self._axis.pos

    def planned_position(self, t: float) -> float:
        return self._axis.pos

    def velocity(self, t: float) -> float:
        return 0.0


class _ControllerAxis(FakeAxis):
    @property
    def position(self) -> float:  # type: ignore[override]
        return self.pos


class FakeCamera:
    def __init__(self, world: World, name: str, blank_after: int | None = None) -> None:
        self.world, self.name = world, name
        self.count = 0
        self.blank_after = blank_after

    def grab(self, timeout: float = 2.0) -> Any:
        image, meta = self.world.grab(self.name)
        self.count += 1
        if self.blank_after is not None and self.count > self.blank_after:
            image = np.zeros_like(image)
        return type("Frame", (), {"image": image, "timestamp": meta["timestamp"], "seq": 0})


class FakeIo:
    def __init__(self, world: World) -> None:
        self.world = world

    def set_light(self, which: str, level: int) -> None:
        self.world.set_light(which, level)


class FakeStation:
    def __init__(self, seed: int, blank_top_after: int | None = None) -> None:
        self.moves: list[tuple[str, float]] = []
        self.axes = {n: _ControllerAxis(n, self.moves) for n in ("x", "y", "z", "theta")}
        clock = ManualClock()
        faults = FaultBoard(clock=clock.now, seed=seed)
        self.world = World(WorldConfig(), clock, {n: _WorldAxis(a) for n, a in self.axes.items()},
                           faults, seed)
        self.io = FakeIo(self.world)
        self.cameras = {"top": FakeCamera(self.world, "top", blank_top_after),
                        "bottom": FakeCamera(self.world, "bottom")}


@pytest.fixture(scope="module")
def calibrated() -> tuple[FakeStation, Any, list[str]]:
    station = FakeStation(seed=11)
    lines: list[str] = []
    cal = run_calibration(station, NominalGeometry(), lines.append, station_id="sim-1")
    return station, cal, lines


def test_calibration_meets_the_targets_against_truth(calibrated: Any) -> None:
    station, cal, lines = calibrated
    errors = calibration_errors(cal, station.world.truth())
    assert misses(errors) == {}, errors
    assert abs(errors["fiducial_um"]) < 3.0
    assert cal.residuals["top_rms_um"] < 0.5
    assert any("fiducial grid fitted" in line for line in lines)


def test_the_drift_reference_sees_both_marks_where_the_calibration_puts_them(
        calibrated: Any) -> None:
    """Step 9: the marks looked at once more the way a drift check does; on a machine that
    did not change meanwhile they are where the calibration puts them (the fake io board has
    no temperature sensor)."""
    _, cal, lines = calibrated
    reference = cal.details["drift_reference"]
    assert reference["fiducial_mm"] == pytest.approx(cal.fiducial, abs=0.001)
    assert reference["reticle_mm"] == pytest.approx(cal.reticle, abs=0.001)
    assert reference["temperature_c"] is None
    assert not [line for line in lines if "temperature not read" in line]


def test_nominal_values_miss_the_targets(calibrated: Any) -> None:
    """The comparison can fail: design values are far off the seeded machine."""
    station, _, _ = calibrated
    errors = calibration_errors(nominal_calibration(NominalGeometry()), station.world.truth())
    assert "camera_offset_um" in misses(errors)


def test_z_stays_at_travel_height(calibrated: Any) -> None:
    station, _, _ = calibrated
    z_moves = [p for name, p in station.moves if name == "z"]
    assert z_moves and all(p >= -1.0 for p in z_moves)


def test_drift_check_passes_then_fails_after_a_shift(calibrated: Any) -> None:
    station, cal, _ = calibrated
    result = check_drift(station, cal, tolerance_mm=0.005)
    assert result.ok, result.message
    assert result.error_mm < 0.002
    shifted = dataclasses.replace(cal, fiducial=(cal.fiducial[0] + 0.02, cal.fiducial[1]))
    bad = check_drift(station, shifted, tolerance_mm=0.005)
    assert not bad.ok
    assert "recalibrate" in bad.message
    assert bad.error_mm == pytest.approx(0.02, abs=0.003)


def test_lost_fiducial_aborts_naming_the_grid_point_and_moves_nothing_more() -> None:
    # the start shot, a drift reference, row 0, a reference, 2 points of row 1; then black
    station = FakeStation(seed=3, blank_top_after=10)
    with pytest.raises(CalibrationAbortedError, match=r"grid point \(row 1, col 2\) of 5x5"):
        run_calibration(station, NominalGeometry(), lambda line: None)
    last_xy = [m for m in station.moves if m[0] in ("x", "y")][-2:]
    # the last move made is the one to the failing grid point; nothing after it
    assert station.moves[-2:] == last_xy
    assert station.cameras["top"].count == 11


def test_low_z_refuses_xy_motion() -> None:
    station = FakeStation(seed=1)
    geometry = NominalGeometry(z_travel=-1.0, z_safe=-0.5)
    with pytest.raises(CalibrationError, match="safe height"):
        run_calibration(station, geometry, lambda line: None)
    assert not [m for m in station.moves if m[0] in ("x", "y")]


def test_bad_plan_is_refused_before_any_motion() -> None:
    station = FakeStation(seed=1)
    with pytest.raises(CalibrationError, match=r"plan\.grid"):
        run_calibration(station, NominalGeometry(), lambda line: None, CalibrationPlan(grid=2))
    assert station.moves == []


def test_cli_rejects_a_missing_config_and_an_empty_ready_file(
    tmp_path: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    from controller.calibration import main
    from controller.config import default_station_path

    assert main(["--config", str(tmp_path / "none.toml")]) == 2
    assert "none.toml" in capsys.readouterr().err
    empty = tmp_path / "ready.json"
    empty.write_text("")
    assert main(["--config", str(default_station_path()), "--ready", str(empty)]) == 2
    assert "empty" in capsys.readouterr().err
    assert main(["--config", str(default_station_path()), "--grid", "2"]) == 2
    assert "plan.grid" in capsys.readouterr().err
