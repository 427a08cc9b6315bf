"""Calibration errors against the simulator's ground truth (the truth file's "imperfections").

Run: ``python -m benchmarks.calibration_truth --seeds 1 2 3 [--profile realistic]`` (starts
chipcell-sim per seed, on its default profile unless ``--profile`` names one).

Everything the calibration holds is in the axis frame; the truth is in the machine frame. The
two differ by the gantry skew ``G = [[1, tan(skew)], [0, 1]]`` (machine = G @ axis), which this
comparison applies with the true skew so that only the calibration's own errors remain.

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


def camera_model(d: dict[str, Any]) -> CameraModel:
    """The sim's true camera model from its truth-file dict."""
    return CameraModel(int(d["width"]), int(d["height"]), float(d["pixel_size_x"]),
                       float(d["pixel_size_y"]), float(d["rotation_deg"]), float(d["k1"]),
                       bool(d["mirror"]))


def _pixels(width: int, height: int, n: int = 41) -> np.ndarray:
    u = np.linspace(0.0, width - 1.0, n)
    v = np.linspace(0.0, height - 1.0, n)
    return np.array([[a, b] for a in u for b in v])


def calibration_errors(cal: StationCalibration, truth: dict[str, Any]) -> dict[str, float]:
    """Errors of ``cal`` against a truth file's content (dict with "imperfections", "marks")."""
    imp = truth["imperfections"]
    skew = float(imp["gantry"]["skew_deg"])
    g = np.array([[1.0, math.tan(math.radians(skew))], [0.0, 1.0]])
    top_true, bottom_true = camera_model(imp["top_camera"]), camera_model(imp["bottom_camera"])
    out: dict[str, float] = {}

    uv = _pixels(top_true.width, top_true.height)
    mine = (cal.top.apply(uv) - cal.top.offset) @ g.T
    out["top_fov_max_um"] = float(np.max(np.linalg.norm(mine - top_true.to_machine(uv),
                                                        axis=1)) * 1e3)
    out["top_scale_x_pct"] = (cal.top.scale_x / top_true.pixel_size_x - 1.0) * 100.0
    out["top_scale_y_pct"] = (abs(cal.top.scale_y) / top_true.pixel_size_y - 1.0) * 100.0
    out["top_rotation_deg"] = cal.top.rotation_deg - top_true.rotation_deg
    true_offset = np.array([imp["camera_offset"]["x"], imp["camera_offset"]["y"]])
    out["camera_offset_um"] = float(np.linalg.norm(g @ cal.top.offset - true_offset) * 1e3)

    radius, phase = float(imp["runout"]["radius"]), math.radians(imp["runout"]["phase_deg"])
    true_runout = radius * np.array([math.cos(phase), math.sin(phase)])
    out["theta_centre_um"] = float(np.linalg.norm(g @ np.array(cal.runout) - true_runout) * 1e3)

    uvb = _pixels(bottom_true.width, bottom_true.height)
    position = np.array(truth["marks"]["reticle"], dtype=np.float64)  # bottom camera axis
    mine_b = cal.bottom.apply(uvb) @ g.T
    true_b = position + bottom_true.to_machine(uvb)
    out["bottom_fov_max_um"] = float(np.max(np.linalg.norm(mine_b - true_b, axis=1)) * 1e3)
    out["bottom_scale_x_pct"] = (cal.bottom.scale_x / bottom_true.pixel_size_x - 1.0) * 100.0
    out["bottom_scale_y_pct"] = (abs(cal.bottom.scale_y) / bottom_true.pixel_size_y - 1.0) * 100
    # the bottom image is mirrored: its image x axis angle is the camera rotation
    out["bottom_rotation_deg"] = cal.bottom.rotation_deg - bottom_true.rotation_deg
    fid = np.array(truth["marks"]["fiducial"], dtype=np.float64)
    out["fiducial_um"] = float(np.linalg.norm(g @ np.array(cal.fiducial) - fid) * 1e3)
    if cal.gantry_skew_deg is not None:
        out["skew_deg"] = cal.gantry_skew_deg - skew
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
             profile: str | None = None) -> dict[str, Any]:
    """Start ``chipcell-sim --seed N [--profile P]``, run ``chipcell calibrate`` on it, compare
    with truth."""
    from controller.calibration import main as calibrate
    from controller.calibration_model import load_calibration
    from controller.config import default_station_path
    from tests.support.simproc import SimProcess

    out = workdir / f"calibration-seed{seed}.json"
    ready = workdir / f"ready-seed{seed}.json"
    extra = ("--profile", profile) if profile else ()
    with SimProcess("--seed", str(seed), "--time-scale", str(time_scale), *extra,
                    truth=True) as sim:
        ready.write_text(json.dumps(sim.ready) + "\n")
        started = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            code = calibrate(["--config", str(default_station_path()), "--ready", str(ready),
                              "--out", str(out)])
        wall = time.perf_counter() - started
        truth = sim.truth()
    if code != 0:
        raise RuntimeError(f"seed {seed}: chipcell calibrate exited with {code}")
    cal = load_calibration(out, "sim-1", None)
    errors = calibration_errors(cal, truth)
    return {"seed": seed, "wall_s": wall, "errors": errors, "misses": misses(errors),
            "residuals_um": cal.residuals}


def main(argv: list[str] | None = None) -> int:
    """``python -m benchmarks.calibration_truth [--seeds 1 2 3] [--profile P] [--out FILE]``:
    JSON table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--profile", help="the simulator's error profile (ideal, realistic, "
                        "harsh; default: the simulator's own)")
    parser.add_argument("--out", help="write the JSON here too")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="calib-bench-") as tmp:
        rows = [run_seed(seed, Path(tmp), profile=args.profile) for seed in args.seeds]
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
