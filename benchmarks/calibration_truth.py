"""Calibration errors against the simulator's ground truth (the truth file's "imperfections").

Run: ``python -m benchmarks.calibration_truth --seeds 1 2 3 [--profile realistic]
[--sim-config FILE]`` (starts chipcell-sim per seed, on its default profile unless
``--profile`` names one, with ``FILE`` laid over it).

Everything the calibration holds is in the frame of the axis readings; the truth is in the
machine frame. A reading ``r`` puts the nozzle axis at ``G @ (s * (r - h))``, which this
comparison applies with the truth's values so that only the calibration's own errors remain:

- ``G = [[1, tan(skew)], [0, 1]]``, the gantry skew;
- ``s``, the axes' thermal scale at the end of the run (1 unless the thermal model is on);
- ``h``, half the x and y backlash play: the routine approaches every position from below
  (``CalibrationPlan.approach_mm``), so the load lags the readings by ``h`` throughout, as it
  does in the controller's one-sided approach (0 when the plan approaches straight).

The thermal drift (camera offset, up-looking camera, axis scale) is taken from the truth
file's thermal model at the machine time of the step that measured each quantity (the top
grid, the bottom grid, the reticle and fiducial), from the calibration's ``step_end_s`` and the
sim's time when the routine returned. ``drift_during_um`` reports how far the top camera had
drifted from the simulator's start when the camera offset was measured, and
``reticle_off_axis_um`` how far the up-looking camera's axis had moved from the reticle
(which the simulator keeps where the axis was at power-up) by the bottom grid: the routine
takes the reticle to sit on the axis, so that much of the camera offset's error no step of it
can see (``camera_offset_own_um`` is the error less that part). On the simulator that part
grows as the machine warms: with ``--warm-up`` it is the whole warm-up drift.

Errors reported (um, %, deg):

- ``top_scale_x_pct`` / ``top_scale_y_pct``: relative pixel-size error along image x / y;
- ``top_rotation_deg``: camera rotation error;
- ``top_fov_max_um``: largest error over a 41 x 41 grid covering the whole image (corners
  included) of the mapping pixel -> machine offset from the camera axis (offset error excluded);
- ``camera_offset_um``: nozzle -> top camera offset error (vector length);
- ``theta_centre_um``: error of the tip's offset from the theta axis (run-out vector);
- ``bottom_*``: the same for the bottom camera (``bottom_fov_max_um`` is absolute: it includes
  the camera's position);
- ``fiducial_um``, ``skew_deg``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from controller.calibration_model import StationCalibration
from sim.optics import CameraModel
from sim.physics.thermal import Thermal, ThermalConfig


def camera_model(d: dict[str, Any]) -> CameraModel:
    """The sim's true camera model from its truth-file dict."""
    return CameraModel(int(d["width"]), int(d["height"]), float(d["pixel_size_x"]),
                       float(d["pixel_size_y"]), float(d["rotation_deg"]), float(d["k1"]),
                       bool(d["mirror"]))


def _pixels(width: int, height: int, n: int = 41) -> np.ndarray:
    u = np.linspace(0.0, width - 1.0, n)
    v = np.linspace(0.0, height - 1.0, n)
    return np.array([[a, b] for a in u for b in v])


class TrueDrift:
    """The thermal model's drifts at machine time ``t`` s (zero with it off or no ``t``)."""

    def __init__(self, imp: dict[str, Any], t: float | None) -> None:
        self.camera_offset = np.zeros(2)
        self.bottom_camera = np.zeros(2)
        self.axis_scale = np.ones(2)
        thermal = dict(imp.get("thermal") or {})
        if not thermal.get("enabled") or t is None:
            return
        fields = {k: v for k, v in thermal.items() if k in ThermalConfig.model_fields}
        fields["ambient_phase_deg"] = thermal["phase_deg"]
        model = Thermal(ThermalConfig(**fields), np.random.default_rng(0), float(thermal["t0"]))
        self.camera_offset = np.array(model.camera_offset(t))
        self.bottom_camera = np.array(model.bottom_camera(t))
        self.axis_scale = np.array(model.axis_scale(t))


