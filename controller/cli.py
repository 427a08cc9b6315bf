"""The ``chipcell`` command.

Control a running station through its control API (see :mod:`controller.api`)::

    chipcell status [--json] [--watch]
    chipcell start | hold | unhold | suspend | unsuspend | stop | abort | clear | reset
    chipcell mode produce | maintenance | manual
        common options: --host H --port P --token T, or --config station.toml ([api] table);
        defaults: $CHIPCELL_API_HOST or 127.0.0.1, $CHIPCELL_API_PORT or 8765, $CHIPCELL_TOKEN

Run things::

    chipcell run --config station.toml --job job.toml [--resume] [--nominal]
                 [--ready READY.json] [--no-api] [--no-progress]    # controller.job.run
    chipcell serve --config station.toml [--recipes DIR] [--job job.toml] [--nominal]
                 [--ready READY.json] [--no-progress]   # the long-running station: job
                                                        # after job, selected in the HMI / API
                                                        # or by SECS PP-SELECT
    chipcell demo [demo options]                                   # controller.demo.command
    chipcell calibrate --config station.toml [options]             # controller.calibration
    chipcell flat-field --config station.toml --camera top [options]
                                                     # controller.flat_field_command
    chipcell version

Exit codes: 0 success; 2 a user error (bad option, bad config or recipe, a refused command,
no API reachable), printed as one line ``chipcell: error: ...``; 1 an internal error (one line;
``--debug`` shows the traceback); 130 interrupted. ``run`` / ``demo`` / ``calibrate`` /
``flat-field`` exit with the code their module returns.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import os
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

from controller.version import software_version

__all__ = ["ApiClient", "ApiError", "UserError", "main"]

DEFAULT_PORT = 8765
CONTROL_COMMANDS = (
    "start",
    "hold",
    "unhold",
    "suspend",
    "unsuspend",
    "stop",
    "abort",
    "clear",
    "reset",
)
_FINAL_STATES = {"Complete", "Stopped", "Aborted"}


class UserError(Exception):
    """An error the user can fix; printed as one line, exit code 2."""


class ApiError(UserError):
    """The control API refused a request or could not be reached. ``.status``: HTTP status
    (0 when unreachable)."""

    def __init__(self, message: str, status: int = 0) -> None:
        super().__init__(message)
        self.status = status


class ApiClient:
    """A small client of the control API (``urllib``; every request has ``timeout`` s)."""

    def __init__(self, host: str, port: int, token: str = "", timeout: float = 5.0) -> None:
        self.base = f"http://{_connect_host(host)}:{port}"
        self.token = token
        self.timeout = timeout

    def _request(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        data = None if body is None else json.dumps(body).encode("utf-8")
        headers = {"Content-Type": "application/json"} if data is not None else {}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        req = urllib.request.Request(self.base + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                return json.loads(resp.read().decode("utf-8"))
        except urllib.error.HTTPError as exc:
            try:
                doc = json.loads(exc.read().decode("utf-8"))
                message = str(doc.get("error", exc.reason))
            except (ValueError, AttributeError):
                message = str(exc.reason)
            finally:
                exc.close()
            raise ApiError(message, exc.code) from None
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise ApiError(f"no chipcell control API at {self.base} ({reason})") from None
        except ValueError as exc:
            raise ApiError(f"{self.base}{path}: reply is not JSON ({exc})") from None

    def status(self) -> dict[str, Any]:
        """``GET /status``."""
        doc = self._request("GET", "/status")
        if not isinstance(doc, dict):
            raise ApiError(f"{self.base}/status: reply is not a JSON object")
        return doc

    def command(self, name: str) -> dict[str, Any]:
        """``POST /command``; :class:`ApiError` (status 409) when refused."""
        doc = self._request("POST", "/command", {"command": name})
        return doc if isinstance(doc, dict) else {}

    def mode(self, name: str) -> dict[str, Any]:
        """``POST /mode``."""
        doc = self._request("POST", "/mode", {"mode": name})
        return doc if isinstance(doc, dict) else {}


def _connect_host(host: str) -> str:
    if host in ("0.0.0.0", "", "::"):
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


# ---- argument parsing ----------------------------------------------------------------------


def _add_station_options(p: argparse.ArgumentParser) -> None:
    """--nominal and --ready, for the commands that run jobs on a station."""
    p.add_argument(
        "--nominal",
        action="store_true",
        help="run on nominal geometry without a calibration file (baseline runs only)",
    )
    p.add_argument(
        "--ready",
        help="a running chipcell-sim's ready line (its first stdout line, saved to a file): "
        "use its endpoints as [drivers] and its time scale",
    )


def _add_api_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", help="control API host (default $CHIPCELL_API_HOST or 127.0.0.1)")
    p.add_argument("--port", type=int, help="control API port (default $CHIPCELL_API_PORT or 8765)")
    p.add_argument("--token", help="bearer token (default $CHIPCELL_TOKEN)")
    p.add_argument("--config", help="station.toml to read the [api] table from")
    p.add_argument("--timeout", type=float, default=5.0, help="request timeout, s (default 5)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (for ``--help`` and tests)."""
    parser = argparse.ArgumentParser(
        prog="chipcell", description="chipcell die-attach station controller"
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    parser.add_argument("--version", action="version", version=f"chipcell {software_version()}")
    sub = parser.add_subparsers(dest="cmd", metavar="COMMAND")

    p = sub.add_parser("status", help="show the station state, counters and last faults")
    _add_api_options(p)
    p.add_argument("--json", action="store_true", help="print the raw /status JSON")
    p.add_argument("--watch", action="store_true", help="show a live progress line until done")
    p.add_argument("--interval", type=float, default=1.0, help="--watch period, s (default 1)")

    for name in CONTROL_COMMANDS:
        p = sub.add_parser(name, help=f"send the PackML {name.capitalize()} command")
        _add_api_options(p)

    p = sub.add_parser("mode", help="change the unit mode (in Stopped, Idle or Aborted)")
    p.add_argument("mode", choices=("produce", "maintenance", "manual"))
    _add_api_options(p)

    p = sub.add_parser("run", help="run a job on the station in station.toml")
    p.add_argument("--config", required=True, help="station.toml")
    p.add_argument("--job", required=True, help="job.toml (recipe)")
    p.add_argument("--resume", action="store_true", help="resume the job from its journal")
    _add_station_options(p)
    p.add_argument("--no-api", action="store_true", help="do not serve the control API")
    p.add_argument("--no-progress", action="store_true", help="no live progress line")

    p = sub.add_parser(
        "serve",
        help="serve the station in station.toml job after job (recipes selected and started "
        "in the HMI / API, engineer role, or by SECS/GEM PP-SELECT and START)",
    )
    p.add_argument("--config", required=True, help="station.toml")
    p.add_argument(
        "--recipes",
        help="folder of job.toml recipes to select from (sets [api] recipe_folder, and "
        "[secs] recipes unless station.toml sets it)",
    )
    p.add_argument("--job", help="a job.toml to load at once (started with --start)")
    p.add_argument("--start", action="store_true", help="start the --job at once")
    _add_station_options(p)
    p.add_argument("--no-progress", action="store_true", help="no live progress line")

    sub.add_parser(
        "demo", help="run the simulator demo (options: chipcell demo --help; --serve keeps "
        "the station up for the next recipe)", add_help=False
    )
    sub.add_parser(
        "calibrate",
        help="calibrate the station (options: chipcell calibrate --help)",
        add_help=False,
    )
    sub.add_parser(
        "flat-field",
        help="measure a camera's flat field (options: chipcell flat-field --help)",
        add_help=False,
    )
    sub.add_parser("version", help="print the software version")
    return parser


# ---- subcommands ---------------------------------------------------------------------------


def _client(args: argparse.Namespace, environ: dict[str, str] | os._Environ[str]) -> ApiClient:
    host, port, token = None, None, None
    if args.config:
        from controller.config import load_station_config

        api = load_station_config(args.config).api
        host, port, token = api.host, api.port, api.token
    host = args.host or host or environ.get("CHIPCELL_API_HOST") or "127.0.0.1"
    if args.port is not None:
        port = args.port
    elif port is None:
        env_port = environ.get("CHIPCELL_API_PORT")
        try:
            port = int(env_port) if env_port else DEFAULT_PORT
        except ValueError:
            raise UserError(f"CHIPCELL_API_PORT: not a port number: {env_port!r}") from None
    if not 0 < port <= 65535:
        raise UserError(f"--port: must be 1..65535, got {port}")
    token = args.token if args.token is not None else (token or environ.get("CHIPCELL_TOKEN", ""))
    if args.timeout <= 0:
        raise UserError(f"--timeout: must be > 0, got {args.timeout}")
    return ApiClient(host, port, token or "", timeout=args.timeout)


def _print_status(doc: dict[str, Any], out: Callable[[str], None]) -> None:
    out(f"state: {doc.get('state')}   mode: {doc.get('mode')}")
    legal = doc.get("legal_commands") or []
    out(f"commands: {', '.join(legal) if legal else 'none'}")
    if doc.get("interlocks"):
        out(f"interlocks: {'; '.join(doc['interlocks'])}")
    job = doc.get("job")
    if job:
        out(f"job: {job.get('job_id')} ({job.get('status')})")
    counters = doc.get("counters")
    if counters:
        out(
            f"units: {counters.get('finished', 0)}/{counters.get('planned', 0)} done, "
            f"placed {counters.get('placed', 0)}, skipped {counters.get('skipped_total', 0)}, "
            f"failed {counters.get('failed_total', 0)}, faults {counters.get('faults', 0)}"
        )
    if doc.get("uph") is not None:
        out(f"UPH: {float(doc['uph']):.0f}")
    unit = doc.get("current_unit")
    if unit:
        out(f"current unit: {unit.get('die_id')} -> {unit.get('site_id') or '-'}")
    for fault in doc.get("last_faults") or []:
        source = " ".join(str(fault[k]) for k in ("axis", "die_id", "site_id") if fault.get(k))
        out(
            f"fault: {fault.get('fault_class')} {source} {fault.get('message', '')} "
            f"[{fault.get('action') or '-'}]".replace("  ", " ")
        )


def _cmd_status(args: argparse.Namespace, environ: Any) -> int:
    client = _client(args, environ)
    if not args.watch:
        doc = client.status()
        if args.json:
            print(json.dumps(doc, indent=2, sort_keys=True))
        else:
            _print_status(doc, print)
        return 0
    from controller.progress import Progress, snapshot_from_status

    if args.interval <= 0:
        raise UserError(f"--interval: must be > 0, got {args.interval}")
    progress = Progress(sys.stdout)
    try:
        while True:
            doc = client.status()
            progress.update(snapshot_from_status(doc))
            if doc.get("state") in _FINAL_STATES:
                return 0
            time.sleep(args.interval)
    finally:
        progress.close()


def _cmd_control(args: argparse.Namespace, environ: Any) -> int:
    doc = _client(args, environ).command(args.cmd)
    print(f"{args.cmd.capitalize()} accepted: state {doc.get('state')}")
    return 0


def _cmd_mode(args: argparse.Namespace, environ: Any) -> int:
    doc = _client(args, environ).mode(args.mode)
    print(f"mode {doc.get('mode')} (state {doc.get('state')})")
    return 0


def _import(module: str, what: str) -> Any:
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and (exc.name == module or module.startswith(exc.name + ".")):
            raise UserError(
                f"{what} is not available in this installation ({module} missing)"
            ) from None
        raise


def _exit_code(result: object) -> int:
    if result is None:
        return 0
    if isinstance(result, bool):
        return 0 if result else 1
    if isinstance(result, int):
        return result
    code = getattr(result, "exit_code", 0)
    return int(code) if isinstance(code, int) else 0


def _cmd_run(args: argparse.Namespace, environ: Any) -> int:
    from controller.config import load_station_config
    from controller.job.recipe import load_job

    # check every file completely before anything connects or moves
    config = load_station_config(args.config)
    job = load_job(args.job)
    time_scale = 1.0  # a real machine runs in real time; only a simulator says otherwise
    if args.ready:
        from controller.demo.ready import read_ready, sim_drivers, sim_time_scale

        ready = read_ready(Path(args.ready))
        config = dataclasses.replace(config, drivers=sim_drivers(ready))
        time_scale = sim_time_scale(ready)
    operation = _import("controller.job.run", "chipcell run")
    start_error = getattr(operation, "JobStartError", None)
    try:
        result = operation.run_job(
            config,
            job,
            resume=args.resume,
            nominal=args.nominal,
            time_scale=time_scale,
            api=not args.no_api,
            progress=not args.no_progress,
        )
    except Exception as exc:
        if isinstance(start_error, type) and isinstance(exc, start_error):
            raise UserError(str(exc)) from exc
        raise
    words = [str(getattr(result, k, "") or "") for k in ("status", "message")]
    if any(words):
        print("chipcell run: " + ": ".join(w for w in words if w))
    return _exit_code(result)


def _cmd_serve(args: argparse.Namespace, environ: Any) -> int:
    from controller.config import load_station_config
    from controller.job.recipe import load_job

    config = load_station_config(args.config)
    if args.recipes:
        from controller.config import with_recipe_folder

        try:
            config = with_recipe_folder(config, args.recipes)
        except ValueError as exc:
            raise UserError(f"--recipes: {exc}") from exc
    if args.start and not args.job:
        raise UserError("--start: needs --job")
    first = load_job(args.job) if args.job else None
    time_scale = 1.0
    if args.ready:
        from controller.demo.ready import read_ready, sim_drivers, sim_time_scale

        ready = read_ready(Path(args.ready))
        config = dataclasses.replace(config, drivers=sim_drivers(ready))
        time_scale = sim_time_scale(ready)
    operation = _import("controller.job.run", "chipcell serve")
    try:
        operation.serve_station(config, first=first, start=args.start, nominal=args.nominal,
                                time_scale=time_scale, progress=not args.no_progress)
    except operation.JobStartError as exc:
        raise UserError(str(exc)) from exc
    return 0


def _cmd_delegate(module: str, what: str, argv: Sequence[str]) -> int:
    target = _import(module, what)
    return _exit_code(target.main(list(argv)))


def _user_error_types() -> tuple[type[BaseException], ...]:
    types: list[type[BaseException]] = [UserError, ValueError, TimeoutError, OSError]
    try:
        from drivers.errors import DriverError
    except ImportError:
        pass
    else:
        types.append(DriverError)
    return tuple(types)


def main(argv: Sequence[str] | None = None, environ: Any = None) -> int:
    """Entry point of the ``chipcell`` console script; returns the exit code."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    env = os.environ if environ is None else environ
    debug = "--debug" in args_list
    parser = build_parser()
    # demo and calibrate take their own options: hand everything after the word over
    rest = [a for a in args_list if a != "--debug"]
    delegated = {
        "demo": ("controller.demo.command", "chipcell demo"),
        "calibrate": ("controller.calibration", "chipcell calibrate"),
        "flat-field": ("controller.flat_field_command", "chipcell flat-field"),
    }
    if rest and rest[0] in delegated:
        module, what = delegated[rest[0]]
        return _run_guarded(partial(_cmd_delegate, module, what, rest[1:]), debug)
    args = parser.parse_args(args_list)
    if args.cmd is None:
        parser.print_help()
        return 2
    if args.cmd == "version":
        print(software_version())
        return 0
    handlers: dict[str, Callable[[argparse.Namespace, Any], int]] = {
        "status": _cmd_status,
        "mode": _cmd_mode,
        "run": _cmd_run,
        "serve": _cmd_serve,
        **{name: _cmd_control for name in CONTROL_COMMANDS},
    }
    return _run_guarded(partial(handlers[args.cmd], args, env), debug)


def _run_guarded(fn: Callable[[], int], debug: bool) -> int:
    try:
        return fn()
    except KeyboardInterrupt:
        print("chipcell: interrupted", file=sys.stderr)
        return 130
    except _user_error_types() as exc:
        if debug:
            raise
        print(f"chipcell: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:
        if debug:
            raise
        print(
            f"chipcell: internal error: {type(exc).__name__}: {_one_line(exc)} "
            "(run with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    failures = getattr(exc, "failures", None)
    if isinstance(failures, dict) and failures:
        parts = "; ".join(f"{k}: {' '.join(str(v).split())}" for k, v in failures.items())
        if parts not in text:
            text = f"{text} ({parts})"
    return text


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
