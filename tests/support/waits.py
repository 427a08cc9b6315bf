"""Small helpers of the integration tests: a free loopback port, a bounded poll, a JSON call."""

from __future__ import annotations

import contextlib
import json
import socket
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from typing import Any


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def until(what: str, probe: Callable[[], Any], ok: Callable[[Any], bool] = bool, *,
          timeout: float, said: Sequence[str] = ()) -> Any:
    """Poll ``probe`` every 0.1 s until ``ok(value)``; AssertionError naming ``what``, the last
    value and the last lines of ``said`` (what the station printed) after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    value: Any = None
    while time.monotonic() < deadline:
        value = probe()
        if ok(value):
            return value
        time.sleep(0.1)
    raise AssertionError(f"{what}: still {value!r} after {timeout} s; station said: "
                         + " | ".join(list(said)[-10:]))


def json_request(url: str, method: str = "POST", body: dict[str, Any] | None = None,
                 token: str | None = None, timeout: float = 10.0) -> tuple[int, dict[str, Any]]:
    """(status, JSON body) of one request; an HTTP error status is returned, not raised."""
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        with contextlib.closing(exc):
            return exc.code, json.loads(exc.read())