class ReadingFrame:
    """Machine positions of the calibration's reading-frame values (module doc)."""

    def __init__(self, truth: dict[str, Any], drift: TrueDrift,
                 approached_from_below: bool) -> None:
        imp = truth["imperfections"]
        skew = float(imp["gantry"]["skew_deg"])
        self.g = np.array([[1.0, math.tan(math.radians(skew))], [0.0, 1.0]])
        self.scale = drift.axis_scale
        play = [float(((imp.get("axes") or {}).get(name) or {}).get("backlash", {})
                      .get("play", 0.0)) for name in ("x", "y")]
        self.half = 0.5 * np.array(play) if approached_from_below else np.zeros(2)

    def delta(self, d: Any) -> np.ndarray:
        """Machine offset (..., 2) mm of a reading-frame difference."""
        return (np.asarray(d, dtype=np.float64) * self.scale) @ self.g.T

    def position(self, r: Any) -> np.ndarray:
        """Machine position (..., 2) mm of the nozzle axis at readings ``r``."""
        return self.delta(np.asarray(r, dtype=np.float64) - self.half)


#: the routine's steps (``details["step_end_s"]`` keys) whose time the truth is taken at
MEASURING_STEPS = ("top grid", "bottom grid", "reticle and fiducial")


def step_times(cal: StationCalibration, t_end: float | None,
               time_scale: float) -> dict[str, float | None]:
    """Machine time (s) at which each step of ``cal`` ended, from its ``step_end_s`` (wall s)
    and the sim's time ``t_end`` when the routine returned (all ``t_end`` without them)."""
    ends = (cal.details or {}).get("step_end_s") or {}
    last = ends.get("drift reference")
    if t_end is None or last is None:
        return {name: t_end for name in MEASURING_STEPS}
    return {name: t_end - time_scale * (float(last) - float(ends.get(name, last)))
            for name in MEASURING_STEPS}


def calibration_errors(cal: StationCalibration, truth: dict[str, Any],
                       t_end: float | None = None, time_scale: float = 1.0) -> dict[str, float]:
    """Errors of ``cal`` against a truth file's content (dict with "imperfections", "marks"):
    the thermal drift is taken at the machine time each quantity was measured, from ``t_end``
    (the sim's machine s when the routine returned; None: no drift) and the step times."""
    imp = truth["imperfections"]
    plan = (cal.details or {}).get("plan") or {}
    below = float(plan.get("approach_mm", 0.0)) > 0.0
    times = step_times(cal, t_end, time_scale)
    at_top, at_bottom, at_offset = (TrueDrift(imp, times[name]) for name in MEASURING_STEPS)
    top_frame = ReadingFrame(truth, at_top, below)
    frame = ReadingFrame(truth, at_offset, below)
    top_true, bottom_true = camera_model(imp["top_camera"]), camera_model(imp["bottom_camera"])
    out: dict[str, float] = {}

    uv = _pixels(top_true.width, top_true.height)
    mine = top_frame.delta(cal.top.apply(uv) - cal.top.offset)
    out["top_fov_max_um"] = float(np.max(np.linalg.norm(mine - top_true.to_machine(uv),
                                                        axis=1)) * 1e3)
    out["top_scale_x_pct"] = (cal.top.scale_x / top_true.pixel_size_x - 1.0) * 100.0
    out["top_scale_y_pct"] = (abs(cal.top.scale_y) / top_true.pixel_size_y - 1.0) * 100.0
    out["top_rotation_deg"] = cal.top.rotation_deg - top_true.rotation_deg
    true_offset = (np.array([imp["camera_offset"]["x"], imp["camera_offset"]["y"]])
                   + at_offset.camera_offset)
    out["camera_offset_um"] = float(np.linalg.norm(frame.delta(cal.top.offset) - true_offset)
                                    * 1e3)
    out["drift_during_um"] = float(np.linalg.norm(at_offset.camera_offset) * 1e3)
    # the reticle stays where the up-looking camera's axis was at power-up; the routine takes
    # it to be on the axis, so the axis's drift by the bottom grid is in the camera offset
    out["reticle_off_axis_um"] = float(np.linalg.norm(at_bottom.bottom_camera) * 1e3)
    reachable = true_offset + at_bottom.bottom_camera  # what a perfect routine would measure
    out["camera_offset_own_um"] = float(np.linalg.norm(frame.delta(cal.top.offset) - reachable)
                                        * 1e3)

    radius, phase = float(imp["runout"]["radius"]), math.radians(imp["runout"]["phase_deg"])
    true_runout = radius * np.array([math.cos(phase), math.sin(phase)])
    out["theta_centre_um"] = float(np.linalg.norm(frame.delta(cal.runout) - true_runout) * 1e3)

    uvb = _pixels(bottom_true.width, bottom_true.height)
    position = (np.array(truth["marks"]["reticle"], dtype=np.float64)  # bottom camera axis
                + at_bottom.bottom_camera)
    mine_b = ReadingFrame(truth, at_bottom, below).position(cal.bottom.apply(uvb))
    true_b = position + bottom_true.to_machine(uvb)
    out["bottom_fov_max_um"] = float(np.max(np.linalg.norm(mine_b - true_b, axis=1)) * 1e3)
    out["bottom_scale_x_pct"] = (cal.bottom.scale_x / bottom_true.pixel_size_x - 1.0) * 100.0
    out["bottom_scale_y_pct"] = (abs(cal.bottom.scale_y) / bottom_true.pixel_size_y - 1.0) * 100
    # the bottom image is mirrored: its image x axis angle is the camera rotation
    out["bottom_rotation_deg"] = cal.bottom.rotation_deg - bottom_true.rotation_deg
    fid = np.array(truth["marks"]["fiducial"], dtype=np.float64)
    out["fiducial_um"] = float(np.linalg.norm(frame.position(cal.fiducial) - fid) * 1e3)
    if cal.gantry_skew_deg is not None:
        out["skew_deg"] = cal.gantry_skew_deg - float(imp["gantry"]["skew_deg"])
    return out


