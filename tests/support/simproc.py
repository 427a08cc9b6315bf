"""Run ``chipcell-sim`` as a subprocess for integration tests.

.. code-block:: python

    with SimProcess("--time-scale", "10", truth=True) as sim:
        port = sim.ready["modbus"]["tcp"]["port"]
        sim.control({"cmd": "fault", "kind": "estop", "on": True})
        sim.truth()  # the parsed --truth-out file

The ready line is read with a timeout (:class:`SimStartError` with the stderr tail if the
process exits or stays silent). On exit the process gets SIGTERM, then SIGKILL after
``stop_timeout`` s; its pipes and the control socket are closed and the temp dir removed.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any


class SimStartError(RuntimeError):
    """The sim did not print its ready line (it exited, printed junk, or timed out)."""


def sim_command() -> list[str]:
    """The command that starts the sim (the console script, else ``python -m sim.main``)."""
    exe = shutil.which("chipcell-sim")
    return [exe] if exe else [sys.executable, "-m", "sim.main"]


class SimProcess:
    """One running sim. Use as a context manager, or call :meth:`start` / :meth:`stop`."""

    def __init__(self, *args: str, truth: bool = False, start_timeout: float = 20.0,
                 stop_timeout: float = 10.0, env: dict[str, str] | None = None) -> None:
        self.args = list(args)
        self.start_timeout = start_timeout
        self.stop_timeout = stop_timeout
        self._tmp = Path(tempfile.mkdtemp(prefix="simproc-"))
        self.truth_path: Path | None = self._tmp / "truth.json" if truth else None
        if self.truth_path is not None:
            self.args += ["--truth-out", str(self.truth_path)]
        self._env = env
        self.proc: subprocess.Popen[bytes] | None = None
        self.ready: dict[str, Any] = {}
        self._stderr_chunks: list[bytes] = []
        self._stderr_thread: threading.Thread | None = None
        self.returncode: int | None = None

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> SimProcess:
        env = dict(os.environ if self._env is None else self._env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.proc = subprocess.Popen(
            [*sim_command(), *self.args], stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
        )
        self._stderr_thread = threading.Thread(target=self._drain_stderr, daemon=True,
                                               name="simproc-stderr")
        self._stderr_thread.start()
        try:
            self.ready = self._read_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def _drain_stderr(self) -> None:
        pipe = self._pipe("stderr")
        for chunk in iter(lambda: pipe.read1(4096), b""):
            self._stderr_chunks.append(chunk)

    def _pipe(self, name: str) -> Any:
        pipe = getattr(self.proc, name, None)
        if pipe is None:
            raise RuntimeError(f"the sim process has no {name} pipe (not started?)")
        return pipe

    @property
    def stderr(self) -> str:
        """Everything the sim wrote to stderr so far."""
        return b"".join(self._stderr_chunks).decode(errors="replace")

    def _read_ready(self) -> dict[str, Any]:
        fd = self._pipe("stdout").fileno()
        proc = self.proc
        if proc is None:
            raise RuntimeError("not started")
        deadline = time.monotonic() + self.start_timeout
        data = b""
        while b"\n" not in data:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SimStartError(f"no ready line within {self.start_timeout} s; "
                                    f"stderr: {self.stderr[-2000:]}")
            ready, _, _ = select.select([fd], [], [], min(left, 0.2))
            if ready:
                chunk = os.read(fd, 65536)
                if not chunk:
                    proc.wait(timeout=5)
                    raise SimStartError(f"sim exited ({proc.returncode}) before ready; "
                                        f"stderr: {self.stderr[-2000:]}")
                data += chunk
        line = data.split(b"\n", 1)[0]
        try:
            message = json.loads(line)
        except json.JSONDecodeError as exc:
            raise SimStartError(f"first stdout line is not JSON: {line[:200]!r}") from exc
        if not isinstance(message, dict) or message.get("event") != "ready":
            raise SimStartError(f"first stdout line is not a ready event: {line[:200]!r}")
        return message

    def stop(self) -> int | None:
        """SIGTERM, wait, SIGKILL if needed; returns the exit code. Safe to call twice."""
        if self.proc is not None and self.returncode is None:
            if self.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(timeout=self.stop_timeout)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout=5)
            self.returncode = self.proc.returncode
            if self._stderr_thread is not None:
                self._stderr_thread.join(timeout=5)
            for pipe in (self.proc.stdout, self.proc.stderr):
                if pipe is not None:
                    with contextlib.suppress(OSError):
                        pipe.close()
        shutil.rmtree(self._tmp, ignore_errors=True)
        return self.returncode

    def wait(self, timeout: float) -> int:
        """Wait for the process to exit by itself; returns its exit code."""
        if self.proc is None:
            raise RuntimeError("not started")
        code = self.proc.wait(timeout=timeout)
        self.stop()
        return code

    def __enter__(self) -> SimProcess:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # --- endpoints --------------------------------------------------------------------------
    def control(self, command: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
        """Send one command to the control endpoint (one connection per call); the reply."""
        ep = self.ready["control"]
        with socket.create_connection((ep["host"], ep["port"]), timeout=timeout) as sock:
            sock.sendall(json.dumps(command).encode() + b"\n")
            buffer = b""
            while b"\n" not in buffer:
                chunk = sock.recv(65536)
                if not chunk:
                    raise ConnectionError("control endpoint closed the connection")
                buffer += chunk
        reply: dict[str, Any] = json.loads(buffer.partition(b"\n")[0])
        return reply

    def truth(self) -> dict[str, Any]:
        """The parsed truth file (needs ``truth=True``)."""
        if self.truth_path is None:
            raise ValueError("start the SimProcess with truth=True to get a truth file")
        data: dict[str, Any] = json.loads(self.truth_path.read_text())
        return data
