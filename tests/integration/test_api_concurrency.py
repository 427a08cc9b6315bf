"""The control API of a running ``chipcell run`` (subprocess, against ``chipcell-sim``) under
idle connections and bad input.

- With 50 idle TCP connections open, ``GET /status`` (1000 requests, a new connection each)
  has p99 <= 50 ms
  and a Hold posted meanwhile is accepted within 50 ms; the idle connections are still open
  afterwards (served concurrently, not cut to make room).
- Bad input gets its documented status and changes nothing: malformed JSON, wrong types and
  unknown fields 400, a body over the limit 413, unknown paths 404, wrong methods 405, a
  missing or wrong token 401, a role too low 403. The station goes on: Unhold, and units are
  placed again.
- The read timeout: a connection that sends nothing, or trickles its request head, is closed
  after ``read_timeout_s`` (in-process server, 0.5 s).
"""

from __future__ import annotations

import http.client
import json
import re
import select
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.api import ControlApi
from controller.station.states import StateMachine
from tests.integration.job_support import (
    calibration_for,
    chipcell_run,
    job_data,
    station_data,
    toml_text,
)
from tests.support.simproc import SimProcess

OPERATOR, ENGINEER = "op-token-1", "eng-token-1"


def request(port: int, method: str, path: str, body: bytes | None = None,
            headers: dict[str, str] | None = None) -> tuple[int, dict[str, Any], float]:
    """One request on a new connection: (status, JSON body, seconds)."""
    t0 = time.perf_counter()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        resp = conn.getresponse()
        data = resp.read()
    finally:
        conn.close()
    seconds = time.perf_counter() - t0
    doc = json.loads(data) if data and resp.getheader("content-type", "").startswith(
        "application/json") else {}
    return resp.status, doc, seconds


def post(port: int, path: str, doc: Any, token: str = "") -> tuple[int, dict[str, Any], float]:
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    return request(port, "POST", path, json.dumps(doc).encode(), headers)


@pytest.fixture
def station(tmp_path: Path) -> Iterator[tuple[int, subprocess.Popen[bytes]]]:
    """A calibrated ``chipcell run`` of 16 dies on an ideal sim (no error model: the API is
    under test, not the placement), with role tokens; yields (API port, process)."""
    with SimProcess("--seed", "1", "--time-scale", "10", "--profile", "ideal") as sim:
        calibration_for(1, tmp_path)
        data = station_data(sim.ready)
        data["api"].update(port=0, port_env="", operator_token=OPERATOR,
                           engineer_token=ENGINEER, read_timeout_s=30.0)
        (tmp_path / "station.toml").write_text(toml_text(data))
        (tmp_path / "job.toml").write_text(toml_text(job_data(16)))
        proc = chipcell_run(tmp_path / "station.toml", tmp_path / "job.toml")
        try:
            yield _api_port(proc), proc
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
            if proc.stdout is not None:
                proc.stdout.close()


def _api_port(proc: subprocess.Popen[bytes], timeout: float = 90.0) -> int:
    assert proc.stdout is not None
    fd, buf, end = proc.stdout.fileno(), b"", time.monotonic() + timeout
    while time.monotonic() < end:
        if select.select([fd], [], [], 0.2)[0]:
            chunk = proc.stdout.read1(65536)  # type: ignore[attr-defined]
            if not chunk:
                break
            buf += chunk
            found = re.search(rb"control API on http://127\.0\.0\.1:(\d+)", buf)
            if found:
                return int(found.group(1))
    raise AssertionError(f"chipcell run printed no API address: {buf.decode()[-2000:]}")


def wait_state(port: int, states: set[str], timeout: float) -> dict[str, Any]:
    end = time.monotonic() + timeout
    doc: dict[str, Any] = {}
    while time.monotonic() < end:
        doc = request(port, "GET", "/status")[1]
        if doc.get("state") in states:
            return doc
        time.sleep(0.05)
    raise AssertionError(f"state {doc.get('state')} not in {states} within {timeout} s: "
                         f"faults {doc.get('last_faults')}")


def still_open(sock: socket.socket) -> bool:
    """Whether the server has not closed ``sock`` (nothing to read, or data but no EOF)."""
    if not select.select([sock], [], [], 0)[0]:
        return True
    try:
        return sock.recv(1, socket.MSG_PEEK) != b""
    except OSError:
        return False


