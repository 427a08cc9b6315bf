"""The ASGI application (FastAPI): routes, access rules and error bodies.

:func:`build_app` wires a :class:`Backend` (the station service and the read models) into a
FastAPI app. Every error body is ``{"ok": false, "error": "..."}``: 400 bad JSON, wrong type,
unknown or missing field, unknown command or mode; 401 token missing or wrong; 403 role too
low or a cross-site request; 404 unknown path; 405 wrong method; 408 body too slow; 409
refused by the state model; 413 body over the limit; 500 an internal error (named, no
traceback). Handlers that touch the station run in the thread pool, so none blocks the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from controller.api import views
from controller.api.auth import AccessDenied, Role, TokenRoles, check_same_origin
from controller.api.camera import CAMERAS, CameraFeed
from controller.api.events import EventBroker
from controller.api.gem_routes import add_gem_routes
from controller.api.job_routes import add_job_routes
from controller.api.models import (
    AckReply,
    CalibrationReply,
    CommandReply,
    CommandRequest,
    ErrorReply,
    FaultsReply,
    ModeReply,
    ModeRequest,
    ProductionReply,
    QualityReply,
    RecipesReply,
    StatusReply,
    VisionReply,
    WaferReply,
    WhoAmIReply,
)
from controller.station.access import StationAccess, StationEvent, journal_status
from controller.station.states import Command, CommandRefused
from controller.version import software_version

__all__ = ["Backend", "build_app", "static_dir"]

StatusFn = Callable[[], dict[str, Any]]


def static_dir() -> Path:
    """The packaged HMI assets (HTML, CSS, JS; no CDN)."""
    return Path(str(resources.files("controller.api") / "static"))


@dataclass
class Backend:
    """What the API serves: the station service and, when a job runs, its job, calibration,
    camera views and settings."""

    access: StationAccess
    roles: TokenRoles = field(default_factory=TokenRoles)
    extra_status: StatusFn | None = None
    job: Any | None = None
    calibration: Any | None = None
    camera: CameraFeed | None = None
    recipe_folder: Path | None = None
    time_scale: float = 1.0
    place_tolerance: tuple[float, float] | None = None  # mm, deg
    camera_fps: float = 8.0
    bind_host: str | None = None
    jobs: Any | None = None  # the job supervisor: recipe select / start, calibration runs
    line: dict[str, Any] = field(default_factory=dict)  # line adapters ("secs": GEM switch)

    _journal_part: dict[str, Any] | None = field(default=None, init=False, repr=False)
    _dirty: bool = field(default=True, init=False, repr=False)
    _unsubscribe: Callable[[], None] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.access.journal is not None:
            self._unsubscribe = self.access.subscribe(self._on_event)

    def _on_event(self, event: StationEvent) -> None:
        if event.kind != "state":
            self._dirty = True  # a journal write: the journal part is recomputed when asked

    def mark_dirty(self) -> None:
        """Recompute the journal's part of the status on the next request."""
        self._dirty = True

    def close(self) -> None:
        """Stop listening to the station (idempotent)."""
        unsubscribe, self._unsubscribe = self._unsubscribe, None
        if unsubscribe is not None:
            unsubscribe()

    @property
    def status_is_cheap(self) -> bool:
        """Whether :meth:`status` needs no journal query now (nothing written since the last)."""
        return self.access.journal is None or not self._dirty

    def status(self) -> dict[str, Any]:
        """The station service's status document. The journal's part (job, counters, UPH,
        current unit, last faults) is reused until the journal reports a write."""
        journal = self.access.journal
        if journal is None:
            out = self.access.status()
        else:
            out = live_status(self.access)
            part = self._journal_part
            if self._dirty or part is None:
                self._dirty = False  # before reading: a write meanwhile marks it again
                try:
                    part = journal_status(journal)
                except Exception:  # no current job yet, or a closed journal
                    part = {}
                self._journal_part = part
            out.update(part)
        if self.extra_status is not None:
            out.update(self.extra_status())
        return out


