"""Job report: UPH, cycle-time breakdown per step (p50, p95), yields, post-place offsets, faults.

Input is plain data (from the journal and the cycle's per-unit motion ledger), so the report can
be rebuilt from a journal alone. Times: step times are wall seconds as measured by the
controller; with a simulator running K times faster than real time (``time_scale``), machine
seconds are wall seconds x K, and UPH is given per machine hour as well.

Outputs (:func:`write_report`): ``report.json`` (everything), ``report.md`` (the human report)
``post_place.png`` (scatter of post-place offsets in um, with the die angle error) and
``spc_xbar.png`` (x-bar charts of the post-place offsets per axis, the 1/2/3 sigma zones and
the Western Electric signals, as the station's SPC: :mod:`controller.job.feedback`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from controller.cycle.motion import profile_seconds

RESULTS = ("placed", "skipped_bad", "missing", "skipped", "pick_failed", "dropped", "failed",
           "pending")


def percentile(values: Sequence[float], q: float) -> float | None:
    """The q-th percentile (0..100, linear) or None for no values."""
    if not values:
        return None
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def _stats(values: Sequence[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "mean": None, "std": None, "three_sigma": None, "max_abs": None}
    arr = np.asarray(values, dtype=np.float64)
    std = float(arr.std(ddof=1)) if len(arr) > 1 else 0.0
    return {
        "n": len(arr),
        "mean": float(arr.mean()),
        "std": std,
        "three_sigma": 3.0 * std,
        "max_abs": float(np.abs(arr).max()),
    }


def build_report(
    units: Sequence[Mapping[str, Any]],
    faults: Sequence[Mapping[str, Any]],
    *,
    elapsed_s: float,
    time_scale: float = 1.0,
    meta: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Assemble the report dict.

    ``units``: dicts with ``die_id``, ``site_id``, ``result``, ``step_times`` ({step: wall s}),
    optional ``motion_times`` ({step: machine s, profile-limited}; ``settle:<step>`` keys: the
    machine s the moves' in-position waits took beyond their profiles; ``moves:`` and ``cpu:``
    keys: move counts and the cycle thread's CPU s, not summed as motion) and ``post_dx_um``,
    ``post_dy_um``, ``post_dtheta_deg``. ``faults``: dicts with at least ``fault_class``,
    ``message`` and the source keys. ``elapsed_s``: wall seconds of the Execute phase.
    """
    counts = {r: 0 for r in RESULTS}
    for u in units:
        counts[str(u.get("result", "pending"))] = counts.get(str(u.get("result")), 0) + 1
    placed = [u for u in units if u.get("result") == "placed"]
    finished = sum(v for k, v in counts.items() if k != "pending")
    picked_attempts = counts["placed"] + counts["dropped"] + counts["pick_failed"]
    machine_s = elapsed_s * time_scale
    uph_wall = 3600.0 * counts["placed"] / elapsed_s if elapsed_s > 0 else 0.0

    steps: dict[str, list[float]] = {}
    for u in placed:
        for step, sec in dict(u.get("step_times") or {}).items():
            steps.setdefault(step, []).append(float(sec))
    breakdown = {
        step: {
            "n": len(vals),
            "p50_s": percentile(vals, 50),
            "p95_s": percentile(vals, 95),
            "p50_machine_s": _scaled(percentile(vals, 50), time_scale),
            "p95_machine_s": _scaled(percentile(vals, 95), time_scale),
        }
        for step, vals in steps.items()
    }
    cycle_wall = [sum(float(s) for s in dict(u.get("step_times") or {}).values()) for u in placed]
    motion = [profile_seconds(dict(u.get("motion_times") or {})) for u in placed
              if u.get("motion_times")]
    settle = [sum(float(s) for k, s in dict(u.get("motion_times") or {}).items()
                  if str(k).startswith("settle:")) for u in placed if u.get("motion_times")]
    settle_steps: dict[str, list[float]] = {}
    for u in placed:
        for k, sec in dict(u.get("motion_times") or {}).items():
            if str(k).startswith("settle:"):
                settle_steps.setdefault(str(k)[7:], []).append(float(sec))
    cycle_machine_p50 = _scaled(percentile(cycle_wall, 50), time_scale)
    motion_p50 = percentile(motion, 50)
    ratio = (cycle_machine_p50 / motion_p50) if cycle_machine_p50 and motion_p50 else None

    post = [u for u in placed if u.get("post_dx_um") is not None]
    offsets = {
        "x_um": _stats([float(u["post_dx_um"]) for u in post]),
        "y_um": _stats([float(u["post_dy_um"]) for u in post]),
        "theta_deg": _stats([float(u["post_dtheta_deg"]) for u in post]),
        "points": [
            {"die_id": u.get("die_id"), "site_id": u.get("site_id"),
             "dx_um": float(u["post_dx_um"]), "dy_um": float(u["post_dy_um"]),
             "dtheta_deg": float(u["post_dtheta_deg"])}
            for u in post
        ],
    }
    by_class: dict[str, int] = {}
    for f in faults:
        key = str(f.get("fault_class"))
        by_class[key] = by_class.get(key, 0) + 1
    return {
        "meta": dict(meta or {}),
        "counts": {**counts, "finished": finished, "good": counts["placed"],
                   "skipped_total": counts["skipped_bad"] + counts["missing"] + counts["skipped"],
                   "failed_total": counts["pick_failed"] + counts["dropped"] + counts["failed"]},
        "yield": {
            "placed_of_finished": counts["placed"] / finished if finished else None,
            "placed_of_picked": counts["placed"] / picked_attempts if picked_attempts else None,
        },
        "time": {
            "elapsed_wall_s": elapsed_s,
            "time_scale": time_scale,
            "elapsed_machine_s": machine_s,
            "uph_wall": uph_wall,
            "uph_machine": uph_wall / time_scale if time_scale > 0 else None,
            "cycle_p50_wall_s": percentile(cycle_wall, 50),
            "cycle_p95_wall_s": percentile(cycle_wall, 95),
            "cycle_p50_machine_s": cycle_machine_p50,
            "motion_limited_p50_s": motion_p50,
            "settle_p50_s": percentile(settle, 50),
            "settle_p50_by_step_s": {k: percentile(v, 50) for k, v in settle_steps.items()},
            "actual_over_motion_limited": ratio,
        },
        "steps": breakdown,
        "post_place": offsets,
        "faults": {"count": len(faults), "by_class": by_class, "list": [dict(f) for f in faults]},
    }


