"""Station calibration model and file (controller.calibration_model, controller.geometry)."""

from __future__ import annotations

import dataclasses
import json
import os
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from controller.calibration_model import (
    CALIBRATION_VERSION,
    CalibrationFileError,
    StationCalibration,
    load_calibration,
    nominal_calibration,
    save_calibration,
)
from controller.geometry import GeometryConfigError, NominalGeometry
from vision.calibration import PixelToStage

CREATED = "2026-12-13T05:00:00Z"
NOW = datetime(2026, 12, 13, 6, 0, 0, tzinfo=UTC)


def calibration(station_id: str = "cell-1") -> StationCalibration:
    top = PixelToStage.from_parameters(0.3, 0.00501, -0.00499, (-40.1, 0.05), (399.5, 399.5),
                                       k1=-0.001, norm_px=400.0)
    bottom = PixelToStage.from_parameters(-0.2, 0.00498, 0.00502, (150.0, 20.0),
                                          (319.5, 319.5), k1=0.001, norm_px=320.0)
    return StationCalibration(
        version=CALIBRATION_VERSION, station_id=station_id, created=CREATED,
        software_version="0.1.0", residuals={"top_rms_um": 0.1}, fiducial=(20.01, 19.99),
        top=top, bottom=bottom, runout=(0.003, -0.004), theta_ref_deg=0.0,
        reticle=(150.0, 20.0), gantry_skew_deg=0.01, details={"grid": [5, 5]},
    )


# --- geometry --------------------------------------------------------------------------------
def test_geometry_defaults_are_the_standard_machine() -> None:
    g = NominalGeometry.from_mapping({})
    assert g.top_camera_offset == (-40.0, 0.0)
    assert g.bottom_camera_xy == (150.0, 20.0)
    assert g.fiducial_xy == (20.0, 20.0)
    assert g.top_pixel_mm == 0.005
    assert NominalGeometry.from_mapping(g.to_mapping()) == g


def test_geometry_reads_values() -> None:
    g = NominalGeometry.from_mapping({"top_pixel_um": 4.8, "fiducial_xy": [21, 19.5]})
    assert g.top_pixel_um == 4.8
    assert g.fiducial_xy == (21.0, 19.5)


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"top_pixle_um": 5.0}, "geometry.top_pixle_um"),
        ({"top_pixel_um": "5"}, "geometry.top_pixel_um"),
        ({"top_pixel_um": -1.0}, "geometry.top_pixel_um"),
        ({"fiducial_xy": [1.0]}, "geometry.fiducial_xy"),
        ({"top_image_size": [800.5, 800]}, "geometry.top_image_size"),
        ({"top_image_y_axis": "down"}, "geometry.top_image_y_axis"),
        ({"z_travel": -5.0}, "geometry.z_travel"),
        ({"z_pick": True}, "geometry.z_pick"),
    ],
)
def test_bad_geometry_names_the_key(table: dict[str, object], key: str) -> None:
    with pytest.raises(GeometryConfigError, match=f"^{key}:"):
        NominalGeometry.from_mapping(table)


# --- model -----------------------------------------------------------------------------------
def test_top_point_and_head_for_camera_are_consistent() -> None:
    cal = calibration()
    hx, hy = cal.head_for_camera_at(100.0, 50.0)
    x, y = cal.top_point(399.5, 399.5, hx, hy)
    assert (x, y) == pytest.approx((100.0, 50.0), abs=1e-12)
    u, v = cal.top_pixel(100.2, 49.9, hx, hy)
    assert cal.top_point(u, v, hx, hy) == pytest.approx((100.2, 49.9), abs=1e-9)


def test_image_angles_map_with_the_mirror_of_each_camera() -> None:
    cal = nominal_calibration(NominalGeometry())
    assert cal.top_angle(10.0) == pytest.approx(10.0)  # down-looking: CCW stays CCW
    assert cal.bottom_angle(10.0) == pytest.approx(-10.0)  # up-looking: mirrored
    rotated = calibration()
    assert rotated.top_angle(0.0) == pytest.approx(0.3, abs=1e-9)


def _image_angle_of_square(matrix: np.ndarray, machine_deg: float) -> float:
    """What an outline fit reads for a machine square at ``machine_deg``: the mean of its two
    edge families' image angles (deg CCW on screen, y down), folded to one edge."""
    inverse = np.linalg.inv(matrix)
    angles = []
    for k in (0.0, 90.0):
        a = np.radians(machine_deg + k)
        u, v = inverse @ np.array([np.cos(a), np.sin(a)])
        angles.append(float(np.degrees(np.arctan2(-v, u))))
    first, second = angles
    return first + ((second - first + 45.0) % 90.0 - 45.0) / 2.0


@pytest.mark.parametrize("machine_deg", [-2.5, 0.7, 3.2, 30.0])
def test_a_square_on_pixels_that_are_not_square_reads_its_machine_angle(
        machine_deg: float) -> None:
    # seed 33's up-looking camera: pixels 5.034 x 4.993 um (0.8 %), turned -0.07 deg, mirrored;
    # mapping the fitted image angle as one direction read 0.8 % of the angle off
    # (16 mdeg at 2 deg), the die's "nozzle and theta" error there
    bottom = PixelToStage.from_parameters(-0.07, 0.005034, 0.004993, (150.0, 20.0),
                                          (319.5, 319.5), k1=0.0, norm_px=320.0)
    top = PixelToStage.from_parameters(0.18, 0.004983, -0.004999, (-40.0, 0.0),
                                       (399.5, 399.5), k1=0.0, norm_px=400.0)
    cal = dataclasses.replace(calibration(), top=top, bottom=bottom)
    for camera, model in ((cal.bottom_angle, bottom), (cal.top_angle, top)):
        seen = _image_angle_of_square(model.matrix, machine_deg)
        off = (camera(seen) - machine_deg + 45.0) % 90.0 - 45.0  # a square's angle: mod 90
        assert off == pytest.approx(0.0, abs=1e-6)


