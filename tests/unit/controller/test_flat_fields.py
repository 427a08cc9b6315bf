"""Flat-field files and corrected cameras on the station (:mod:`controller.flat_fields`), with
a real camera backend (:class:`drivers.camera.FolderCamera` replaying vignetted frames)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from controller.config import ConfigError, StationConfig, parse_station_config
from controller.flat_fields import (
    FlatFieldCamera,
    FlatFieldFileError,
    calibration_mismatch,
    configured_flat_field_ids,
    flat_field_cameras,
    flat_field_ids,
    install_flat_fields,
    load_flat_field,
    save_flat_field,
)
from drivers.camera import FolderCamera
from drivers.errors import CameraError
from vision.flat_field import FlatField

W, H = 64, 48


def _light() -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = (xx - (W - 1) / 2.0) ** 2 + (yy - (H - 1) / 2.0) ** 2
    return np.asarray(1.0 - 0.3 * r2 / r2.max())


def _camera(folder: Path, reflectance: np.ndarray, name: str = "top") -> FolderCamera:
    folder.mkdir()
    cv2.imwrite(str(folder / "frame.png"), np.rint(reflectance * _light()).astype(np.uint8))
    return FolderCamera(folder, loop=True, name=name)


def _flat() -> FlatField:
    return FlatField.from_frames([200.0 * _light()])


def _config(tmp_path: Path, **flat_field: object) -> StationConfig:
    data = {"station": {"id": "s"}, "flat_field": flat_field,
            "geometry": {"top_image_size": [W, H], "bottom_image_size": [W, H]}}
    return parse_station_config(data, tmp_path)


def test_a_saved_flat_field_reads_back(tmp_path: Path) -> None:
    flat = _flat()
    save_flat_field(flat, tmp_path / "f.npz", camera="top", frames=16, level=180.0)
    back = load_flat_field(tmp_path / "f.npz", "top", (W, H))
    assert np.allclose(back.gain, flat.gain, rtol=1e-6) and np.allclose(back.dark, 0.0)
    assert not list(tmp_path.glob(".*.tmp"))  # written through a temp file, replaced


@pytest.mark.parametrize(("setup", "message"), [
    ("missing", "does not exist"),
    ("text", "cannot be read"),
    ("other camera", "for camera 'bottom'"),
    ("other size", "64 x 48 px, camera top 80 x 48"),
    ("no gain", "no usable gain"),
    ("not ours", "not a chipcell flat-field file"),
])
def test_an_unusable_file_is_refused_by_name(tmp_path: Path, setup: str, message: str) -> None:
    path, size = tmp_path / "f.npz", (W, H)
    if setup == "text":
        path.write_text("not a flat field")
    elif setup == "other camera":
        save_flat_field(_flat(), path, camera="bottom", frames=1, level=1.0)
    elif setup == "no gain":
        np.savez(path, gain=np.full((H, W), np.nan), dark=np.zeros((H, W)),
                 meta=np.array('{"format": "chipcell-flat-field", "version": 1, '
                               '"camera": "top"}'))
    elif setup == "not ours":
        np.savez(path, gain=np.ones((H, W)), dark=np.zeros((H, W)), meta=np.array("{}"))
    elif setup == "other size":
        save_flat_field(_flat(), path, camera="top", frames=1, level=1.0)
        size = (80, 48)
    with pytest.raises(FlatFieldFileError, match=message) as info:
        load_flat_field(path, "top", size)
    assert "chipcell flat-field" in str(info.value)


def test_a_corrected_camera_gives_flat_mono8_frames(tmp_path: Path) -> None:
    raw = _camera(tmp_path / "frames", np.full((H, W), 150.0))
    cam = FlatFieldCamera(raw, _flat())
    frame = cam.grab(timeout=1.0)
    assert frame.image.dtype == np.uint8 and frame.image.shape == (H, W)
    assert int(np.ptp(raw.grab().image)) >= 40  # 30 % fall-off at the corners
    assert int(np.ptp(frame.image)) <= 2  # rounding of the raw frame and of the result
    wrong = FlatFieldCamera(raw, FlatField.from_frames([np.full((H, W + 1), 200.0)]))
    with pytest.raises(CameraError, match=r"\(48, 64\)") as info:
        wrong.grab(timeout=1.0)
    assert info.value.camera == "top"


def test_install_wraps_the_configured_cameras_once(tmp_path: Path) -> None:
    save_flat_field(_flat(), tmp_path / "top.npz", camera="top", frames=1, level=1.0)
    top = _camera(tmp_path / "t", np.full((H, W), 150.0))
    bottom = _camera(tmp_path / "b", np.full((H, W), 150.0), "bottom")
    station = SimpleNamespace(cameras={"top": top, "bottom": bottom})
    config = _config(tmp_path, top="top.npz")
    assert install_flat_fields(station, config) == ["top"]
    assert install_flat_fields(station, config) == ["top"]
    wrapped = station.cameras["top"]
    assert isinstance(wrapped, FlatFieldCamera) and wrapped.raw is top
    assert station.cameras["bottom"] is bottom
    none = dataclasses.replace(config, flat_field=dataclasses.replace(config.flat_field,
                                                                      paths={}))
    assert install_flat_fields(station, none) == []
    assert station.cameras["top"] is top


def test_install_changes_nothing_when_a_file_is_missing(tmp_path: Path) -> None:
    save_flat_field(_flat(), tmp_path / "top.npz", camera="top", frames=1, level=1.0)
    top = _camera(tmp_path / "t", np.full((H, W), 150.0))
    bottom = _camera(tmp_path / "b", np.full((H, W), 150.0), "bottom")
    station = SimpleNamespace(cameras={"top": top, "bottom": bottom})
    both = _config(tmp_path, top="top.npz", bottom="bottom.npz")
    with pytest.raises(FlatFieldFileError, match=r"bottom\.npz does not exist"):
        install_flat_fields(station, both)
    assert station.cameras == {"top": top, "bottom": bottom}
    del station.cameras["bottom"]
    with pytest.raises(FlatFieldFileError, match="no camera 'bottom'"):
        install_flat_fields(station, both)


def test_the_flat_field_table_is_checked(tmp_path: Path) -> None:
    config = _config(tmp_path, top="f/top.npz", frames=8, top_target_xy=[40.0, 20.0])
    ff = config.flat_field
    assert ff.paths == {"top": tmp_path / "f/top.npz"} and ff.frames == 8
    assert ff.top_target_xy == (40.0, 20.0)
    for bad, message in (({"frames": 0}, "flat_field.frames"),
                         ({"top_target_xy": [1.0]}, "flat_field.top_target_xy"),
                         ({"left": "x.npz"}, "flat_field.left")):
        with pytest.raises(ConfigError, match=message):
            _config(tmp_path, **bad)


def _station_with_top_flat_field(tmp_path: Path) -> tuple[SimpleNamespace, StationConfig]:
    """A station of two replaying cameras with top.npz installed on its top camera, and the
    config that names it."""
    save_flat_field(_flat(), tmp_path / "top.npz", camera="top", frames=1, level=1.0)
    station = SimpleNamespace(cameras={"top": _camera(tmp_path / "t", np.full((H, W), 9.0)),
                                       "bottom": _camera(tmp_path / "b", np.full((H, W), 9.0))})
    config = _config(tmp_path, top="top.npz")
    install_flat_fields(station, config)
    return station, config


def test_a_calibration_is_matched_to_the_flat_fields_it_was_measured_on(tmp_path: Path) -> None:
    station, corrected = _station_with_top_flat_field(tmp_path)
    assert flat_field_cameras(station) == ["top"]
    with_top = SimpleNamespace(details={"flat_fields": ["top"]})
    older = SimpleNamespace(details={})  # a file from before flat fields: none
    assert calibration_mismatch(with_top, flat_field_ids(station)) is None
    assert calibration_mismatch(with_top, configured_flat_field_ids(corrected)) is None
    assert calibration_mismatch(older, configured_flat_field_ids(_config(tmp_path))) is None
    assert calibration_mismatch(older, flat_field_ids(station)) == (
        "the calibration was measured with the flat field of no camera, the station divides "
        "out that of top: run chipcell calibrate again")
    assert "of top, the station divides out that of no camera" in str(
        calibration_mismatch(with_top, {}))


def test_a_flat_field_measured_again_after_the_calibration_is_told(tmp_path: Path) -> None:
    station, config = _station_with_top_flat_field(tmp_path)
    ids = flat_field_ids(station)
    assert list(ids) == ["top"] and len(ids["top"]) == 16
    cal = SimpleNamespace(details={"flat_fields": ["top"], "flat_field_ids": ids})
    assert calibration_mismatch(cal, configured_flat_field_ids(config)) is None  # that file
    # the same camera measured again, under light 1 % brighter on one side
    again = FlatField.from_frames([200.0 * _light() * np.linspace(1.0, 1.01, W)[None, :]])
    save_flat_field(again, tmp_path / "top.npz", camera="top", frames=1, level=1.0)
    new_id = configured_flat_field_ids(config)["top"]
    assert new_id != ids["top"]
    assert calibration_mismatch(cal, configured_flat_field_ids(config)) == (
        f"the flat field divided out of camera top ({new_id}) is not the one the calibration "
        f"was measured with ({ids['top']}; measured again since): run chipcell calibrate again")
    # a running station still divides out the flat field it loaded: that one fits
    assert calibration_mismatch(cal, flat_field_ids(station)) is None
    # a calibration from before the ids: compared by camera only
    assert calibration_mismatch(SimpleNamespace(details={"flat_fields": ["top"]}),
                                configured_flat_field_ids(config)) is None
    with pytest.raises(FlatFieldFileError, match="does not exist"):
        configured_flat_field_ids(_config(tmp_path, top="missing.npz"))
