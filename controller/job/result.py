"""What a job run ended with: :class:`JobResult` (status, exit code, units, faults, events)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.job.context import JobContext

#: exit codes of a job run
EXIT_OK, EXIT_STOPPED, EXIT_START_FAILED, EXIT_ABORTED = 0, 1, 2, 3


@dataclass
class JobResult:
    """What a job run ended with; ``exit_code`` 0 = complete."""

    status: str
    exit_code: int
    message: str
    elapsed_s: float = 0.0
    units: list[dict[str, Any]] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)


def build_result(ctx: JobContext, status: str, code: int, message: str, execute_s: float
                 ) -> JobResult:
    """The :class:`JobResult` of ``ctx``'s job from its journal."""
    units = []
    for rec in ctx.journal.units():
        d = rec.to_dict()
        extra = ctx.unit_extras.get(rec.die_id, {})
        d["motion_times"] = extra.get("motion_times", {})
        if extra.get("cycle_step_times"):
            d["step_times"] = extra["cycle_step_times"]
        for key, src in (("post_dx_um", "post_dx_mm"), ("post_dy_um", "post_dy_mm")):
            d[key] = None if d.get(src) is None else d[src] * 1000.0
        d["post_dtheta_deg"] = d.get("post_dtheta_deg")
        units.append(d)
    faults = [f.to_dict() for f in ctx.journal.faults()]
    events = [{"kind": e.kind, "ref": e.ref, "time": e.time, "data": e.data}
              for e in ctx.journal.events()]
    meta = {"job": ctx.job.job_id, "station": ctx.config.station_id,
            "calibration": "nominal" if ctx.cal.nominal else "file",
            "measure_on_nozzle": ctx.measure_on_nozzle, "time_scale": ctx.time_scale,
            "notes": ctx.notes}
    return JobResult(status, code, message, execute_s, units, faults, events, meta)


def dump_result(result: JobResult, path: Path) -> None:
    """Write a JobResult as JSON (for subprocess runs)."""
    path.write_text(json.dumps(result.__dict__, indent=2, default=str))
