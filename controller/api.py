"""Control API: HTTP/JSON on a loopback port (``http.server`` in a thread).

Endpoints (JSON bodies, ``Content-Type: application/json``):

- ``GET /status`` -> 200 ``{"state", "mode", "since", "legal_commands" (by the state table
  and mode), "allowed_commands" (also passing the interlock guards), "interlocks",
  "job", "counters", "uph", "current_unit", "last_faults", "software_version", ...}``
  (job fields only when a journal with a current job is attached; ``extra_status`` keys
  merged last).
- ``POST /command`` ``{"command": "hold"}`` (any case; Reset, Start, Hold, Unhold, Suspend,
  Unsuspend, Stop, Abort, Clear) -> 200 ``{"ok": true, "state": "Holding"}``; a command the
  state model refuses -> 409 ``{"ok": false, "error": "<message naming state and command>",
  "state": ...}``; an unknown command or bad JSON -> 400.
- ``POST /mode`` ``{"mode": "manual"}`` -> 200, or 409 when the state does not allow it.

Security: binds ``127.0.0.1`` by default. Binding any non-loopback address needs a token
(:func:`check_bind` raises :class:`ApiConfigError` before anything is bound). When a token is
set, every request must carry ``Authorization: Bearer <token>`` (else 401).

Requests are served one at a time in one thread (``chipcell-api``); :meth:`ControlApi.close`
stops and joins it.
"""

from __future__ import annotations

import hmac
import json
import logging
import threading
from collections.abc import Callable, Mapping
from http.server import BaseHTTPRequestHandler, HTTPServer
from types import TracebackType
from typing import TYPE_CHECKING, Any

from controller.config import is_loopback
from controller.station.access import journal_status
from controller.station.states import Command, CommandRefused, Mode, StateMachine
from controller.version import software_version

if TYPE_CHECKING:
    from controller.journal import Journal
    from controller.station.interlocks import Interlocks

__all__ = ["ApiConfigError", "ControlApi", "check_bind", "journal_status"]

log = logging.getLogger(__name__)

_MAX_BODY = 64 * 1024


class ApiConfigError(ValueError):
    """A bind address / token combination that is not allowed (non-loopback without token)."""


def check_bind(host: str, token: str) -> None:
    """Refuse to serve on a non-loopback ``host`` without a ``token``."""
    if not host:
        raise ApiConfigError("api.host: must not be empty")
    if not is_loopback(host) and not token:
        raise ApiConfigError(
            f"api.token: required when the control API binds {host!r} (not loopback)"
        )


StatusFn = Callable[[], Mapping[str, Any]]


