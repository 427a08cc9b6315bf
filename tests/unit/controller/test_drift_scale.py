"""The drift check and the axes' thermal scale (:func:`controller.job.drift.measure_drift`).

A fake machine whose axes read ``1 + s`` short of their true travel (true = reading * (1 + s),
about home, as a warm ball screw or linear scale does) and whose top camera drifted off its
calibrated offset. A site is then seen by the top camera and the nozzle sent to it in the
axes' readings, as the cycle does: where the nozzle really lands against the site is the
placement error the drift check must remove. With the reticle alone it is ``s`` times the
reticle's x (10.4 um at 69 ppm, 6 K of warm-up at 11.5 ppm/K).
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.job.drift import (
    DriftCheckError,
    DriftCorrectedCalibration,
    DriftMeasurement,
    measure_drift,
)
from tests.unit.controller.test_compensation import Cam, FakeCal

FIDUCIAL, RETICLE = (20.0, 20.0), (150.0, 20.0)
#: where the fiducial is seen when the calibration ends: 1.3 um off the calibration's own
#: fiducial (a grid fit's centre), as on the realistic simulator; read as a scale against the
#: calibration's fiducial, that would be 10 ppm
FIDUCIAL_SEEN = (20.0013, 20.0)
PPM = 69.0  # 6 K at 11.5 ppm/K


class MarkedCal(FakeCal):
    fiducial = FIDUCIAL

    def __init__(self) -> None:
        self.details = {"drift_reference": {"fiducial_mm": list(FIDUCIAL_SEEN),
                                            "reticle_mm": list(RETICLE),
                                            "temperature_c": None}}


class ScaledMachine:
    """Readings ``pos``; true head = reading * (1 + scale); top camera ``top`` mm off its
    calibrated (-40, 0) offset; the up-looking camera ``bottom`` mm off (150, 20)."""

    def __init__(self, scale: tuple[float, float], top: tuple[float, float],
                 bottom: tuple[float, float]) -> None:
        self.scale, self.top, self.bottom = scale, top, bottom
        self.pos = {"x": 0.0, "y": 0.0, "theta": 0.0}
        self.cal = MarkedCal()
        self.moves = 0

    def move(self, targets: dict[str, float], label: str, timeout: float,
             still: bool = False) -> None:
        self.pos.update(targets)
        self.moves += 1

    def position(self, name: str) -> float:
        return self.pos[name]

    def true_head(self, hx: float, hy: float) -> tuple[float, float]:
        return (hx * (1 + self.scale[0]), hy * (1 + self.scale[1]))

    def pixel_of(self, x: float, y: float) -> tuple[float, float]:
        """Where the top camera, over the head's readings now, sees the true point (x, y)."""
        hx, hy = self.true_head(self.pos["x"], self.pos["y"])
        cx, cy = hx - 40.0 + self.top[0], hy + self.top[1]
        return (50 + (x - cx) / 0.005, 50 - (y - cy) / 0.005)

    def cross(self, image: np.ndarray) -> tuple[float, float]:
        hx = self.true_head(self.pos["x"], self.pos["y"])[0]
        mark = min((FIDUCIAL_SEEN, RETICLE), key=lambda m: abs(m[0] - (hx - 40.0)))
        return self.pixel_of(*mark)

    def tip(self, image: np.ndarray) -> tuple[float, float]:
        tx, ty = self.true_head(self.pos["x"], self.pos["y"])
        return self.cal.bottom_pixel(tx - self.bottom[0], ty - self.bottom[1])

    def landing_error_um(self, cal: DriftCorrectedCalibration, site: tuple[float, float]
                         ) -> tuple[float, float]:
        """The camera over the site, the site seen, the nozzle sent there: true landing minus
        the site (um)."""
        self.pos["x"], self.pos["y"] = cal.head_for_camera_at(*site)
        u, v = self.pixel_of(*site)
        nx, ny = cal.top_point(u, v, self.pos["x"], self.pos["y"])
        lx, ly = self.true_head(nx, ny)
        return ((lx - site[0]) * 1000, (ly - site[1]) * 1000)