def _scaled(value: float | None, k: float) -> float | None:
    return None if value is None else value * k


def _fmt(value: Any, spec: str = ".3f") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return format(value, spec)


def render_markdown(report: Mapping[str, Any]) -> str:
    """The human report (markdown)."""
    c, t, y = report["counts"], report["time"], report["yield"]
    lines = ["# chipcell job report", ""]
    for key, value in report.get("meta", {}).items():
        lines.append(f"- {key}: {value}")
    lines += [
        "",
        "## Units",
        "",
        f"placed {c['placed']}, skipped (inked) {c['skipped_bad']}, missing {c['missing']}, "
        f"skipped {c['skipped']}, pick failed {c['pick_failed']}, dropped {c['dropped']}, "
        f"failed {c['failed']}, pending {c['pending']}",
        f"yield: placed/finished {_fmt(y['placed_of_finished'], '.1%')}, "
        f"placed/picked {_fmt(y['placed_of_picked'], '.1%')}",
        "",
        "## Throughput",
        "",
        f"elapsed {_fmt(t['elapsed_wall_s'], '.2f')} s wall (time scale {t['time_scale']:g}, "
        f"{_fmt(t['elapsed_machine_s'], '.2f')} s machine)",
        f"UPH {_fmt(t['uph_machine'], '.0f')} per machine hour "
        f"({_fmt(t['uph_wall'], '.0f')} per wall hour)",
        f"cycle p50 {_fmt(t['cycle_p50_machine_s'])} s machine, motion-limited p50 "
        f"{_fmt(t['motion_limited_p50_s'])} s, ratio {_fmt(t['actual_over_motion_limited'])}",
        "",
        "## Cycle time per step (placed units, machine s)",
        "",
        "| step | n | p50 | p95 |",
        "|---|---|---|---|",
    ]
    for step, s in report["steps"].items():
        lines.append(
            f"| {step} | {s['n']} | {_fmt(s['p50_machine_s'], '.4f')} | "
            f"{_fmt(s['p95_machine_s'], '.4f')} |"
        )
    p = report["post_place"]
    lines += [
        "",
        "## Post-place offsets (controller's own measurement)",
        "",
        "| axis | n | mean | std | 3 sigma | max abs |",
        "|---|---|---|---|---|---|",
    ]
    for axis in ("x_um", "y_um", "theta_deg"):
        s = p[axis]
        lines.append(
            f"| {axis} | {s['n']} | {_fmt(s['mean'])} | {_fmt(s['std'])} | "
            f"{_fmt(s['three_sigma'])} | {_fmt(s['max_abs'])} |"
        )
    truth = report.get("truth")
    if truth and truth.get("dx_um"):
        lines += [
            "",
            f"## Placement against the simulator's truth (n = {truth['n']})",
            "",
            "| axis | mean | std | 3 sigma | abs(mean) + 3 sigma | max abs |",
            "|---|---|---|---|---|---|",
        ]
        for axis in ("dx_um", "dy_um", "dtheta_deg"):
            s = truth[axis]
            check = abs(float(s["mean"])) + float(s["three_sigma"])
            lines.append(f"| {axis} | {_fmt(s['mean'])} | {_fmt(s['std'])} | "
                         f"{_fmt(s['three_sigma'])} | {_fmt(check)} | {_fmt(s['max_abs'])} |")
    lines += ["", "![post-place offsets](post_place.png)", "",
              "![post-place x-bar charts, Western Electric signals marked](spc_xbar.png)", "",
              "## Faults", ""]
    f = report["faults"]
    if not f["list"]:
        lines.append("none")
    for item in f["list"]:
        source = ", ".join(
            f"{k}={item[k]}" for k in ("axis", "die_id", "site_id") if item.get(k)
        )
        lines.append(
            f"- {item.get('fault_class')}: {item.get('message')} ({source}) -> "
            f"{item.get('action')}"
        )
    return "\n".join(lines) + "\n"