class ControlApi:
    """The control API server for one :class:`StateMachine`.

    ``journal`` (optional) adds job, counters, UPH, current unit and last faults to
    ``/status``; ``interlocks`` (optional) their active conditions; ``extra_status`` (optional)
    a function whose keys are merged last (e.g. the live UPH of the operation loop).
    ``port=0`` picks an ephemeral port; read it from :attr:`port` after :meth:`start`.
    """

    def __init__(
        self,
        machine: StateMachine,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        token: str = "",
        journal: Journal | None = None,
        interlocks: Interlocks | None = None,
        extra_status: StatusFn | None = None,
    ) -> None:
        check_bind(host, token)
        if not 0 <= port <= 65535:
            raise ApiConfigError(f"api.port: must be 0..65535, got {port}")
        self.machine = machine
        self.journal = journal
        self.interlocks = interlocks
        self.extra_status = extra_status
        self._host = host
        self._port = port
        self._token = token
        self._server: HTTPServer | None = None
        self._thread: threading.Thread | None = None

    # ---- lifecycle -----------------------------------------------------------------------

    def start(self) -> tuple[str, int]:
        """Bind and serve in a thread; return (host, port). ``OSError`` if it cannot bind."""
        if self._server is not None:
            return self.address
        server = HTTPServer((self._host, self._port), _make_handler(self))
        server.timeout = 1.0
        self._server = server
        self._thread = threading.Thread(
            target=server.serve_forever, kwargs={"poll_interval": 0.1}, name="chipcell-api"
        )
        self._thread.daemon = True
        self._thread.start()
        log.info("control API on http://%s:%d", *self.address)
        return self.address

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) actually bound (port 0 before :meth:`start`)."""
        if self._server is None:
            return self._host, self._port
        host, port = self._server.server_address[:2]
        return str(host), int(port)

    @property
    def port(self) -> int:
        """The bound port."""
        return self.address[1]

    @property
    def url(self) -> str:
        """``http://host:port``."""
        host, port = self.address
        return f"http://{host}:{port}"

    def close(self) -> None:
        """Stop serving, close the socket and join the thread (idempotent)."""
        server, thread = self._server, self._thread
        self._server = self._thread = None
        if server is not None:
            server.shutdown()
            server.server_close()
        if thread is not None:
            thread.join(5.0)

    def __enter__(self) -> ControlApi:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ---- request logic (independent of HTTP, used by the handler) ------------------------

    def authorized(self, header: str | None) -> bool:
        """Whether an ``Authorization`` header value passes (always, with no token set)."""
        if not self._token:
            return True
        if not header or not header.startswith("Bearer "):
            return False
        return hmac.compare_digest(header[len("Bearer ") :].strip(), self._token)

    def status(self) -> dict[str, Any]:
        """The ``/status`` document."""
        state, mode = self.machine.snapshot()
        out: dict[str, Any] = {
            "state": state.value,
            "mode": mode.value,
            "since": self.machine.since,
            "legal_commands": [c.value for c in self.machine.legal_commands()],
            "allowed_commands": [c.value for c in Command if self.machine.can(c)],
            "interlocks": [] if self.interlocks is None else self.interlocks.describe(),
            "software_version": software_version(),
            "job": None,
            "counters": None,
            "uph": None,
            "current_unit": None,
            "last_faults": [],
        }
        if self.journal is not None:
            try:
                out.update(journal_status(self.journal))
            except Exception as exc:  # no current job yet, or a closed journal
                log.debug("status without journal: %s", exc)
        if self.extra_status is not None:
            out.update(self.extra_status())
        return out

    def do_command(self, body: Mapping[str, Any]) -> tuple[int, dict[str, Any]]:
        """Apply ``{"command": ...}``; (HTTP status, reply document)."""
        name = body.get("command")
        if not isinstance(name, str):
            return 400, {"ok": False, "error": 'body must be {"command": "<name>"}'}
        try:
            state = self.machine.command(name, reason="api")
        except CommandRefused as exc:
            code = 400 if exc.command is None else 409
            return code, {"ok": False, "error": str(exc), "state": self.machine.state.value}
        return 200, {"ok": True, "state": state.value}

    def do_mode(self, body: Mapping[str, Any]) -> tuple[int, dict[str, Any]]:
        """Apply ``{"mode": ...}``; (HTTP status, reply document)."""
        name = body.get("mode")
        if not isinstance(name, str):
            return 400, {"ok": False, "error": 'body must be {"mode": "<name>"}'}
        try:
            mode = Mode.parse(name)
        except ValueError as exc:
            return 400, {"ok": False, "error": str(exc)}
        try:
            self.machine.set_mode(mode, reason="api")
        except CommandRefused as exc:
            return 409, {"ok": False, "error": str(exc), "mode": self.machine.mode.value}
        return 200, {"ok": True, "mode": mode.value, "state": self.machine.state.value}


def _make_handler(api: ControlApi) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "chipcell-api"
        timeout = 5.0

        def log_message(self, format: str, *args: Any) -> None:
            log.debug("api %s - %s", self.address_string(), format % args)

        def _reply(self, code: int, doc: Mapping[str, Any]) -> None:
            data = json.dumps(doc).encode("utf-8")
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def _check_auth(self) -> bool:
            if api.authorized(self.headers.get("Authorization")):
                return True
            self._reply(401, {"ok": False, "error": "missing or wrong bearer token"})
            return False

        def do_GET(self) -> None:
            if not self._check_auth():
                return
            if self.path.split("?")[0] in ("/status", "/"):
                try:
                    self._reply(200, api.status())
                except Exception as exc:
                    log.exception("status failed")
                    self._reply(500, {"ok": False, "error": f"{type(exc).__name__}: {exc}"})
                return
            self._reply(404, {"ok": False, "error": f"no such endpoint {self.path}"})

        def do_POST(self) -> None:
            if not self._check_auth():
                return
            route = self.path.split("?")[0]
            if route not in ("/command", "/mode"):
                self._reply(404, {"ok": False, "error": f"no such endpoint {self.path}"})
                return
            try:
                length = int(self.headers.get("Content-Length") or 0)
            except ValueError:
                length = -1
            if not 0 < length <= _MAX_BODY:
                self._reply(400, {"ok": False, "error": "a JSON body (<= 64 KiB) is required"})
                return
            try:
                body = json.loads(self.rfile.read(length).decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                self._reply(400, {"ok": False, "error": f"body is not JSON: {exc}"})
                return
            if not isinstance(body, dict):
                self._reply(400, {"ok": False, "error": "body must be a JSON object"})
                return
            code, doc = api.do_command(body) if route == "/command" else api.do_mode(body)
            self._reply(code, doc)

    return Handler
