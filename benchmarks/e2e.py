"""End-to-end benchmark: calibrate, run a multi-wafer job on chipcell-sim, judge it by the truth.

Run::

    python -m benchmarks.e2e --out bench-out                  # quick: realistic, 40 units, 2 wafers
    python -m benchmarks.e2e --ablation --out bench-abl        # + each compensation off in turn
    python -m benchmarks.e2e --profiles ideal realistic harsh  # one row per simulator profile
    python -m benchmarks.e2e --long --ablation --profiles ideal realistic harsh
                                                               # the README run: 500 units,
                                                               # 4 wafers, >= 2 h machine time

Each row starts a fresh simulator (``chipcell-sim --profile P``, same seed: the same machine),
calibrates it (``chipcell calibrate``'s routine), runs the job through
:func:`controller.job.run.run_job` across the magazine's wafers, and reports:

- from the sim's truth file: the placement error of every placed die (die centre - cross
  centre, um; die angle - cross angle, deg) with mean, sigma, |mean| + 3 sigma and Cpk
  against +-15 um and +-0.5 deg (targets: |mean| + 3 sigma <= 5 um and <= 0.05 deg);
- from the journal: the controller's own post-place measurement of the same units, and its
  difference from the truth per unit;
- UPH (machine time), the cycle-time breakdown per step (machine s), the motion-limited cycle
  time (controller/cycle/motion.py's ledger: the trapezoid move times the configured drives'
  profiles allow, plus one exposure per frame), the measured settle time (the in-position
  waits beyond the profiles) and the ratio actual / motion-limited;
- with ``--ablation``: the same realistic run with each compensation switched off in turn
  (backlash, drift, local alignment, feedback) and with camera settle confirmation switched
  on (the drives' in-position wait itself cannot be switched off: it is the drivers' wait).

``--nominal`` adds a run with design values instead of a calibration. Output:
``<out>/e2e.json`` and PNG plots (``error_scatter.png``, ``error_hist.png``).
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


def sim_config_text(rows: int, cols: int, wafers: int) -> str:
    """Sim TOML laid over the profile: wafers big enough for the job, a magazine of
    ``wafers``, large strips (else: the profile's values)."""
    return (f"[world.wafer]\nrows = {rows}\ncols = {cols}\n\n[world.substrate]\n"
            f"rows = {STRIP_ROWS}\ncols = {STRIP_COLS}\npitch = {STRIP_PITCH}\n\n"
            f"[world.magazine]\nwafers = {wafers}\n")


def job_for(units: int, rows: int, cols: int, wafers: int, job_id: str) -> Any:
    """The packaged demo job, scaled to ``units`` dies on a magazine of rows x cols wafers."""
    from controller.job.recipe import default_job_path, parse_job

    data = tomllib.loads(default_job_path().read_text(encoding="utf-8"))
    data["job"].update(id=job_id, die_count=units)
    data["wafer"].update(rows=rows, cols=cols, magazine=wafers, reference_dies=[
        [0, 0], [0, cols - 1], [rows - 1, 0], [rows - 1, cols - 1]])
    data["substrate"].update(rows=STRIP_ROWS, cols=STRIP_COLS, pitch_mm=STRIP_PITCH,
                             strips=max(1, math.ceil(units / (STRIP_ROWS * STRIP_COLS))))
    return parse_job(data, default_job_path().parent)


#: ablation rows: [compensation] keys changed from the defaults
ABLATIONS: dict[str, dict[str, Any]] = {
    "all on": {},
    "backlash off": {"backlash": {"x": "off", "y": "off", "theta": "off"}},
    "drift off": {"drift_every_units": 0, "drift_every_s": 0.0, "drift_temperature_k": 0.0},
    "local alignment off": {"local_alignment": False},
    "feedback off": {"feedback": False},
    "settle confirmation on": {"settle_confirm": True},
}


def run_once(label: str, nominal: bool, units: int, seed: int, time_scale: float,
             out: Path, profile: str = "realistic", wafers: int = 2,
             compensation: dict[str, Any] | None = None) -> dict[str, Any]:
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
    # each wafer holds about its share of the job (85 % good dies), so the job uses them all
    side = max(3, math.ceil(math.sqrt(units / wafers / 0.85)))
    sim_toml = run_dir / "sim.toml"
    sim_toml.write_text(sim_config_text(side, side, wafers))
    notes: list[str] = []
    with SimProcess("--config", str(sim_toml), "--profile", profile, "--seed", str(seed),
                    "--time-scale", str(time_scale), truth=True, start_timeout=60.0) as sim:
        cfg = load_default_station_config(run_dir)
        drivers = sim_drivers(sim.ready)
        cfg = dataclasses.replace(cfg, drivers=drivers, compensation=cfg.compensation.model_copy(
            update=dict(compensation or {})))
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
        job = job_for(units, side, side, wafers, f"e2e-{label}")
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
    wafers_used = sorted({str(u.get("wafer_id")) for u in result.units
                          if u.get("result") == "placed"})
    return {"label": label, "nominal": nominal, "status": result.status, "profile": profile,
            "compensation": dict(compensation or {}), "wafers_used": wafers_used,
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
        motion = {k: v for k, v in dict(u.get("motion_times") or {}).items()
                  if not str(k).startswith("settle:")}
        motion.pop("wafer_mapping", None)  # once per wafer, not part of a unit's cycle
        motion.pop("drift_check", None)  # every N units, not part of a unit's cycle
        frames = sum(n for step, n in FRAMES_PER_UNIT.items()
                     if step in dict(u.get("step_times") or {}))
        limited.append(sum(float(v) for v in motion.values()) + frames * EXPOSURE_S)
    a50 = float(np.median(actual)) if actual else None
    m50 = float(np.median(limited)) if limited else None
    return {"uph_machine": report["time"]["uph_machine"],
            "settle_p50_machine_s": report["time"].get("settle_p50_s"),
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
        ax.scatter(dx, dy, s=10, label=f"{run.get('row', run['label'])} (n={len(dx)})",
                   alpha=0.7)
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
                    label=run.get("row", run["label"]))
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


def plan_rows(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The runs to make: one per profile (all compensations on), the ablation rows on
    realistic, and the nominal run."""
    rows = [{"label": f"{p}", "profile": p, "nominal": False, "compensation": {}}
            for p in args.profiles]
    if args.ablation:
        rows += [{"label": f"realistic, {name}", "profile": "realistic", "nominal": False,
                  "compensation": change} for name, change in ABLATIONS.items() if change]
    if args.nominal:
        rows.append({"label": "realistic, nominal geometry", "profile": "realistic",
                     "nominal": True, "compensation": {}})
    return rows


def _check(acc: dict[str, Any], key: str) -> float | None:
    a = acc[key]
    return None if a["mean"] is None else abs(a["mean"]) + a["three_sigma"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="chipcell end-to-end benchmark")
    parser.add_argument("--units", type=int, default=None,
                        help="dies per job (default 40; 500 with --long)")
    parser.add_argument("--wafers", type=int, default=None,
                        help="wafers in the magazine (default 2; 4 with --long)")
    parser.add_argument("--long", action="store_true",
                        help="the README run: 500 units over 4 wafers (>= 2 h machine time)")
    parser.add_argument("--profiles", nargs="+", default=["realistic"],
                        choices=("ideal", "realistic", "harsh"), help="one row per profile")
    parser.add_argument("--ablation", action="store_true",
                        help="also the realistic run with each compensation off in turn")
    parser.add_argument("--nominal", action="store_true",
                        help="also a run with design values instead of a calibration")
    parser.add_argument("--seed", type=int, default=1, help="the machine (sim seed)")
    parser.add_argument("--time-scale", type=float, default=10.0,
                        help="sim time scale (default 10; the cycle-time ratio means something "
                        "only at 1, software latency is multiplied by it)")
    parser.add_argument("--out", default="bench-e2e")
    args = parser.parse_args(argv)
    units = args.units or (500 if args.long else 40)
    wafers = args.wafers or (4 if args.long else 2)
    if not 1 <= wafers <= 99:
        parser.error("--wafers must be 1..99")
    if units < 1:
        parser.error("--units must be >= 1")
    if not args.time_scale > 0:
        parser.error("--time-scale must be > 0")
    # SIGTERM ends the run through the context managers (the sims are stopped)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    for row in plan_rows(args):
        print(f"e2e: {row['label']}: {units} units, {wafers} wafers, seed {args.seed}",
              file=sys.stderr)
        slug = row["label"].replace(", ", "-").replace(" ", "_")
        try:
            run = run_once(slug, row["nominal"], units, args.seed, args.time_scale, out,
                           row["profile"], wafers, row["compensation"])
        except Exception as exc:  # one failed run must not lose the others
            print(f"e2e: {row['label']} failed: {exc!r}", file=sys.stderr)
            failed.append({"label": row["label"], "error": repr(exc)})
            continue
        run["row"] = row["label"]
        runs.append(run)
    plots = plot(runs, out) if runs else []
    summary = {"units_per_job": units, "wafers": wafers, "seed": args.seed,
               "time_scale": args.time_scale,
               "spec": {"xy_um": SPEC_UM, "theta_deg": SPEC_DEG},
               "target": {"xy_um": 5.0, "theta_deg": 0.05},
               "runs": runs, "failed_runs": failed, "plots": [str(p) for p in plots]}
    (out / "e2e.json").write_text(json.dumps(summary, indent=1, default=str))
    print("| row | status | placed | wafers | machine h | x |mean|+3s um | y |mean|+3s um | "
          "theta |mean|+3s deg | UPH | cycle p50 s | motion-limited s | settle p50 s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for run in runs:
        acc, tp = run["accuracy_vs_truth"], run["throughput"]
        print(f"| {run['row']} | {run['status']} | {run['placed']} | "
              f"{len(run['wafers_used'])} | {_f(tp['elapsed_machine_s'] / 3600.0)} | "
              f"{_f(_check(acc, 'x_um'))} | {_f(_check(acc, 'y_um'))} | "
              f"{_f(_check(acc, 'theta_deg'), '.4f')} | {_f(tp['uph_machine'], '.0f')} | "
              f"{_f(tp['cycle_p50_machine_s'])} | {_f(tp['motion_limited_p50_s'])} | "
              f"{_f(tp['settle_p50_machine_s'])} |")
    print(f"written: {out / 'e2e.json'}, {', '.join(str(p) for p in plots)}")
    return 1 if failed else 0


def _f(value: Any, spec: str = ".2f") -> str:
    return "n/a" if value is None else format(float(value), spec)


if __name__ == "__main__":
    raise SystemExit(main())
