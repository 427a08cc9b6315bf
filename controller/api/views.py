"""The HMI's read models, computed from the journal, the job and the calibration.

Pure functions of their inputs (no HTTP): :func:`production`, :func:`quality`,
:func:`wafer`, :func:`faults`, :func:`calibration`, :func:`recipes`. Times are the journal's
wall seconds; ``time_scale`` (the simulator's speed-up, 1 on a machine) turns them into
machine seconds where a figure says so.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

from controller.report import percentile
from controller.vocabulary import UnitResult

__all__ = ["A2", "SUBGROUP", "calibration", "faults", "production", "quality", "recipes",
           "wafer", "xbar_chart"]

#: x-bar chart subgroup size (consecutive placed units) and its A2 constant (ASTM / AIAG SPC)
SUBGROUP = 4
A2 = {2: 1.880, 3: 1.023, 4: 0.729, 5: 0.577, 6: 0.483}

_STEP_ORDER = ("move_to_die", "locate_die", "move_to_pick", "pick", "measure_on_nozzle",
               "move_to_site", "locate_site", "move_to_place", "place", "verify")

OEE_NOTE = ("OEE not shown: it needs planned production time and an ideal cycle time per "
            "unit, and this station journals neither (only the units and their step times); "
            "yield (quality) and UPH are shown instead")


def production(journal: Any, time_scale: float = 1.0) -> dict[str, Any]:
    """Counters, yield (placed / finished, %), UPH (per machine hour), step times p50/p95
    (machine s) over finished units."""
    counters = journal.counters()
    units = journal.units()
    scale = float(time_scale) or 1.0
    by_step: dict[str, list[float]] = {}
    cycles: list[float] = []
    for u in units:
        if u.result != UnitResult.PLACED:
            continue
        times = {k: float(v) * scale for k, v in (u.step_times or {}).items()}
        for step, seconds in times.items():
            by_step.setdefault(step, []).append(seconds)
        if times:
            cycles.append(sum(times.values()))
    order = {s: i for i, s in enumerate(_STEP_ORDER)}
    steps = [{"step": s, "n": len(v), "p50_s": percentile(v, 50) or 0.0,
              "p95_s": percentile(v, 95) or 0.0}
             for s, v in sorted(by_step.items(), key=lambda kv: order.get(kv[0], 99))]
    finished = counters.finished
    return {
        "counters": counters.to_dict(),
        "time_scale": scale,
        "yield_pct": None if finished == 0 else 100.0 * counters.placed / finished,
        "uph": round(journal.uph() / scale, 1),
        "cycle_p50_s": percentile(cycles, 50),
        "steps": steps,
        "oee": None,
        "oee_note": OEE_NOTE,
    }


def xbar_chart(values: list[float], axis: str, unit: str,
               subgroup: int = SUBGROUP) -> dict[str, Any]:
    """x-bar chart of ``values`` in consecutive subgroups of ``subgroup``: means, centre
    (grand mean) and limits centre +- A2 * mean range; limits None below two subgroups."""
    groups = [values[i:i + subgroup] for i in range(0, len(values) - subgroup + 1, subgroup)]
    means = [sum(g) / len(g) for g in groups]
    out: dict[str, Any] = {"axis": axis, "unit": unit, "subgroup": subgroup, "means": means,
                           "centre": None, "ucl": None, "lcl": None}
    if len(groups) >= 2:
        centre = sum(means) / len(means)
        rbar = sum(max(g) - min(g) for g in groups) / len(groups)
        out.update(centre=centre, ucl=centre + A2[subgroup] * rbar,
                   lcl=centre - A2[subgroup] * rbar)
    return out


def quality(journal: Any, tolerance_mm: float | None = None,
            tolerance_deg: float | None = None) -> dict[str, Any]:
    """Post-place offsets of placed units (journal order) and an x-bar chart per axis."""
    points = []
    for u in journal.units(UnitResult.PLACED):
        if u.post_dx_mm is None or u.post_dy_mm is None:
            continue
        points.append({"die_id": u.die_id, "site_id": u.site_id,
                       "dx_um": u.post_dx_mm * 1000.0, "dy_um": u.post_dy_mm * 1000.0,
                       "dtheta_deg": u.post_dtheta_deg or 0.0})
    charts = [xbar_chart([p["dx_um"] for p in points], "x", "um"),
              xbar_chart([p["dy_um"] for p in points], "y", "um"),
              xbar_chart([p["dtheta_deg"] for p in points], "theta", "deg")]
    return {"points": points, "charts": charts,
            "tolerance_um": None if tolerance_mm is None else tolerance_mm * 1000.0,
            "tolerance_deg": tolerance_deg}


def wafer(journal: Any, job: Any | None) -> dict[str, Any]:
    """Every die of the job's wafer (state: the unit's result, ``bad`` / ``skip`` from the
    recipe, or ``untouched``) and every substrate site (``placed`` with its die, or ``free``)."""
    units = {u.die_id: u for u in journal.units()} if journal is not None else {}
    if job is None:
        return {"wafer_id": None, "rows": 0, "cols": 0, "dies": [], "strips": []}
    w = job.wafer
    dies = []
    for row in range(w.rows):
        for col in range(w.cols):
            die_id = w.die_id(row, col)
            unit = units.get(die_id)
            if unit is not None:
                state = unit.result.value
            elif (row, col) in w.bad:
                state = "bad"
            elif (row, col) in w.skip:
                state = "skip"
            else:
                state = "untouched"
            dies.append({"die_id": die_id, "row": row, "col": col, "state": state,
                         "site_id": None if unit is None else unit.site_id})
    placed = {u.site_id: u.die_id for u in units.values()
              if u.result == UnitResult.PLACED and u.site_id}
    sub = job.substrate
    strips = []
    for strip in sub.strip_numbers():
        sites = [{"site_id": s.site_id, "row": s.row, "col": s.col,
                  "state": "placed" if s.site_id in placed else "free",
                  "die_id": placed.get(s.site_id)} for s in sub.sites(strip)]
        strips.append({"strip": strip, "rows": sub.rows, "cols": sub.cols, "sites": sites})
    return {"wafer_id": w.wafer_id, "rows": w.rows, "cols": w.cols, "dies": dies,
            "strips": strips}


def faults(journal: Any) -> dict[str, Any]:
    """The job's faults, split by acknowledgement (journal events ``fault_ack``)."""
    acks = {}
    for ev in journal.events("fault_ack"):
        acks[str(ev.ref)] = ev
    active: list[dict[str, Any]] = []
    past: list[dict[str, Any]] = []
    for f in journal.faults():
        ack = acks.get(str(f.fault_id))
        item = {"fault_id": f.fault_id, "time": f.time, "fault_class": f.fault_class,
                "message": f.message, "axis": f.axis, "die_id": f.die_id,
                "site_id": f.site_id, "action": f.action, "acknowledged": ack is not None,
                "acknowledged_at": None if ack is None else ack.time,
                "acknowledged_by": None if ack is None else ack.data.get("by")}
        (past if ack is not None else active).append(item)
    return {"active": active, "past": past}