@pytest.mark.slow  # a calibrated job on a sim: about 45 s on a loaded machine
def test_status_and_hold_stay_fast_with_50_idle_connections_and_bad_input_is_refused(
        station: tuple[int, subprocess.Popen[bytes]]) -> None:
    port, proc = station
    wait_state(port, {"Execute"}, 90)
    idle = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(50)]
    try:
        times = [request(port, "GET", "/status")[2] for _ in range(1000)]
        code, doc, hold_s = post(port, "/command", {"command": "hold"})  # loopback: operator
        assert (code, doc.get("ok")) == (200, True), (
            doc, [(f["fault_class"], f["message"]) for f in
                  request(port, "GET", "/status")[1]["last_faults"]])
        p50, p99 = np.percentile(times, 50) * 1000, np.percentile(times, 99) * 1000
        print(f"GET /status with 50 idle connections: p50 {p50:.1f} ms, p99 {p99:.1f} ms, "
              f"max {max(times) * 1000:.1f} ms; Hold accepted in {hold_s * 1000:.1f} ms")
        assert p99 <= 50.0, f"p99 {p99:.1f} ms"
        assert hold_s <= 0.050, f"Hold took {hold_s * 1000:.1f} ms"
        assert sum(still_open(s) for s in idle) == 50
    finally:
        for s in idle:
            s.close()
    wait_state(port, {"Held"}, 20)

    json_h = {"Content-Type": "application/json"}
    cases: list[tuple[str, str, bytes | None, dict[str, str], int]] = [
        ("POST", "/command", b"{not json", json_h, 400),
        ("POST", "/command", b'{"command": 5}', json_h, 400),
        ("POST", "/command", b'{"command": ["hold"]}', json_h, 400),
        ("POST", "/command", b'{"command": "unhold", "force": true}', json_h, 400),
        ("POST", "/command", b'"unhold"', json_h, 400),
        ("POST", "/command", b"", json_h, 400),
        ("POST", "/mode", b'{"mode": 3}', {**json_h, "Authorization": f"Bearer {ENGINEER}"},
         400),
        ("POST", "/command", b'{"command": "unhold", "pad": "' + b"x" * 200_000 + b'"}',
         json_h, 413),
        ("GET", "/nowhere", None, {}, 404),
        ("POST", "/status/../command", b'{"command": "unhold"}', json_h, 404),
        ("GET", "/command", None, {}, 405),
        ("PUT", "/status", b"{}", json_h, 405),
        ("DELETE", "/mode", None, {}, 405),
        ("POST", "/command", b'{"command": "unhold"}',
         {**json_h, "Authorization": "Bearer wrong"}, 401),
        ("POST", "/command", b'{"command": "unhold"}',
         {**json_h, "Authorization": "Basic b3A6b3A="}, 401),
        ("POST", "/mode", b'{"mode": "manual"}', json_h, 401),  # engineer token needed
        ("POST", "/mode", b'{"mode": "manual"}',
         {**json_h, "Authorization": f"Bearer {OPERATOR}"}, 403),
        ("POST", "/command", b'{"command": "unhold"}',
         {**json_h, "Origin": "http://evil.example", "Sec-Fetch-Site": "cross-site"}, 403),
        ("POST", "/command", b'{"command": "start"}', json_h, 409),
    ]
    for method, path, body, headers, want in cases:
        code, doc, _ = request(port, method, path, body, headers)
        assert code == want, (method, path, body and body[:60], code, doc)
        assert doc.get("ok") is False and doc.get("error"), doc
        assert "Traceback" not in doc["error"]
    # a declared 10 MB body is refused from its headers
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(b"POST /command HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 10000000\r\n\r\n")
        assert s.recv(4096).startswith(b"HTTP/1.1 413 ")
    doc = wait_state(port, {"Held"}, 1)  # nothing above changed the state
    assert doc["mode"] == "Produce" and proc.poll() is None
    placed = doc["counters"]["placed"]

    code, doc, _ = post(port, "/command", {"command": "unhold"}, token=OPERATOR)
    assert code == 200, doc
    end = time.monotonic() + 60
    while time.monotonic() < end:
        doc = request(port, "GET", "/status")[1]
        if doc["counters"]["placed"] > placed:
            break
        assert doc["state"] not in ("Aborted", "Stopped"), doc["last_faults"]
        time.sleep(0.1)
    assert doc["counters"]["placed"] > placed, (
        f"no unit placed after Unhold: {doc['state']}, faults {doc['last_faults']}")


def test_idle_and_trickling_connections_are_closed_after_the_read_timeout() -> None:
    with ControlApi(StateMachine(), read_timeout_s=0.5) as api:
        idle = socket.create_connection(("127.0.0.1", api.port), timeout=5)
        slow = socket.create_connection(("127.0.0.1", api.port), timeout=5)
        try:
            t0 = time.monotonic()
            closed: dict[str, float] = {}
            for ch in b"GET /status HTTP/1.1\r\nHost: x\r\n":  # never finishes its head
                if "slow" not in closed:
                    try:
                        slow.sendall(bytes([ch]))
                    except OSError:
                        closed["slow"] = time.monotonic() - t0
                for name, s in (("idle", idle), ("slow", slow)):
                    if name not in closed and not still_open(s):
                        closed[name] = time.monotonic() - t0
                if len(closed) == 2:
                    break
                time.sleep(0.1)
            assert set(closed) == {"idle", "slow"}, closed
            assert all(0.4 <= v <= 2.0 for v in closed.values()), closed
            code, doc, _ = request(api.port, "GET", "/status")  # the server is fine
            assert code == 200 and doc["state"] == "Stopped"
        finally:
            idle.close()
            slow.close()