#: issue 7 targets: |error| must be at most these
TARGETS: dict[str, float] = {
    "top_scale_x_pct": 0.05, "top_scale_y_pct": 0.05, "top_rotation_deg": 0.01,
    "bottom_scale_x_pct": 0.05, "bottom_scale_y_pct": 0.05, "bottom_rotation_deg": 0.01,
    "camera_offset_um": 2.0, "theta_centre_um": 2.0, "top_fov_max_um": 1.0,
    "bottom_fov_max_um": 1.0,
}


def misses(errors: dict[str, float]) -> dict[str, float]:
    """The errors that miss their target (empty when all are met)."""
    return {k: v for k, v in errors.items() if k in TARGETS and abs(v) > TARGETS[k]}


def run_seed(seed: int, workdir: Path, time_scale: float = 10.0,
             profile: str | None = None, sim_config: str | None = None,
             warm_up: float | None = None) -> dict[str, Any]:
    """Start ``chipcell-sim --seed N [--profile P] [--config FILE]``, run ``chipcell
    calibrate [--warm-up K_PER_MIN]`` on it, compare with truth."""
    from controller.calibration import main as calibrate
    from controller.calibration_model import load_calibration
    from controller.config import default_station_path
    from tests.support.simproc import SimProcess

    out = workdir / f"calibration-seed{seed}.json"
    ready = workdir / f"ready-seed{seed}.json"
    extra = (("--profile", profile) if profile else ()) + (
        ("--config", sim_config) if sim_config else ())
    with SimProcess("--seed", str(seed), "--time-scale", str(time_scale), *extra,
                    truth=True) as sim:
        ready.write_text(json.dumps(sim.ready) + "\n")
        started = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            code = calibrate(["--config", str(default_station_path()), "--ready", str(ready),
                              "--out", str(out),
                              *(("--warm-up", str(warm_up)) if warm_up is not None else ())])
        wall = time.perf_counter() - started
        t_end = float(sim.control({"cmd": "time"})["t"])
        truth = sim.truth()
    if code != 0:
        raise RuntimeError(f"seed {seed}: chipcell calibrate exited with {code}")
    cal = load_calibration(out, "sim-1", None)
    errors = calibration_errors(cal, truth, t_end, time_scale)
    return {"seed": seed, "wall_s": wall, "errors": errors, "misses": misses(errors),
            "residuals_um": cal.residuals}


def main(argv: list[str] | None = None) -> int:
    """``python -m benchmarks.calibration_truth [--seeds 1 2 3] [--profile P] [--out FILE]``:
    JSON table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--profile", help="the simulator's error profile (ideal, realistic, "
                        "harsh; default: the simulator's own)")
    parser.add_argument("--sim-config", help="a chipcell-sim TOML laid over the profile (to "
                        "switch one error model off, e.g. [world.thermal] enabled = false)")
    parser.add_argument("--warm-up", type=float, metavar="K_PER_MIN",
                        help="calibrate once the machine is warm: chipcell calibrate's "
                             "--warm-up (the wait is in the sim's machine time)")
    parser.add_argument("--out", help="write the JSON here too")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="calib-bench-") as tmp:
        rows = [run_seed(seed, Path(tmp), profile=args.profile, sim_config=args.sim_config,
                         warm_up=args.warm_up)
                for seed in args.seeds]
    worst = {k: max(abs(r["errors"][k]) for r in rows) for k in rows[0]["errors"]}
    result = {"targets": TARGETS, "per_seed": rows, "worst": worst,
              "all_met": all(not r["misses"] for r in rows)}
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0 if result["all_met"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
