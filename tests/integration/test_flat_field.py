"""`chipcell flat-field` against `chipcell-sim` (the `realistic` profile's 25 % fall-off on the
top camera), and the refusals of a station whose flat-field file is missing."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.calibration import main as calibrate_main
from controller.calibration_model import load_calibration
from controller.config import FlatFieldConfig, load_station_config
from controller.flat_field_command import main as flat_field_main
from controller.flat_fields import (
    FlatFieldCamera,
    calibration_mismatch,
    configured_flat_field_ids,
    install_flat_fields,
)
from controller.job.run import run_job
from controller.job.session import JobStartError
from drivers.station import Station
from tests.integration.job_support import (
    TIME_SCALE,
    job_with,
    placement_errors,
    station_data,
    toml_text,
)
from tests.support.simproc import SimProcess

#: the sim's white tile (sim.world_config.MarksConfig) and its fiducial cross
TILE_XY, FIDUCIAL_XY = [40.0, 20.0], [20.0, 20.0]


def _station(folder: Path, ready: dict[str, Any], **flat_field: Any) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    data = station_data(ready)
    data["api"]["port"] = 0
    data["flat_field"] = flat_field
    path = folder / "station.toml"
    path.write_text(toml_text(data))
    return path


def _flat_field_cli(station: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "controller.cli", "flat-field", "--config",
                           str(station), "--camera", "top", *extra],
                          capture_output=True, text=True, timeout=120)


def test_flat_field_capture_over_the_white_tile(tmp_path: Path) -> None:
    with SimProcess("--profile", "realistic", "--time-scale", "10", truth=True) as sim:
        station = _station(tmp_path, sim.ready, top="flat-top.npz", top_target_xy=TILE_XY)
        done = _flat_field_cli(station)
        assert done.returncode == 0, done.stderr
        summary = json.loads(done.stdout)
        falloff = sim.truth()["imperfections"]["optics"]["top_falloff"]
        # gain 1 - f (r / r_corner)^2 has the mean 1 - f / 3 over the square frame
        corner = (1.0 - falloff) / (1.0 - falloff / 3.0)
        assert falloff >= 0.2 and summary["frames"] == 16
        # the tile's reflectance 200 under the light at 200 of 255, times the mean gain
        assert summary["mean_level"] == pytest.approx(200.0 * 200.0 / 255.0 * (1 - falloff / 3),
                                                      rel=0.02)
        assert summary["gain_corners"] == pytest.approx([corner] * 4, abs=0.01)
        assert (tmp_path / "flat-top.npz").exists()
        smooth = _flat_field_cli(station, "--order", "2", "--frames", "4",
                                 "--out", str(tmp_path / "smooth.npz"))
        assert smooth.returncode == 0, smooth.stderr
        # a degree-2 polynomial holds the r^2 fall-off and none of the flat frames' noise
        assert json.loads(smooth.stdout)["gain_corners"] == pytest.approx([corner] * 4,
                                                                          abs=0.002)
        config = load_station_config(station)
        st = Station.connect(config.drivers)  # type: ignore[arg-type]
        try:  # the head is still over the tile
            raw = np.asarray(st.cameras["top"].grab(timeout=2.0).image, float)
            assert install_flat_fields(st, config) == ["top"]
            assert isinstance(st.cameras["top"], FlatFieldCamera)
            fixed = np.asarray(st.cameras["top"].grab(timeout=2.0).image, float)
        finally:
            st.close()
    # raw: 25 % fall-off (std 8 grey); corrected: the sensor's noise (1.5) and rounding
    assert float(raw.std()) > 6.0
    assert float(fixed.std()) < 2.2
    assert abs(float(fixed[:40, :40].mean() - fixed[380:420, 380:420].mean())) < 1.0


def test_a_target_with_a_mark_in_view_is_refused(tmp_path: Path) -> None:
    with SimProcess("--profile", "realistic", "--time-scale", "10") as sim:
        station = _station(tmp_path, sim.ready, top="flat-top.npz", top_target_xy=FIDUCIAL_XY)
        done = _flat_field_cli(station, "--frames", "4")
    assert done.returncode == 4, done.stderr
    assert "not uniform" in done.stderr and not (tmp_path / "flat-top.npz").exists()


def test_bad_capture_options_are_refused_before_anything_moves(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with SimProcess("--time-scale", "10") as sim:
        station = str(_station(tmp_path, sim.ready, top="flat-top.npz"))
        bare = str(_station(tmp_path / "bare", sim.ready))
        for args, message in ((["--config", station, "--camera", "top", "--order", "9"],
                               "--order must be 0..8"),
                              (["--config", station, "--camera", "top", "--frames", "0"],
                               "--frames must be 1..256"),
                              (["--config", bare, "--camera", "top"],
                               "[flat_field] top names no file")):
            assert flat_field_main(args) == 2
            assert message in capsys.readouterr().err
        homed = Station.connect(load_station_config(station).drivers)  # type: ignore[arg-type]
        try:
            assert not any(homed.axes[n].status.homed for n in ("x", "y", "z"))
        finally:
            homed.close()


def test_a_missing_flat_field_refuses_calibration_and_jobs(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with SimProcess("--time-scale", "10") as sim:
        station = _station(tmp_path, sim.ready, top="flat-top.npz")
        assert calibrate_main(["--config", str(station)]) == 2
        err = capsys.readouterr().err
        assert "flat-top.npz does not exist" in err and "chipcell flat-field" in err
        assert not (tmp_path / "calibration.json").exists()
        with pytest.raises(JobStartError, match=r"flat-top\.npz does not exist"):
            run_job(load_station_config(station), job_with(1), nominal=True, api=False,
                    progress=False, say=lambda line: None)


def test_a_job_runs_on_corrected_frames(tmp_path: Path) -> None:
    # flat field first, then calibration and a job on the frames it corrects (realistic
    # machine, 25 % fall-off): every die placed on its cross within the README's 5 um
    with SimProcess("--profile", "realistic", "--time-scale", TIME_SCALE, truth=True) as sim:
        station = _station(tmp_path, sim.ready, top="flat-top.npz", top_target_xy=TILE_XY)
        assert _flat_field_cli(station).returncode == 0
        assert calibrate_main(["--config", str(station)]) == 0
        config = load_station_config(station)
        said: list[str] = []
        result = run_job(config, job_with(3), time_scale=float(TIME_SCALE), api=False,
                         progress=False, say=said.append, operator_timeout_s=5.0)
        truth = sim.truth()
        # the same calibration on a station that no longer corrects: a warning as the job
        # starts (it then meets the first job's dies on its sites, and holds)
        raw = dataclasses.replace(config, flat_field=FlatFieldConfig())
        warned: list[str] = []
        run_job(raw, job_with(1, **{"job.id": "raw-frames"}), time_scale=float(TIME_SCALE),
                api=False, progress=False, say=warned.append, operator_timeout_s=1.0)
        cal = load_calibration(config.calibration.path, "sim-1", None)
        fits = calibration_mismatch(cal, configured_flat_field_ids(config))
        # the flat field measured again (fresh frames): the calibration no longer fits it
        assert _flat_field_cli(station).returncode == 0
        again = calibration_mismatch(cal, configured_flat_field_ids(config))
    assert result.status == "complete", result.message
    assert "flat field divided out of camera top" in said
    assert not [line for line in said if line.startswith("warning:")], said
    assert cal.details["flat_fields"] == ["top"] and fits is None
    assert ("warning: the calibration was measured with the flat field of top, the station "
            "divides out that of no camera: run chipcell calibrate again") in warned
    errors = placement_errors(truth)
    assert len(errors) == 3 and all(e < 5.0 and a < 0.05 for _, e, a in errors), errors
    assert "measured again since): run chipcell calibrate again" in str(again)


def _demo(out: Path, *extra: str) -> str:
    env = {**os.environ, "CHIPCELL_API_PORT": "0"}  # ephemeral: tests run side by side
    proc = subprocess.run([sys.executable, "-m", "controller.cli", "demo", "--dies", "2",
                           "--time-scale", TIME_SCALE, "--out", str(out), "--no-progress",
                           *extra], capture_output=True, text=True, timeout=240, env=env)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text[-3000:]
    return text


def test_the_demo_with_a_flat_field_and_without_it(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    text = _demo(out, "--flat-field")
    assert "flat field of the top camera ->" in text and "job demo-24 complete" in text
    assert "flat field divided out of camera top" in text
    cal = load_calibration(out / "calibration.json", "sim-1", max_age_s=None)
    assert cal.details["flat_fields"] == ["top"]
    # the same folder without the flat field: that calibration does not fit, so it calibrates
    text = _demo(out)
    assert "calibration needed: the calibration was measured with the flat field of top" in text
    assert "flat field divided out" not in text
    assert load_calibration(out / "calibration.json", "sim-1", None).details["flat_fields"] == []