def live_status(access: StationAccess) -> dict[str, Any]:
    """The station's own part of the status (as :meth:`StationAccess.status` without the
    journal): state, mode, legal and allowed commands, interlocks, software version."""
    m = access.machine
    state, mode = m.snapshot()
    return {
        "state": state.value, "mode": mode.value, "since": m.since,
        "legal_commands": [c.value for c in m.legal_commands()],
        "allowed_commands": [c.value for c in Command if m.can(c)],
        "interlocks": [] if access.interlocks is None else access.interlocks.describe(),
        "software_version": software_version(),
        "job": None, "counters": None, "uph": None, "current_unit": None, "last_faults": [],
    }


def _error(status: int, error: str, **extra: Any) -> JSONResponse:
    doc = ErrorReply(error=error, **extra).model_dump(exclude_none=True)
    return JSONResponse(doc, status_code=status)


def _describe(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body") or "body"
        if err.get("type") == "json_invalid":
            parts.append(f"body is not valid JSON ({err.get('ctx', {}).get('error', '')})")
        elif err.get("type") == "model_attributes_type":
            parts.append("body must be a JSON object")
        else:
            parts.append(f"{loc}: {err.get('msg')}")
    return "; ".join(parts) or "invalid request"


def build_app(backend: Backend, broker: EventBroker) -> FastAPI:
    """The FastAPI app over ``backend``; ``broker`` feeds ``/events``."""
    app = FastAPI(title="chipcell control API", version=software_version(),
                  docs_url=None, redoc_url=None,  # their UIs load from a CDN
                  description="PackML station control, live events, camera views and the "
                  "operator HMI at /. Roles: viewer < operator < engineer (see README).")
    access = backend.access
    roles = backend.roles
    stopping = asyncio.Event()
    app.state.stopping = stopping

    def role_of(request: Request) -> Role:
        client = request.client.host if request.client else None
        return roles.role_of(request.headers.get("authorization"), client)

    def need(role: Role, changes: bool) -> Callable[[Request], Awaitable[Role]]:
        async def check(request: Request) -> Role:  # pure CPU: on the loop, no thread hop
            have = role_of(request)
            if changes:
                check_same_origin(request.headers, bool(request.headers.get("authorization")),
                                  backend.bind_host)
            if have < role:
                if not request.headers.get("authorization"):
                    raise AccessDenied(401, f"this request needs the {role.label} role: send "
                                       f"its bearer token")
                raise AccessDenied(403, f"this request needs the {role.label} role; the "
                                   f"token given is {have.label}")
            return have
        return check

    viewer = Depends(need(Role.VIEWER, False))
    operator = Depends(need(Role.OPERATOR, True))
    engineer = Depends(need(Role.ENGINEER, True))

    @app.exception_handler(AccessDenied)
    async def _denied(request: Request, exc: AccessDenied) -> JSONResponse:
        return _error(exc.status, str(exc))

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        return _error(400, _describe(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        text = str(exc.detail)
        if exc.status_code == 404:
            text = f"no such endpoint {request.url.path}"
        elif exc.status_code == 405:
            text = f"method {request.method} not allowed on {request.url.path}"
        return _error(exc.status_code, text)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        return _error(500, f"{type(exc).__name__}: {exc}")

    errors: dict[int | str, dict[str, Any]] = {
        code: {"model": ErrorReply} for code in (400, 401, 403, 409, 413)}

    # ---- HMI -------------------------------------------------------------------------------
    assets = static_dir()

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(assets / "index.html", headers={"Cache-Control": "no-store"})

    @app.get("/static/{name}", include_in_schema=False)
    def asset(name: str) -> FileResponse:
        path = assets / name
        if "/" in name or name.startswith(".") or not path.is_file():
            raise StarletteHTTPException(404)
        return FileResponse(path, headers={"Cache-Control": "no-cache"})

    # ---- station -------------------------------------------------------------------------
    @app.get("/status", response_model=StatusReply, responses=errors)
    async def status(_: Role = viewer) -> Response:
        """State, mode, legal and allowed commands, interlocks, job, counters, faults."""
        if backend.status_is_cheap:  # no journal query: answer on the loop
            doc = backend.status()
        else:
            doc = await run_in_threadpool(backend.status)
        # the document is built by the station service: sent as is (the model documents it)
        return JSONResponse(doc)

    @app.get("/whoami", response_model=WhoAmIReply, responses=errors)
    def whoami(role: Role = viewer) -> WhoAmIReply:
        """The role of this request."""
        return WhoAmIReply(role=role.label,
                           engineer_token_configured=bool(roles.engineer_token),
                           operator_token_configured=bool(roles.operator_token))

    @app.post("/command", response_model=CommandReply, responses=errors)
    def command(body: CommandRequest, _: Role = operator) -> Any:
        """A PackML command (operator role); 409 with the reason when refused."""
        try:
            state = access.command(body.command, "api")
        except CommandRefused as exc:
            code = 400 if exc.command is None else 409
            return _error(code, str(exc), state=access.machine.state.value)
        return CommandReply(state=state.value)

    @app.post("/mode", response_model=ModeReply, responses=errors)
    def mode(body: ModeRequest, _: Role = engineer) -> Any:
        """Change the unit mode (engineer role); 409 when the state does not allow it."""
        try:
            new = access.set_mode(body.mode, "api")
        except CommandRefused as exc:
            return _error(409, str(exc), mode=access.machine.mode.value)
        except ValueError as exc:
            return _error(400, str(exc))
        return ModeReply(mode=new.value, state=access.machine.state.value)

    @app.get("/events", responses=errors,
             response_class=StreamingResponse)
    async def events(_: Role = viewer) -> StreamingResponse:
        """Server-Sent Events: ``status`` first, then ``state``, ``unit``, ``fault``,
        ``event``, ``counters``."""
        first = await run_in_threadpool(backend.status)

        async def body() -> AsyncIterator[bytes]:
            async for chunk in broker.stream(first):
                if stopping.is_set():
                    return
                yield chunk

        return StreamingResponse(body(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store",
                                          "X-Accel-Buffering": "no"})

    # ---- alarms --------------------------------------------------------------------------
    def journal() -> Any:
        j = access.journal
        if j is None:
            raise StarletteHTTPException(404, "no journal: this server has no job")
        return j

    @app.get("/faults", response_model=FaultsReply, responses=errors)
    def faults(_: Role = viewer) -> dict[str, Any]:
        """Active (unacknowledged) and past faults with time, class, source and action."""
        return views.faults(journal())

    @app.post("/faults/{fault_id}/ack", response_model=AckReply, responses=errors)
    def ack(fault_id: int, role: Role = operator) -> Any:
        """Acknowledge a fault (operator role); journaled as a ``fault_ack`` event."""
        j = journal()
        known = {f.fault_id for f in j.faults()}
        if fault_id not in known:
            return _error(404, f"no fault {fault_id} in job {j.job_id}")
        if any(str(e.ref) == str(fault_id) for e in j.events("fault_ack")):
            return _error(409, f"fault {fault_id} is already acknowledged")
        j.record_event("fault_ack", str(fault_id), {"by": role.label})
        return AckReply(fault_id=fault_id)

    # ---- production, quality, maps, job --------------------------------------------------
    @app.get("/production", response_model=ProductionReply, responses=errors)
    def production(_: Role = viewer) -> dict[str, Any]:
        """Counters, yield, UPH and cycle time per step (p50/p95, machine s)."""
        return views.production(journal(), backend.time_scale)

    @app.get("/quality", response_model=QualityReply, responses=errors)
    def quality(_: Role = viewer) -> dict[str, Any]:
        """Post-place offsets and x-bar charts per axis with control limits."""
        tol = backend.place_tolerance
        return views.quality(journal(), *(tol if tol else (None, None)))

    @app.get("/wafer", response_model=WaferReply, responses=errors)
    def wafer(_: Role = viewer) -> dict[str, Any]:
        """Every die of the wafer and every substrate site, with state."""
        return views.wafer(access.journal, backend.job)

    @app.get("/calibration", response_model=CalibrationReply, responses=errors)
    def calibration(_: Role = viewer) -> dict[str, Any]:
        """Calibration age, residuals, the last drift check and the last calibration run."""
        doc = views.calibration(backend.calibration, access.journal)
        if backend.jobs is not None:
            doc["run"] = backend.jobs.describe()["calibration_run"]
        return doc

    @app.get("/recipes", response_model=RecipesReply, responses=errors)
    def recipes(_: Role = viewer) -> dict[str, Any]:
        """The recipe folder's job files and the job running now."""
        current = None if backend.job is None else backend.job.job_id
        return views.recipes(backend.recipe_folder, current)

    add_job_routes(app, backend, viewer=viewer, engineer=engineer, errors=errors)
    add_gem_routes(app, backend, viewer=viewer, operator=operator, errors=errors)

    # ---- cameras -------------------------------------------------------------------------
    def feed() -> CameraFeed:
        if backend.camera is None:
            raise StarletteHTTPException(404, "no camera views: this server has no job")
        return backend.camera

    @app.get("/vision", response_model=VisionReply, responses=errors)
    def vision(_: Role = viewer) -> dict[str, Any]:
        """The last frame and vision result of each camera."""
        return {"cameras": feed().vision()}

    def camera_name(name: str) -> str:
        if name not in CAMERAS:
            raise StarletteHTTPException(404, f"no camera {name!r}; cameras: "
                                         f"{', '.join(CAMERAS)}")
        return name

    @app.get("/camera/{name}.jpg", responses={**errors, 204: {"description": "no frame"}})
    def camera_jpeg(name: str, request: Request, _: Role = viewer) -> Response:
        """The latest frame of a camera with its overlay (JPEG); ``X-Frame-Seq`` and
        ``X-Grab-Time`` (wall s) say which frame it is; 204 before the first frame; 304
        when ``If-None-Match`` names the view's current ``ETag``."""
        source, cam = feed(), camera_name(name)
        tag = f'"{source.version(cam)}"'
        if request.headers.get("if-none-match") == tag:
            return Response(status_code=304, headers={"ETag": tag})
        snap = source.snapshot(cam)
        if snap is None:
            return Response(status_code=204)
        return Response(snap.jpeg, media_type="image/jpeg",
                        headers={"Cache-Control": "no-store", "X-Frame-Seq": str(snap.seq),
                                 "X-Grab-Time": f"{snap.grab_time:.3f}", "ETag": tag,
                                 "X-Step": snap.step})

    @app.get("/camera/{name}.mjpg", responses=errors, response_class=StreamingResponse)
    async def camera_mjpeg(name: str, _: Role = viewer) -> StreamingResponse:
        """MJPEG stream (``multipart/x-mixed-replace``) of a camera at ``camera_fps``:
        the latest frame with its overlay, sent again until a newer one exists."""
        cam, source = camera_name(name), feed()
        period = 1.0 / backend.camera_fps

        async def body() -> AsyncIterator[bytes]:
            while not stopping.is_set():
                snap = await run_in_threadpool(source.snapshot, cam)
                if snap is not None:
                    yield (b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                           + str(len(snap.jpeg)).encode() + b"\r\nX-Grab-Time: "
                           + f"{snap.grab_time:.3f}".encode() + b"\r\n\r\n" + snap.jpeg
                           + b"\r\n")
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stopping.wait(), period)

        return StreamingResponse(body(), media_type="multipart/x-mixed-replace; boundary=frame",
                                 headers={"Cache-Control": "no-store"})

    return app