def test_a_shape_angle_keeps_its_turn_beyond_45_degrees() -> None:
    """A die found by its template over the full circle keeps its own angle, not a folded
    one: the shape mapping only corrects it, on isotropic and anisotropic pixels alike."""
    nominal = nominal_calibration(NominalGeometry())
    assert nominal.top_angle(170.0) == pytest.approx(170.0)
    assert nominal.bottom_angle(-120.0) == pytest.approx(120.0)
    cal = calibration()
    for image_angle in (-170.0, -100.0, 60.0, 135.0):
        direction = cal.top_angle(image_angle)
        assert abs((direction - (image_angle + 0.3) + 180.0) % 360.0 - 180.0) < 0.5


def test_tip_position_follows_the_runout_and_inverts() -> None:
    cal = calibration()
    for theta in (0.0, 90.0, -135.0):
        hx, hy = cal.head_for_tip_at(10.0, 20.0, theta)
        assert cal.tip_position(hx, hy, theta) == pytest.approx((10.0, 20.0), abs=1e-12)
    # a quarter turn CCW turns the run-out vector by 90 degrees
    assert cal.runout_at(90.0) == pytest.approx((0.004, 0.003), abs=1e-12)
    assert cal.tip_position(0.0, 0.0, 0.0) == pytest.approx((0.003, -0.004))


def test_nominal_calibration_uses_design_values() -> None:
    g = NominalGeometry()
    cal = nominal_calibration(g)
    assert cal.nominal
    assert cal.camera_offset == pytest.approx((-40.0, 0.0))
    assert cal.bottom_point(319.5, 319.5) == pytest.approx((150.0, 20.0))
    # image y down is machine -y for the top camera, +y for the bottom camera
    assert cal.top_point(399.5, 409.5, 0.0, 0.0) == pytest.approx((-40.0, -0.05))
    assert cal.bottom_point(319.5, 329.5) == pytest.approx((150.0, 20.05))


def test_dict_round_trip_is_exact() -> None:
    cal = calibration()
    again = StationCalibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert again.fiducial == cal.fiducial and again.runout == cal.runout
    pts = np.array([[10.0, 700.0], [400.0, 20.0]])
    np.testing.assert_array_equal(again.top.apply(pts), cal.top.apply(pts))
    assert again.to_dict() == cal.to_dict()


# --- file ------------------------------------------------------------------------------------
def test_save_then_load(tmp_path: Path) -> None:
    path = tmp_path / "cal" / "station.json"
    save_calibration(calibration(), path)
    cal = load_calibration(path, "cell-1", max_age_s=7200.0, now=NOW)
    assert cal.station_id == "cell-1"
    assert cal.gantry_skew_deg == 0.01
    assert [p.name for p in path.parent.iterdir()] == ["station.json"]  # no temp left


def test_missing_file_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(CalibrationFileError, match=r"does not exist.*chipcell calibrate"):
        load_calibration(tmp_path / "none.json", "cell-1", None)


@pytest.mark.parametrize(
    "damage",
    [
        lambda text: text[: len(text) // 2],  # truncated
        lambda text: text.replace('"k1": -0.001', '"k1": -0.002'),  # edited value
        lambda text: "",
        lambda text: json.dumps({k: v for k, v in json.loads(text).items() if k != "checksum"}),
        lambda text: "[1, 2]",
    ],
    ids=["truncated", "edited", "empty", "no-checksum", "not-an-object"],
)
def test_corrupt_file_is_an_error(tmp_path: Path, damage: object) -> None:
    path = tmp_path / "c.json"
    save_calibration(calibration(), path)
    text = path.read_text()
    assert '"k1": -0.001' in text
    path.write_text(damage(text))  # type: ignore[operator]
    with pytest.raises(CalibrationFileError, match=r"corrupt|must be|checksum"):
        load_calibration(path, "cell-1", None, now=NOW)


def test_stale_file_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    save_calibration(calibration(), path)
    later = NOW + timedelta(days=3)
    with pytest.raises(CalibrationFileError, match="stale"):
        load_calibration(path, "cell-1", max_age_s=86400.0, now=later)
    assert load_calibration(path, "cell-1", max_age_s=None, now=later).station_id == "cell-1"


def test_future_file_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    save_calibration(calibration(), path)
    with pytest.raises(CalibrationFileError, match="future"):
        load_calibration(path, "cell-1", None, now=NOW - timedelta(days=1))


def test_wrong_station_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    save_calibration(calibration("cell-2"), path)
    with pytest.raises(CalibrationFileError, match="'cell-2', not 'cell-1'"):
        load_calibration(path, "cell-1", None, now=NOW)


def test_wrong_version_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    d = calibration().to_dict()
    d["version"] = CALIBRATION_VERSION + 1
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationFileError, match="version 2 is not supported"):
        load_calibration(path, "cell-1", None, now=NOW)


def test_nominal_file_is_refused_unless_asked(tmp_path: Path) -> None:
    path = tmp_path / "c.json"
    save_calibration(nominal_calibration(NominalGeometry(), "cell-1"), path)
    with pytest.raises(CalibrationFileError, match="nominal"):
        load_calibration(path, "cell-1", None)
    assert load_calibration(path, "cell-1", None, allow_nominal=True).nominal


def test_failed_write_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "c.json"
    save_calibration(calibration(), path)
    before = path.read_text()

    def broken_replace(src: str, dst: str) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        save_calibration(calibration("cell-9"), path)
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["c.json"]
