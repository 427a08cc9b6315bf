"""Start ``chipcell-sim`` as a subprocess and read its ready line (for ``chipcell demo``).

The controller never imports the simulator: it starts the console script (or
``python -m sim.main`` when the script is not on PATH) and talks to it over its wires.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any


class SimLaunchError(RuntimeError):
    """The simulator did not start (it exited or printed no ready line in time)."""


class SimSubprocess:
    """A running ``chipcell-sim``; ``ready`` is its parsed ready line. Close to stop it."""

    def __init__(self, args: list[str], start_timeout: float = 30.0,
                 log_path: Path | None = None) -> None:
        exe = shutil.which("chipcell-sim")
        cmd = [exe] if exe else [sys.executable, "-m", "sim.main"]
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self._log = open(log_path, "wb") if log_path else None  # noqa: SIM115 (closed in close)
        self.proc = subprocess.Popen(
            [*cmd, *args], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=self._log if self._log else subprocess.DEVNULL, env=env,
        )
        self._drain: threading.Thread | None = None
        try:
            self.ready = self._read_ready(start_timeout)
        except BaseException:
            self.close()
            raise

    def _read_ready(self, timeout: float) -> dict[str, Any]:
        stdout = self.proc.stdout
        if stdout is None:
            raise SimLaunchError("no stdout pipe")
        fd = stdout.fileno()
        deadline = time.monotonic() + timeout
        data = b""
        while b"\n" not in data:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SimLaunchError(f"chipcell-sim printed no ready line within {timeout} s")
            readable, _, _ = select.select([fd], [], [], min(left, 0.2))
            if readable:
                chunk = os.read(fd, 65536)
                if not chunk:
                    code = self.proc.wait(timeout=5)
                    raise SimLaunchError(f"chipcell-sim exited with {code} before it was ready")
                data += chunk
        line = data.split(b"\n", 1)[0]
        try:
            ready: dict[str, Any] = json.loads(line)
        except json.JSONDecodeError as exc:
            raise SimLaunchError(f"chipcell-sim ready line is not JSON: {line[:200]!r}") from exc
        if ready.get("event") != "ready":
            raise SimLaunchError(f"chipcell-sim first line is not a ready event: {ready}")
        # keep reading stdout so the sim never blocks on a full pipe
        self._drain = threading.Thread(target=self._drain_stdout, daemon=True,
                                       name="chipcell-sim-stdout")
        self._drain.start()
        return ready

    def _drain_stdout(self) -> None:
        stdout = self.proc.stdout
        if stdout is None:
            return
        for _ in iter(lambda: stdout.read(4096), b""):
            pass

    def close(self, timeout: float = 10.0) -> int | None:
        """SIGTERM, wait, SIGKILL if it does not exit; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if self._drain is not None:
            self._drain.join(2.0)
        if self._log is not None:
            self._log.close()
        return self.proc.returncode

    def __enter__(self) -> SimSubprocess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