def calibration(cal: Any | None, journal: Any | None,
                now: float | None = None) -> dict[str, Any]:
    """The calibration's station, creation time, age (h), residuals (um) and the journal's
    last ``drift_check`` event."""
    from controller.calibration_model import parse_created

    out: dict[str, Any] = {"station_id": None, "created": None, "age_h": None,
                           "nominal": cal is None, "residuals": {}, "last_drift_check": None}
    if cal is not None:
        residuals = {k: float(v) for k, v in cal.residuals.items() if math.isfinite(float(v))}
        out.update(station_id=cal.station_id, created=cal.created, residuals=residuals,
                   nominal=not residuals)
        try:
            created = parse_created(cal.created).timestamp()
            out["age_h"] = ((time.time() if now is None else now) - created) / 3600.0
        except ValueError:
            out["age_h"] = None
    if journal is not None:
        checks = journal.events("drift_check")
        if checks:
            last = checks[-1]
            out["last_drift_check"] = {"time": last.time, **last.data}
    return out


def recipes(folder: Path | None, current_job: str | None) -> dict[str, Any]:
    """The ``*.toml`` files of ``folder``, each loaded as a job (or why it does not load)."""
    from controller.job.recipe import load_job

    items: list[dict[str, Any]] = []
    if folder is not None and folder.is_dir():
        for path in sorted(folder.glob("*.toml"))[:200]:
            try:
                job = load_job(path)
            except ValueError as exc:
                items.append({"name": path.name, "job_id": None, "die_count": None,
                              "error": str(exc), "current": False})
                continue
            items.append({"name": path.name, "job_id": job.job_id, "die_count": job.die_count,
                          "error": None, "current": job.job_id == current_job})
    return {"folder": None if folder is None else str(folder), "current_job": current_job,
            "recipes": items}
