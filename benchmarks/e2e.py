"""End-to-end benchmark: calibrate, run a demo-like job on chipcell-sim, judge it by the truth.

Run::

    python -m benchmarks.e2e --out bench-out   # seeds 1 2, 99 dies each, calibrated + nominal

For each run (``calibrated``: ``chipcell calibrate``'s routine then the job; ``nominal``: the
same job with design values instead of a calibration) it starts a fresh simulator (same seed,
so the same machine), runs the job through :func:`controller.job.run.run_job`, and reports:

- from the sim's truth file: the placement error of every placed die (die centre - cross
  centre, um; die angle - cross angle, deg) with mean, sigma, 3 sigma and Cpk against
  +-15 um and +-0.5 deg;
- from the journal: the controller's own post-place measurement of the same units, and its
  difference from the truth per unit;
- UPH (machine time), the cycle-time breakdown per step (machine s), the motion-limited cycle
  time (controller/motion.py's ledger: the trapezoid move times the profiles allow plus the
  pick/place dwell, plus one exposure per frame) and the ratio actual / motion-limited.

Output: ``<out>/e2e.json`` and PNG plots (``error_scatter.png``, ``error_hist.png``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

SPEC_UM = 15.0
SPEC_DEG = 0.5
#: one substrate strip big enough for the whole job (the sim allows rows * cols <= 99): the
#: benchmark measures placement, not strip indexing
STRIP_ROWS, STRIP_COLS, STRIP_PITCH = 9, 11, 3.5
EXPOSURE_S = 0.002  # sim default exposure (machine s)
FRAMES_PER_UNIT = {"locate_die": 1, "measure_on_nozzle": 1, "locate_site": 1, "verify": 1}


def stats(values: list[float], spec: float) -> dict[str, float | int | None]:
    """mean, sigma, 3 sigma, max |.|, Cpk against +-spec (None without data)."""
    if not values:
        return {"n": 0, "mean": None, "sigma": None, "three_sigma": None, "max_abs": None,
                "cpk": None}
    arr = np.asarray(values, dtype=np.float64)
    mean = float(arr.mean())
    sigma = float(arr.std(ddof=1)) if len(arr) > 1 else 0.0
    cpk = (spec - abs(mean)) / (3.0 * sigma) if sigma > 0 else math.inf
    return {"n": len(arr), "mean": mean, "sigma": sigma, "three_sigma": 3.0 * sigma,
            "max_abs": float(np.abs(arr).max()), "cpk": cpk}


def wrap180(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def truth_errors(truth: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Placement error per placed die id: dx_um, dy_um, dtheta_deg (die - cross, machine)."""
    sites = {s["id"]: s for s in truth["sites"]}
    out: dict[str, dict[str, Any]] = {}
    for die in truth["dies"]:
        if die["state"] != "placed" or die.get("site") not in sites:
            continue
        site = sites[die["site"]]
        out[die["id"]] = {"site": site["id"], "dx_um": (die["x"] - site["x"]) * 1e3,
                          "dy_um": (die["y"] - site["y"]) * 1e3,
                          "dtheta_deg": wrap180(die["angle"] - site["angle"])}
    return out


def sim_config_text(rows: int, cols: int) -> str:
    """Sim TOML: a wafer big enough for the job and one large strip (else: defaults)."""
    return (f"[world.wafer]\nrows = {rows}\ncols = {cols}\n\n[world.substrate]\n"
            f"rows = {STRIP_ROWS}\ncols = {STRIP_COLS}\npitch = {STRIP_PITCH}\n")


def job_for(units: int, rows: int, cols: int, job_id: str) -> Any:
    """The packaged demo job, scaled to ``units`` dies on a rows x cols wafer."""
    from controller.job.recipe import default_job_path, parse_job

    data = tomllib.loads(default_job_path().read_text(encoding="utf-8"))
    data["job"].update(id=job_id, die_count=units)
    data["wafer"].update(rows=rows, cols=cols, reference_dies=[
        [0, 0], [0, cols - 1], [rows - 1, 0], [rows - 1, cols - 1]])
    data["substrate"].update(rows=STRIP_ROWS, cols=STRIP_COLS, pitch_mm=STRIP_PITCH, strips=1)
    return parse_job(data, default_job_path().parent)