def _checked(machine: ScaledMachine, scale: str
             ) -> tuple[DriftCorrectedCalibration, DriftMeasurement]:
    cal = DriftCorrectedCalibration(machine.cal)
    found = measure_drift(machine, Cam(), Cam(), cal, (50.0, 50.0), machine.cross, machine.tip,
                          5.0, 2.0, scale=scale)
    cal.top_mm = found.top
    assert found.bottom is not None
    cal.bottom_mm = found.bottom
    return cal, found


@pytest.mark.parametrize("site", [(100.0, 60.0), (40.0, 120.0), (180.0, 30.0)])
def test_with_the_scale_measured_the_nozzle_lands_on_the_site(site: tuple[float, float]) -> None:
    machine = ScaledMachine((PPM * 1e-6, PPM * 1e-6), top=(0.021, -0.012), bottom=(0.004, 0.002))
    cal, found = _checked(machine, "xy")
    assert found.scale == pytest.approx((PPM * 1e-6, PPM * 1e-6), rel=1e-6)
    ex, ey = machine.landing_error_um(cal, site)
    assert abs(ex) < 0.01 and abs(ey) < 0.01, (ex, ey)


def test_the_reticle_alone_puts_every_die_the_scale_times_the_reticle_off() -> None:
    machine = ScaledMachine((PPM * 1e-6, PPM * 1e-6), top=(0.021, -0.012), bottom=(0.0, 0.0))
    cal, found = _checked(machine, "off")
    assert found.scale is None
    ex, ey = machine.landing_error_um(cal, (100.0, 60.0))
    assert ex == pytest.approx(PPM * 1e-6 * RETICLE[0] * 1000, rel=0.02)  # 10.4 um
    assert ey == pytest.approx(PPM * 1e-6 * RETICLE[1] * 1000, rel=0.02)
    # x only: y's part is left, x's is gone
    machine.pos = {"x": 0.0, "y": 0.0, "theta": 0.0}
    cal, found = _checked(machine, "x")
    ex, ey = machine.landing_error_um(cal, (100.0, 60.0))
    assert abs(ex) < 0.01
    assert ey == pytest.approx(PPM * 1e-6 * RETICLE[1] * 1000, rel=0.02)


def test_measuring_the_scale_looks_at_the_fiducial_as_well() -> None:
    machine = ScaledMachine((0.0, 0.0), top=(0.0, 0.0), bottom=(0.0, 0.0))
    _checked(machine, "off")
    reticle_only = machine.moves
    machine.moves = 0
    _checked(machine, "xy")
    assert machine.moves == reticle_only + 1


def test_marks_too_close_in_x_are_named_with_the_setting_that_skips_the_scale() -> None:
    machine = ScaledMachine((0.0, 0.0), top=(0.0, 0.0), bottom=(0.0, 0.0))
    machine.cal.fiducial = (130.0, 60.0)
    with pytest.raises(DriftCheckError, match=r"20\.0 mm apart in x") as got:
        _checked(machine, "xy")
    assert "drift_scale" in got.value.remedy


def test_a_calibration_without_a_drift_reference_is_named_with_both_ways_out() -> None:
    machine = ScaledMachine((0.0, 0.0), top=(0.0, 0.0), bottom=(0.0, 0.0))
    for details in ({}, {"drift_reference": {"fiducial_mm": [20.0, 20.0]}},
                    {"drift_reference": {"fiducial_mm": [20.0, "x"], "reticle_mm": [150, 20]}}):
        machine.cal.details = details
        with pytest.raises(DriftCheckError, match="no drift reference") as got:
            _checked(machine, "x")
        assert "chipcell calibrate" in got.value.remedy and "drift_scale" in got.value.remedy
    _checked(machine, "off")  # the reticle alone needs none


def test_an_unknown_scale_mode_is_refused() -> None:
    machine = ScaledMachine((0.0, 0.0), top=(0.0, 0.0), bottom=(0.0, 0.0))
    with pytest.raises(ValueError, match="drift scale must be one of"):
        _checked(machine, "yx")
