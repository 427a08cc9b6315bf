"""Routes for jobs and calibration on a station that serves job after job.

They need the station's job supervisor (:class:`controller.job.supervisor.JobSupervisor`,
``Backend.jobs``); without one (a bare station service) they answer 404.

- ``GET /job`` (viewer): the loaded job, the last job's result, the calibration run, and
  whether a recipe may be selected now;
- ``POST /job/select`` ``{"recipe": "demo-24.toml"}`` (engineer): load a recipe of the recipe
  folder as the next job; 404 no such recipe, 400 the recipe does not parse, 409 the state
  (or a running calibration) does not allow it, with the reason;
- ``POST /job/start`` ``{}`` or ``{"recipe": ...}`` (engineer): run the loaded (or first the
  named) job: Idle -> Start, Stopped / Complete -> Reset then Start; 409 with the reason;
- ``POST /calibration/run`` ``{}`` (engineer): 202, the calibration runs in the station
  (``GET /calibration``'s ``run`` shows it); 409 outside Stopped, Idle, Complete, Aborted.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from controller.api.models import (
    CalibrationRunReply,
    ErrorReply,
    JobInfoReply,
    JobReply,
    SelectRequest,
    StartRequest,
)
from controller.station.states import CommandRefused

__all__ = ["add_job_routes", "recipe_path"]


def recipe_path(folder: Path | None, name: str) -> Path:
    """The recipe file ``name`` of ``folder``; 404 (HTTPException) naming what is wrong."""
    if folder is None:
        raise StarletteHTTPException(404, "no recipe folder configured ([api] recipe_folder, "
                                     "or chipcell serve --recipes DIR)")
    path = folder / name
    if "/" in name or "\\" in name or name.startswith(".") or not name.endswith(".toml") \
            or not path.is_file():
        raise StarletteHTTPException(404, f"no recipe {name!r} in {folder} (GET /recipes "
                                     "lists them)")
    return path


def _refused(exc: CommandRefused, state: str) -> JSONResponse:
    doc = ErrorReply(error=str(exc), state=state).model_dump(exclude_none=True)
    return JSONResponse(doc, status_code=409)


def _bad(text: str) -> JSONResponse:
    return JSONResponse(ErrorReply(error=text).model_dump(exclude_none=True), status_code=400)


def add_job_routes(app: FastAPI, backend: Any, *, viewer: Any, engineer: Any,
                   errors: dict[int | str, dict[str, Any]]) -> None:
    """Add the routes of the module doc to ``app`` over ``backend``."""
    machine = backend.access.machine

    def jobs() -> Any:
        if backend.jobs is None:
            raise StarletteHTTPException(404, "this server runs no job supervisor (chipcell "
                                         "serve selects and starts recipes)")
        return backend.jobs

    def select(name: str) -> str | JSONResponse:
        from controller.job.recipe import load_job

        supervisor, path = jobs(), recipe_path(backend.recipe_folder, name)
        try:
            job = load_job(path)
        except ValueError as exc:
            return _bad(f"recipe {name}: {exc}")
        try:
            return str(supervisor.select(job, name, "api"))
        except CommandRefused as exc:
            return _refused(exc, machine.state.value)

    @app.get("/job", response_model=JobInfoReply, responses=errors)
    def job_info(_: Any = viewer) -> dict[str, Any]:
        """The loaded job, the last result, the calibration run and what is allowed."""
        doc: dict[str, Any] = jobs().describe()
        return doc

    @app.post("/job/select", response_model=JobReply, responses={**errors, 404: {}})
    def job_select(body: SelectRequest, _: Any = engineer) -> Any:
        """Load a recipe of the recipe folder as the next job (engineer role)."""
        done = select(body.recipe)
        if isinstance(done, JSONResponse):
            return done
        return JobReply(job_id=done, state=machine.state.value)

    @app.post("/job/start", response_model=JobReply, responses={**errors, 404: {}})
    def job_start(body: StartRequest, _: Any = engineer) -> Any:
        """Run the loaded job, or first select ``recipe`` (engineer role)."""
        supervisor = jobs()
        if body.recipe is not None:
            done = select(body.recipe)
            if isinstance(done, JSONResponse):
                return done
        try:
            state = supervisor.start("api")
        except CommandRefused as exc:
            return _refused(exc, machine.state.value)
        loaded = supervisor.describe()["loaded"]
        return JobReply(job_id=None if loaded is None else loaded["job_id"], state=state.value)

    @app.post("/calibration/run", response_model=CalibrationRunReply, status_code=202,
              responses=errors)
    def calibration_run(_: Any = engineer) -> Any:
        """Calibrate the station (engineer role); 202 while it runs."""
        try:
            jobs().calibrate("api")
        except CommandRefused as exc:
            return _refused(exc, machine.state.value)
        return CalibrationRunReply(running=True, state=machine.state.value)