def run_once(label: str, nominal: bool, units: int, seed: int, time_scale: float,
             out: Path) -> dict[str, Any]:
    """One sim, (calibration), one job; the per-unit data and the report."""
    from controller.calibration import run_calibration
    from controller.calibration_model import save_calibration
    from controller.config import load_default_station_config
    from controller.demo.ready import sim_drivers
    from controller.job.run import run_job
    from controller.report import build_report
    from drivers.station import Station
    from tests.support.simproc import SimProcess

    run_dir = out / label
    run_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("journal.sqlite", "journal.sqlite-wal", "journal.sqlite-shm"):
        (run_dir / stale).unlink(missing_ok=True)
    side = math.ceil(math.sqrt(units / 0.85)) + 1
    sim_toml = run_dir / "sim.toml"
    sim_toml.write_text(sim_config_text(side, side))
    notes: list[str] = []
    with SimProcess("--config", str(sim_toml), "--seed", str(seed), "--time-scale",
                    str(time_scale), truth=True, start_timeout=60.0) as sim:
        cfg = load_default_station_config(run_dir)
        drivers = sim_drivers(sim.ready)
        cfg = dataclasses.replace(cfg, drivers=drivers)
        calibration_s = None
        if not nominal:
            started = time.perf_counter()
            station = Station.connect(drivers)
            try:
                station.enable_all()
                station.home_all()
                cal = run_calibration(station, cfg.geometry, notes.append,
                                      station_id=cfg.station_id)
            finally:
                station.close()
            save_calibration(cal, cfg.calibration.path)
            calibration_s = time.perf_counter() - started
        job = job_for(units, side, side, f"e2e-{label}")
        result = run_job(cfg, job, nominal=nominal, time_scale=time_scale, say=notes.append)
        truth = sim.truth()
    (run_dir / "truth.json").write_text(json.dumps(truth))
    report = build_report(result.units, result.faults, elapsed_s=result.elapsed_s,
                          time_scale=time_scale, meta=result.meta)
    errors = truth_errors(truth)
    journal = {u["die_id"]: u for u in result.units if u.get("result") == "placed"}
    per_unit: list[dict[str, Any]] = []
    for die_id, e in errors.items():
        u = journal.get(die_id, {})
        per_unit.append({"die_id": die_id, **e,
                         "journal_dx_um": u.get("post_dx_um"), "journal_dy_um": u.get("post_dy_um"),
                         "journal_dtheta_deg": u.get("post_dtheta_deg")})
    with_journal = [p for p in per_unit if p["journal_dx_um"] is not None]
    journal_vs_truth = {
        "n": len(with_journal),
        "x_um": stats([p["journal_dx_um"] - p["dx_um"] for p in with_journal], SPEC_UM),
        "y_um": stats([p["journal_dy_um"] - p["dy_um"] for p in with_journal], SPEC_UM),
        "theta_deg": stats([p["journal_dtheta_deg"] - p["dtheta_deg"] for p in with_journal
                            if p["journal_dtheta_deg"] is not None], SPEC_DEG),
    }
    return {"label": label, "nominal": nominal, "status": result.status,
            "message": result.message, "calibration_wall_s": calibration_s,
            "placed": len(per_unit), "accuracy_vs_truth": accuracy(per_unit),
            "journal_minus_truth": journal_vs_truth, "throughput": throughput(report, result),
            "report": {k: report[k] for k in ("counts", "time", "steps", "faults")},
            "units": per_unit, "log_tail": notes[-20:]}