def render_summary(report: Mapping[str, Any]) -> str:
    """A few lines for the terminal."""
    c, t, p = report["counts"], report["time"], report["post_place"]
    return (
        f"placed {c['placed']}  inked {c['skipped_bad']}  missing {c['missing']}  "
        f"pick-failed {c['pick_failed']}  dropped {c['dropped']}  failed {c['failed']}\n"
        f"UPH {_fmt(t['uph_machine'], '.0f')} (machine time)  cycle p50 "
        f"{_fmt(t['cycle_p50_machine_s'])} s  motion-limited {_fmt(t['motion_limited_p50_s'])} s"
        f"  ratio {_fmt(t['actual_over_motion_limited'])}\n"
        f"post-place 3 sigma: x {_fmt(p['x_um']['three_sigma'], '.2f')} um  "
        f"y {_fmt(p['y_um']['three_sigma'], '.2f')} um  "
        f"theta {_fmt(p['theta_deg']['three_sigma'], '.4f')} deg\n"
        f"faults {report['faults']['count']} {report['faults']['by_class']}"
    )


def plot_post_place(report: Mapping[str, Any], path: Path) -> None:
    """Scatter of post-place offsets (um), colour = angle error (deg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = report["post_place"]["points"]
    fig, ax = plt.subplots(figsize=(5.5, 5.0), dpi=100)
    if pts:
        xs = [q["dx_um"] for q in pts]
        ys = [q["dy_um"] for q in pts]
        cs = [q["dtheta_deg"] for q in pts]
        sc = ax.scatter(xs, ys, c=cs, cmap="coolwarm", edgecolors="k", linewidths=0.4)
        fig.colorbar(sc, ax=ax, label="angle error (deg)")
        lim = max(5.0, max(abs(v) for v in xs + ys) * 1.2)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
    else:
        ax.text(0.5, 0.5, "no post-place measurements", ha="center", transform=ax.transAxes)
    ax.axhline(0, color="0.6", lw=0.6)
    ax.axvline(0, color="0.6", lw=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("post-place dx (um)")
    ax.set_ylabel("post-place dy (um)")
    ax.set_title(f"post-place offsets, n = {len(pts)}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def xbar_series(values: Sequence[float], subgroup: int = 5, baseline: int = 10
                ) -> dict[str, Any]:
    """x-bar chart data of post-place offsets in placement order: subgroup means, sigma of a
    mean (from the first ``baseline`` subgroups, as the station's SPC) and the points that
    break a Western Electric rule ({index: rule})."""
    from controller.job.feedback import XbarChart

    chart = XbarChart("x", subgroup=subgroup, baseline=baseline)
    signals: dict[int, int] = {}
    for v in values:
        found = chart.add(float(v))
        if found is not None:
            signals[len(chart.means) - 1] = found.rule
    return {"means": list(chart.means), "sigma": chart.sigma, "signals": signals,
            "baseline": baseline, "subgroup": subgroup}


def plot_xbar(report: Mapping[str, Any], path: Path, subgroup: int = 5, baseline: int = 10
              ) -> None:
    """x-bar charts (x, y um; theta deg) of the post-place offsets with the 1, 2, 3 sigma
    zones about the target 0 and the Western Electric signals marked with their rule."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = report["post_place"]["points"]
    fig, axes = plt.subplots(3, 1, figsize=(8.0, 7.5), dpi=100, sharex=True)
    for ax, key, unit in zip(axes, ("dx_um", "dy_um", "dtheta_deg"), ("um", "um", "deg"),
                             strict=True):
        data = xbar_series([q[key] for q in pts], subgroup, baseline)
        means, sigma = data["means"], data["sigma"]
        ax.plot(range(len(means)), means, "o-", ms=3, lw=1, color="C0")
        if sigma:
            for k, style in ((1, ":"), (2, "--"), (3, "-")):
                ax.axhline(k * sigma, color="grey", ls=style, lw=0.8)
                ax.axhline(-k * sigma, color="grey", ls=style, lw=0.8)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.axvspan(-0.5, min(baseline, len(means)) - 0.5, color="0.92")
        for i, rule in data["signals"].items():
            ax.plot([i], [means[i]], "rs", ms=6)
            ax.annotate(f"WE{rule}", (i, means[i]), textcoords="offset points", xytext=(4, 4),
                        fontsize=7, color="r")
        ax.set_ylabel(f"{key.split('_')[0][1:]} mean ({unit})")
    axes[0].set_title(f"post-place x-bar charts (subgroups of {subgroup}; shaded: the "
                      f"{baseline} subgroups that set sigma)")
    axes[-1].set_xlabel("subgroup")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_report(report: Mapping[str, Any], out_dir: str | Path) -> dict[str, Path]:
    """Write report.json, report.md, post_place.png and spc_xbar.png (the post-place x-bar
    charts) into ``out_dir``; return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "report.json", "markdown": out / "report.md",
             "plot": out / "post_place.png", "xbar": out / "spc_xbar.png"}
    tmp = paths["json"].with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=2, default=str))
    tmp.replace(paths["json"])
    paths["markdown"].write_text(render_markdown(report))
    plot_post_place(report, paths["plot"])
    plot_xbar(report, paths["xbar"])
    return paths
