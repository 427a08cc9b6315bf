"""Pydantic models of every request and response body of the control API.

Requests forbid unknown fields (an unknown field is a 400 naming it). Times are wall seconds
(``time.time``), lengths um unless a name says mm, angles deg.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "AckReply",
    "CalibrationReply",
    "CalibrationRunReply",
    "CommandReply",
    "CommandRequest",
    "ErrorReply",
    "FaultItem",
    "FaultsReply",
    "JobInfoReply",
    "JobReply",
    "ModeReply",
    "ModeRequest",
    "ProductionReply",
    "QualityReply",
    "RecipeItem",
    "RecipesReply",
    "SelectRequest",
    "StartRequest",
    "StatusReply",
    "StepTime",
    "VisionReply",
    "WaferReply",
    "WhoAmIReply",
    "XbarChart",
]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class CommandRequest(_Request):
    """``POST /command``: a PackML command name, any case (``"hold"``)."""

    command: str = Field(max_length=32)


class ModeRequest(_Request):
    """``POST /mode``: a unit mode name, any case (``"manual"``)."""

    mode: str = Field(max_length=32)


class ErrorReply(BaseModel):
    """Every 4xx/5xx body: ``error`` says what is wrong; ``state`` / ``mode`` when known."""

    ok: bool = False
    error: str
    state: str | None = None
    mode: str | None = None


class CommandReply(BaseModel):
    """A command accepted: the state it led to."""

    ok: bool = True
    state: str


class ModeReply(BaseModel):
    """A mode change accepted."""

    ok: bool = True
    mode: str
    state: str


class StatusReply(BaseModel):
    """``GET /status``: the station service's status document (extra keys of an
    ``extra_status`` function are kept)."""

    model_config = ConfigDict(extra="allow")

    state: str
    mode: str
    since: float
    legal_commands: list[str]
    allowed_commands: list[str]
    interlocks: list[str]
    software_version: str
    job: dict[str, Any] | None
    counters: dict[str, int] | None
    uph: float | None
    current_unit: dict[str, Any] | None
    last_faults: list[dict[str, Any]]


class WhoAmIReply(BaseModel):
    """``GET /whoami``: the role this request has, and what each role may do."""

    role: str
    engineer_token_configured: bool
    operator_token_configured: bool


class FaultItem(BaseModel):
    """A journaled fault with its source and the policy action taken."""

    fault_id: int
    time: float
    fault_class: str
    message: str
    axis: str | None
    die_id: str | None
    site_id: str | None
    action: str | None
    acknowledged: bool
    acknowledged_at: float | None = None
    acknowledged_by: str | None = None


class FaultsReply(BaseModel):
    """``GET /faults``: unacknowledged (active) and acknowledged (past) faults, oldest first."""

    active: list[FaultItem]
    past: list[FaultItem]


class AckReply(BaseModel):
    """``POST /faults/{id}/ack`` accepted."""

    ok: bool = True
    fault_id: int


class StepTime(BaseModel):
    """Wall seconds of one cycle step over the finished units."""

    step: str
    n: int
    p50_s: float
    p95_s: float


class ProductionReply(BaseModel):
    """``GET /production``: counters, yield (placed / finished), UPH per machine hour, cycle
    time per step in machine s (wall s times ``time_scale``, the simulator's speed-up).
    ``oee`` is ``null`` with the reason in ``oee_note`` when the data do not allow it."""

    counters: dict[str, int] | None
    time_scale: float
    yield_pct: float | None
    uph: float | None
    cycle_p50_s: float | None
    steps: list[StepTime]
    oee: float | None
    oee_note: str


class XbarChart(BaseModel):
    """x-bar chart of one axis: subgroup means with centre line and 3-sigma limits
    (x-double-bar +- A2 R-bar)."""

    axis: str
    unit: str
    subgroup: int
    means: list[float]
    centre: float | None
    ucl: float | None
    lcl: float | None


class QualityReply(BaseModel):
    """``GET /quality``: post-place offsets of placed units (dx, dy um; dtheta deg) and an
    x-bar chart per axis."""

    points: list[dict[str, Any]]
    charts: list[XbarChart]
    tolerance_um: float | None
    tolerance_deg: float | None


class WaferReply(BaseModel):
    """``GET /wafer``: every die of the job's wafer and every substrate site, with state."""

    wafer_id: str | None
    rows: int
    cols: int
    dies: list[dict[str, Any]]
    strips: list[dict[str, Any]]


class VisionReply(BaseModel):
    """``GET /vision``: the last vision result and frame of each camera (pixels, image
    angle deg counter-clockwise on screen)."""

    cameras: dict[str, dict[str, Any]]


class CalibrationReply(BaseModel):
    """``GET /calibration``: the calibration in use, its age and residuals (um), and the
    last drift check from the journal."""

    station_id: str | None
    created: str | None
    age_h: float | None
    nominal: bool
    residuals: dict[str, float]
    last_drift_check: dict[str, Any] | None
    run: dict[str, Any] | None = None  # the last calibration run (on a station that serves)


class RecipeItem(BaseModel):
    """A job.toml of the recipe folder: its job id and die count, or why it does not load."""

    name: str
    job_id: str | None
    die_count: int | None
    error: str | None
    current: bool


class RecipesReply(BaseModel):
    """``GET /recipes``: the configured folder's job.toml files and the job running now."""

    folder: str | None
    current_job: str | None
    recipes: list[RecipeItem]


class SelectRequest(_Request):
    """``POST /job/select``: a recipe file of the recipe folder (as ``GET /recipes`` names
    it, e.g. ``"demo-24.toml"``)."""

    recipe: str = Field(max_length=200)


class StartRequest(_Request):
    """``POST /job/start``: run the loaded job, or first select ``recipe``."""

    recipe: str | None = Field(default=None, max_length=200)


class JobReply(BaseModel):
    """A select / start accepted: the job loaded and the state now."""

    ok: bool = True
    job_id: str | None
    state: str


class CalibrationRunReply(BaseModel):
    """``POST /calibration/run`` accepted (202): the run goes on in the station; ``GET
    /calibration`` shows its progress (``run``) and, once done, its result."""

    ok: bool = True
    running: bool
    state: str


class JobInfoReply(BaseModel):
    """``GET /job``: the loaded job (the selected recipe), the last job's result, the
    calibration run, and whether a select is allowed now (``why_not`` when not)."""

    selectable: bool
    loaded: dict[str, Any] | None
    start_pending: bool
    last_result: dict[str, Any] | None
    load_error: str | None
    can_select: bool
    why_not: str | None
    select_states: list[str]
    calibration_run: dict[str, Any]