def throughput(report: dict[str, Any], result: Any) -> dict[str, Any]:
    """UPH, cycle time, motion-limited time (ledger + exposures) and their ratio."""
    placed = [u for u in result.units if u.get("result") == "placed"]
    ts = report["time"]["time_scale"]
    actual = [sum(float(s) for s in dict(u.get("step_times") or {}).values()) * ts
              for u in placed]
    limited = []
    for u in placed:
        motion = dict(u.get("motion_times") or {})
        motion.pop("wafer_mapping", None)  # once per job, not part of a unit's cycle
        frames = sum(n for step, n in FRAMES_PER_UNIT.items()
                     if step in dict(u.get("step_times") or {}))
        limited.append(sum(float(v) for v in motion.values()) + frames * EXPOSURE_S)
    a50 = float(np.median(actual)) if actual else None
    m50 = float(np.median(limited)) if limited else None
    return {"uph_machine": report["time"]["uph_machine"],
            "elapsed_machine_s": report["time"]["elapsed_machine_s"],
            "cycle_p50_machine_s": a50, "motion_limited_p50_s": m50,
            "actual_over_motion_limited": (a50 / m50) if a50 and m50 else None,
            "steps_p50_machine_s": {k: v["p50_machine_s"] for k, v in report["steps"].items()}}


