"""The control API server: the FastAPI app on uvicorn, in a thread of the controller process.

:class:`ControlApi` binds its socket in :meth:`ControlApi.start` (so a port in use is an
``OSError`` there, and ``port=0`` gives an ephemeral port), then serves on its own asyncio loop
in the thread ``chipcell-api``: requests are handled concurrently, station calls run in the
thread pool, and an idle or slow client is cut off after ``read_timeout_s``
(:mod:`controller.api.limits`). :meth:`ControlApi.close` ends the streams, stops the server
and joins the thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import uvicorn

from controller.api.app import Backend, build_app
from controller.api.auth import TokenRoles
from controller.api.camera import CameraFeed
from controller.api.events import EventBroker
from controller.api.limits import BodyLimit, timed_protocol
from controller.config import is_loopback
from controller.station.access import StationAccess
from controller.station.states import StateMachine

if TYPE_CHECKING:
    from controller.journal import Journal
    from controller.station.interlocks import Interlocks

__all__ = ["ApiConfigError", "ControlApi", "check_bind"]

log = logging.getLogger(__name__)

StatusFn = Callable[[], Mapping[str, Any]]


class ApiConfigError(ValueError):
    """A bind address / token combination or a limit that is not allowed."""


def check_bind(host: str, token: str | TokenRoles) -> None:
    """Refuse to serve on a non-loopback ``host`` without a token (any role's)."""
    if not host:
        raise ApiConfigError("api.host: must not be empty")
    has = token.any_token if isinstance(token, TokenRoles) else bool(token)
    if not is_loopback(host) and not has:
        raise ApiConfigError(
            f"api.token: required when the control API binds {host!r} (not loopback): set "
            "api.token, api.operator_token or api.engineer_token"
        )


class ControlApi:
    """The control API and HMI for one station.

    ``station`` is the :class:`StationAccess` to serve, or a bare :class:`StateMachine`
    (then one is made with ``journal`` and ``interlocks`` and closed with the server).
    ``token`` is the all-access token; ``operator_token`` / ``engineer_token`` the role
    tokens (:mod:`controller.api.auth`). ``extra_status`` keys are merged into ``/status``
    last. ``job``, ``calibration``, ``camera``, ``recipe_folder``, ``time_scale`` and
    ``place_tolerance`` (mm, deg) feed the HMI's views (:meth:`show_job` points them at a
    new job). ``jobs``: the station's job supervisor (recipe select / start, calibration
    runs: :mod:`controller.api.job_routes`); ``line``: the line adapters it reaches (filled
    as they start; ``"secs"``: the GEM control switch, :mod:`controller.api.gem_routes`).
    ``body_limit`` bytes, ``read_timeout_s`` s.
    """

    def __init__(
        self,
        station: StateMachine | StationAccess,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        token: str = "",
        operator_token: str = "",
        engineer_token: str = "",
        journal: Journal | None = None,
        interlocks: Interlocks | None = None,
        extra_status: StatusFn | None = None,
        job: Any | None = None,
        calibration: Any | None = None,
        camera: CameraFeed | None = None,
        recipe_folder: Path | None = None,
        time_scale: float = 1.0,
        place_tolerance: tuple[float, float] | None = None,
        body_limit: int = 64 * 1024,
        read_timeout_s: float = 5.0,
        camera_fps: float = 8.0,
        jobs: Any | None = None,
        line: dict[str, Any] | None = None,
    ) -> None:
        roles = TokenRoles(token, operator_token, engineer_token)
        check_bind(host, roles)
        if not 0 <= port <= 65535:
            raise ApiConfigError(f"api.port: must be 0..65535, got {port}")
        if not 0 < body_limit <= 64 * 1024 * 1024:
            raise ApiConfigError(f"api.body_limit_bytes: must be 1..67108864, got {body_limit}")
        if not 0 < read_timeout_s <= 600:
            raise ApiConfigError(f"api.read_timeout_s: must be > 0 and <= 600, got "
                                 f"{read_timeout_s}")
        if not 0 < camera_fps <= 60:
            raise ApiConfigError(f"camera_fps: must be > 0 and <= 60, got {camera_fps}")
        self._own_access = isinstance(station, StateMachine)
        if isinstance(station, StateMachine):
            station = StationAccess(station, journal, interlocks)
        self.access = station
        self.machine = station.machine
        extra = (lambda: dict(extra_status())) if extra_status is not None else None
        self.backend = Backend(
            access=station, roles=roles, extra_status=extra, job=job, calibration=calibration,
            camera=camera, recipe_folder=recipe_folder, time_scale=time_scale,
            place_tolerance=place_tolerance, camera_fps=camera_fps, bind_host=host, jobs=jobs,
            line=line if line is not None else {})
        self._host, self._port = host, port
        self._body_limit, self._read_timeout = int(body_limit), float(read_timeout_s)
        self._broker: EventBroker | None = None
        self._server: uvicorn.Server | None = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._bound: tuple[str, int] | None = None

    def show_job(self, job: Any, calibration: Any, camera: CameraFeed | None) -> None:
        """Serve the views of ``job`` (a new job loaded on the station)."""
        b = self.backend
        b.job, b.calibration, b.camera = job, calibration, camera
        b.mark_dirty()

    def show_calibration(self, calibration: Any) -> None:
        """Show ``calibration`` (a new one just saved; a loaded job shows it again when it is
        rebuilt with it)."""
        self.backend.calibration = calibration

    # ---- lifecycle -----------------------------------------------------------------------
    def start(self, timeout: float = 10.0) -> tuple[str, int]:
        """Bind and serve in a thread; return (host, port). ``OSError`` if it cannot bind,
        ``TimeoutError`` if the server is not up within ``timeout`` s."""
        if self._server is not None:
            return self.address
        sock = _bind(self._host, self._port)
        journal = self.access.journal
        broker = EventBroker(self.access, counters=(
            None if journal is None else (lambda: journal.counters().to_dict())))
        app = build_app(self.backend, broker)
        config = uvicorn.Config(
            BodyLimit(app, self._body_limit, self._read_timeout),
            http=timed_protocol(self._read_timeout), ws="none", lifespan="off",
            log_level="warning", access_log=False, timeout_keep_alive=int(
                max(1, round(self._read_timeout))), timeout_graceful_shutdown=2)
        server = uvicorn.Server(config)
        self._sock, self._server, self._broker = sock, server, broker
        self._bound = sock.getsockname()[:2]
        self._app_state = app.state

        def serve() -> None:
            loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            broker.bind(loop)
            try:
                loop.run_until_complete(server.serve(sockets=[sock]))
            except Exception:
                log.exception("control API server failed")
            finally:
                _finish(loop)

        self._thread = threading.Thread(target=serve, name="chipcell-api", daemon=True)
        self._thread.start()
        end = time.monotonic() + timeout
        while not server.started:
            if not self._thread.is_alive():
                self.close()
                raise OSError(f"control API on {self._host}:{self.port} did not start")
            if time.monotonic() > end:
                self.close()
                raise TimeoutError(f"control API not up within {timeout:g} s")
            time.sleep(0.01)
        log.info("control API on %s", self.url)
        return self.address

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) actually bound (the configured port before :meth:`start`)."""
        if self._bound is None:
            return self._host, self._port
        return str(self._bound[0]), int(self._bound[1])

    @property
    def port(self) -> int:
        """The bound port."""
        return self.address[1]

    @property
    def url(self) -> str:
        """``http://host:port`` (IPv6 literals in brackets)."""
        host, port = self.address
        return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"

    def close(self) -> None:
        """End the event streams, stop serving, close the socket, join the thread
        (idempotent)."""
        server, thread, broker, sock = self._server, self._thread, self._broker, self._sock
        self._server = self._thread = self._broker = self._sock = None
        self._bound = None
        if broker is not None:
            broker.close()
            loop = broker._loop
            stopping = getattr(getattr(self, "_app_state", None), "stopping", None)
            if loop is not None and stopping is not None and not loop.is_closed():
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(stopping.set)
        if server is not None:
            server.should_exit = True
        if thread is not None:
            thread.join(10.0)
            if thread.is_alive():
                log.warning("control API thread did not stop within 10 s")
        if sock is not None:
            sock.close()
        self.backend.close()
        if self._own_access:
            self.access.close()

    def __enter__(self) -> ControlApi:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _finish(loop: asyncio.AbstractEventLoop) -> None:
    """Cancel what is left on ``loop`` (streams cut at shutdown), let it unwind, close it."""
    tasks = [t for t in asyncio.all_tasks(loop) if not t.done()]
    for task in tasks:
        task.cancel()
    if tasks:
        loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
    loop.run_until_complete(loop.shutdown_asyncgens())
    loop.close()


def _bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on (host, port); ``OSError`` naming the address otherwise."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                   flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise OSError(f"cannot resolve api.host {host!r}: {exc}") from exc
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(256)
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock
