"""`chipcell calibrate` against `chipcell-sim` over the real wires, judged by the sim's truth.

Issue 7 targets (calibration vs the truth file's imperfections): camera scale <= 0.05 %,
rotation <= 0.01 deg, nozzle offset <= 2 um, theta centre <= 2 um, any point of the field of
view within 1 um; for three seeds.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from benchmarks.calibration_truth import calibration_errors, misses
from controller.calibration import (
    CalibrationAbortedError,
    CalibrationPlan,
    find_cross,
    main,
    run_calibration,
)
from controller.calibration_model import load_calibration
from controller.config import default_station_path
from controller.demo.ready import sim_drivers
from controller.geometry import NominalGeometry
from controller.warm_up import WarmUpPlan, wait_until_warm
from drivers.station import Station
from tests.support.simproc import SimProcess


@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.slow),
                                  pytest.param(3, marks=pytest.mark.slow)])
def test_calibrate_recovers_the_seeded_imperfections(
    seed: int, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "calibration.json"
    with SimProcess("--seed", str(seed), "--time-scale", "10", truth=True) as sim:
        ready = tmp_path / "ready.json"
        ready.write_text(json.dumps(sim.ready) + "\n")
        code = main(["--config", str(default_station_path()), "--ready", str(ready),
                     "--out", str(out)])
        truth = sim.truth()
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    assert summary["file"] == str(out)
    cal = load_calibration(out, "sim-1", max_age_s=3600.0)
    errors = calibration_errors(cal, truth)
    print(f"seed {seed}: " + json.dumps({k: round(v, 5) for k, v in errors.items()}))
    assert misses(errors) == {}, errors
    # the machine really was imperfect: nominal values would be off by much more
    assert np.hypot(*(np.array(cal.camera_offset) - (-40.0, 0.0))) > 0.002


def test_lost_fiducial_aborts_and_nothing_moves_after(tmp_path: Path) -> None:
    with SimProcess("--seed", "5", "--time-scale", "10") as sim:
        station = Station.connect(sim_drivers(sim.ready))
        try:
            station.enable_all()
            station.home_all()
            calls = 0

            def finder(image: np.ndarray) -> Any:
                nonlocal calls
                calls += 1
                # after the start shot, a drift reference, row 0, a reference and the first
                # point of row 1: black frames
                if calls == 9:
                    sim.control({"cmd": "fault", "kind": "camera_black", "camera": "top",
                                 "count": 5})
                return find_cross(image)

            with pytest.raises(CalibrationAbortedError,
                               match=r"grid point \(row 1, col 1\) of 5x5") as info:
                run_calibration(station, NominalGeometry(), lambda line: None,
                                cross_finder=finder)
            where = {n: station.axes[n].position for n in ("x", "y", "z", "theta")}
            status = sim.control({"cmd": "status"})
        finally:
            station.close()
    assert "nothing moved" in str(info.value)
    assert calls == 10
    axes = status["axes"]
    # the sim's axes stand where the routine stopped, z up
    for name in ("x", "y", "z"):
        reported = axes[name]["position"] if isinstance(axes[name], dict) else axes[name]
        assert reported == pytest.approx(where[name], abs=1e-3)
    assert where["z"] >= -1.0


def _realistic_rotation_errors(tmp_path: Path, still_um: float) -> tuple[float, float]:
    """Top and bottom camera rotation errors (deg) of a calibration on the realistic sim at
    time scale 2 (its frame rings 40 / 35 Hz at zeta 0.05 inside the drives' 1 um window)."""
    from tests.integration.job_support import calibrate

    with SimProcess("--profile", "realistic", "--seed", "4", "--time-scale", "2",
                    truth=True, start_timeout=60.0) as sim:
        cal = calibrate(sim.ready, tmp_path, CalibrationPlan(still_um=still_um,
                                                             vibration_axes=()))
        truth = sim.truth()["imperfections"]
    return (cal.top.rotation_deg - truth["top_camera"]["rotation_deg"],
            cal.bottom.rotation_deg - truth["bottom_camera"]["rotation_deg"])


def test_the_grids_wait_for_the_ringing_frame_so_the_camera_rotations_hold(
        tmp_path: Path) -> None:
    # every grid point is grabbed once x and y have stayed within 0.1 um for 40 ms; exposed at
    # the drives' in-position instead, the ringing turned into 0.008-0.026 deg of rotation
    # (which the two cameras add at place: the first die of a job landed up to 0.047 deg off)
    top, bottom = _realistic_rotation_errors(tmp_path, CalibrationPlan().still_um)
    print(f"rotation errors: top {top:+.4f} deg, bottom {bottom:+.4f} deg")
    # (without the wait, at this time scale: 0.0068 / 0.0032 and 0.0098 / 0.0157 deg)
    assert abs(top) <= 0.004 and abs(bottom) <= 0.004, (top, bottom)


def test_calibration_on_a_realistic_warming_machine_holds_the_targets(tmp_path: Path) -> None:
    """Realistic seed 33 (the largest lens distortion of the seeds tried, k1 -0.0014), warming
    up while it is calibrated, with 3 um of backlash in x and y. Before the one-sided approach,
    the drift references and the straightened frames, its image corners came out 5.8 um off
    (1.24 um with the approach alone, 0.62 um without the references); now 0.07-0.14 um."""
    out = tmp_path / "calibration.json"
    ready = tmp_path / "ready.json"
    with SimProcess("--seed", "33", "--profile", "realistic", "--time-scale", "10",
                    truth=True, start_timeout=60.0) as sim:
        ready.write_text(json.dumps(sim.ready) + "\n")
        code = main(["--config", str(default_station_path()), "--ready", str(ready),
                     "--out", str(out)])
        t_end = float(sim.control({"cmd": "time"})["t"])
        truth = sim.truth()
    assert code == 0
    cal = load_calibration(out, "sim-1", max_age_s=3600.0)
    errors = calibration_errors(cal, truth, t_end, time_scale=10.0)
    print("realistic seed 33: " + json.dumps({k: round(v, 4) for k, v in errors.items()}))
    assert errors["top_fov_max_um"] <= 0.4, errors
    assert errors["bottom_fov_max_um"] <= 0.6, errors
    # the camera offset, less the reticle's distance from the warming camera's axis (which
    # no step can see), and the fiducial, which is fixed with it
    assert errors["camera_offset_own_um"] <= 0.5, errors
    assert errors["fiducial_um"] <= errors["reticle_off_axis_um"] + 0.5, errors
    for key in ("top_scale_x_pct", "top_scale_y_pct", "top_rotation_deg", "bottom_scale_x_pct",
                "bottom_scale_y_pct", "bottom_rotation_deg", "theta_centre_um"):
        assert key not in misses(errors), errors


def test_warm_up_reads_the_io_boards_temperature_and_a_warming_machine_aborts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`chipcell calibrate --warm-up` on a realistic machine just powered up (0.3 K/min):
    a rate it cannot reach within the timeout aborts with exit 4 and writes nothing; the same
    wait with a rate the machine meets ends after one window, having seen it warm."""
    out = tmp_path / "calibration.json"
    ready = tmp_path / "ready.json"
    with SimProcess("--seed", "1", "--profile", "realistic", "--time-scale", "20",
                    start_timeout=60.0) as sim:
        ready.write_text(json.dumps(sim.ready) + "\n")
        code = main(["--config", str(default_station_path()), "--ready", str(ready),
                     "--out", str(out), "--no-home", "--warm-up", "0.001",
                     "--warm-up-window-s", "30", "--warm-up-timeout-min", "1"])
        err = capsys.readouterr().err
        assert code == 4, err
        assert "still warming after 1.0 min" in err and "K/min" in err
        assert not out.exists()
        station = Station.connect(sim_drivers(sim.ready))
        try:
            lines: list[str] = []
            rate = wait_until_warm(station.io.temperature_c,
                                   WarmUpPlan(rate_k_per_min=1.0, window_s=60.0), lines.append,
                                   time_scale=20.0)
        finally:
            station.close()
    assert 0.05 < rate <= 1.0, lines  # the realistic warm-up: 6 K with tau 20 min
    assert len(lines) == 1