def plot(runs: list[dict[str, Any]], out: Path) -> list[Path]:
    """Error scatter (x vs y) and per-axis histograms, calibrated vs nominal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    for run in runs:
        dx = [p["dx_um"] for p in run["units"]]
        dy = [p["dy_um"] for p in run["units"]]
        ax.scatter(dx, dy, s=10, label=f"{run['label']} (n={len(dx)})", alpha=0.7)
    ax.add_patch(plt.Rectangle((-SPEC_UM, -SPEC_UM), 2 * SPEC_UM, 2 * SPEC_UM, fill=False,
                               ls="--", color="grey", label="+-15 um"))
    ax.set_xlabel("x error (um)")
    ax.set_ylabel("y error (um)")
    ax.set_title("placement error vs truth")
    ax.axhline(0, color="k", lw=0.5)
    ax.axvline(0, color="k", lw=0.5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    paths.append(out / "error_scatter.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, key, unit in zip(axes, ("dx_um", "dy_um", "dtheta_deg"), ("um", "um", "deg"),
                             strict=True):
        values = [p[key] for run in runs for p in run["units"]]
        edges = np.linspace(min(values), max(values), 41) if values else 10
        for run in runs:
            ax.hist([p[key] for p in run["units"]], bins=edges, alpha=0.6,
                    label=run["label"])
        ax.set_xlabel(f"{key.split('_')[0][1:]} error ({unit})")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("units")
    fig.suptitle("placement error histograms (truth)")
    paths.append(out / "error_hist.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    return paths


def accuracy(units: list[dict[str, Any]]) -> dict[str, Any]:
    """Truth-based placement statistics of a list of per-unit rows."""
    return {"x_um": stats([p["dx_um"] for p in units], SPEC_UM),
            "y_um": stats([p["dy_um"] for p in units], SPEC_UM),
            "theta_deg": stats([p["dtheta_deg"] for p in units], SPEC_DEG)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="chipcell end-to-end benchmark")
    parser.add_argument("--units", type=int, default=STRIP_ROWS * STRIP_COLS,
                        help=f"dies per job (<= {STRIP_ROWS * STRIP_COLS}, one strip)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2],
                        help="one machine (sim seed) per job; units add up over seeds")
    parser.add_argument("--time-scale", type=float, default=1.0,
                        help="sim time scale; the overhead ratio means something only at 1")
    parser.add_argument("--out", default="bench-e2e")
    parser.add_argument("--no-nominal", action="store_true", help="skip the nominal runs")
    args = parser.parse_args(argv)
    if not 1 <= args.units <= STRIP_ROWS * STRIP_COLS:
        parser.error(f"--units must be 1..{STRIP_ROWS * STRIP_COLS}")
    # SIGTERM ends the run through the context managers (the sims are stopped)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plan = [("calibrated", False)] + ([] if args.no_nominal else [("nominal", True)])
    runs: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    for seed in args.seeds:
        for label, nominal in plan:
            print(f"e2e: {label} run, {args.units} units, seed {seed}", file=sys.stderr)
            try:
                run = run_once(f"{label}-seed{seed}", nominal, args.units, seed,
                               args.time_scale, out)
            except Exception as exc:  # one failed run must not lose the others
                print(f"e2e: {label} seed {seed} failed: {exc!r}", file=sys.stderr)
                failed.append({"kind": label, "seed": seed, "error": repr(exc)})
                continue
            run.update(kind=label, seed=seed)
            runs.append(run)
    combined: list[dict[str, Any]] = []
    for label, _ in plan:
        mine = [r for r in runs if r["kind"] == label]
        if not mine:
            continue
        units = [u for r in mine for u in r["units"]]
        combined.append({"label": label, "units": units, "placed": len(units),
                         "accuracy_vs_truth": accuracy(units),
                         "uph_machine_mean": float(np.mean([r["throughput"]["uph_machine"]
                                                            for r in mine])),
                         "ratio_mean": float(np.mean([r["throughput"]
                                                      ["actual_over_motion_limited"]
                                                      for r in mine]))})
    plots = plot(combined, out)
    summary = {"units_per_job": args.units, "seeds": args.seeds, "time_scale": args.time_scale,
               "spec": {"xy_um": SPEC_UM, "theta_deg": SPEC_DEG},
               "combined": [{k: v for k, v in c.items() if k != "units"} for c in combined],
               "runs": runs, "failed_runs": failed, "plots": [str(p) for p in plots]}
    (out / "e2e.json").write_text(json.dumps(summary, indent=1, default=str))
    for run in runs:
        acc, tp = run["accuracy_vs_truth"], run["throughput"]
        print(f"{run['label']}: {run['status']}, placed {run['placed']}; 3sigma x "
              f"{_f(acc['x_um']['three_sigma'])} um, y {_f(acc['y_um']['three_sigma'])} um, "
              f"theta {_f(acc['theta_deg']['three_sigma'], '.4f')} deg; mean x "
              f"{_f(acc['x_um']['mean'])} y {_f(acc['y_um']['mean'])} um theta "
              f"{_f(acc['theta_deg']['mean'], '.4f')} deg; UPH {_f(tp['uph_machine'], '.0f')}; "
              f"cycle {_f(tp['cycle_p50_machine_s'])} s vs motion-limited "
              f"{_f(tp['motion_limited_p50_s'])} s (ratio "
              f"{_f(tp['actual_over_motion_limited'])})")
    for c in combined:
        acc = c["accuracy_vs_truth"]
        print(f"ALL {c['label']}: n={c['placed']}; x mean {_f(acc['x_um']['mean'])} 3s "
              f"{_f(acc['x_um']['three_sigma'])} Cpk {_f(acc['x_um']['cpk'])}; y mean "
              f"{_f(acc['y_um']['mean'])} 3s {_f(acc['y_um']['three_sigma'])} Cpk "
              f"{_f(acc['y_um']['cpk'])}; theta mean {_f(acc['theta_deg']['mean'], '.4f')} 3s "
              f"{_f(acc['theta_deg']['three_sigma'], '.4f')} Cpk {_f(acc['theta_deg']['cpk'])}; "
              f"UPH {_f(c['uph_machine_mean'], '.0f')}; ratio {_f(c['ratio_mean'])}")
    print(f"written: {out / 'e2e.json'}, {', '.join(str(p) for p in plots)}")
    return 1 if failed else 0


def _f(value: Any, spec: str = ".2f") -> str:
    return "n/a" if value is None else format(float(value), spec)


if __name__ == "__main__":
    raise SystemExit(main())
