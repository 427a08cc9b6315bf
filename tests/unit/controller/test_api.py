"""Control API over real HTTP on 127.0.0.1 (ephemeral port): status, commands, 409, token."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.api import ApiConfigError, ControlApi, check_bind
from controller.journal import Journal
from controller.station.interlocks import Interlocks, SafetyInputs
from controller.station.states import Mode, State, StateMachine


def call(
    url: str, path: str, body: dict[str, Any] | None = None, token: str = "", raw: bytes = b""
) -> tuple[int, dict[str, Any]]:
    data = raw or (None if body is None else json.dumps(body).encode())
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(
        url + path, data=data, method="GET" if data is None else "POST", headers=headers
    )
    try:
        with urllib.request.urlopen(req, timeout=5) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        try:
            return exc.code, json.loads(exc.read())
        finally:
            exc.close()


@pytest.fixture
def machine() -> StateMachine:
    return StateMachine()


@pytest.fixture
def api(machine: StateMachine) -> Iterator[ControlApi]:
    with ControlApi(machine) as server:
        yield server


def test_binds_loopback_on_an_ephemeral_port(api: ControlApi) -> None:
    host, port = api.address
    assert host == "127.0.0.1" and port > 0


def test_status_reports_state_mode_and_legal_commands(api: ControlApi) -> None:
    code, doc = call(api.url, "/status")
    assert code == 200
    assert doc["state"] == "Stopped" and doc["mode"] == "Produce"
    assert doc["legal_commands"] == ["Reset", "Abort"]
    assert doc["counters"] is None and doc["last_faults"] == []


def test_command_changes_state_and_refusal_is_409(api: ControlApi, machine: StateMachine) -> None:
    code, doc = call(api.url, "/command", {"command": "reset"})
    assert (code, doc) == (200, {"ok": True, "state": "Resetting"})
    code, doc = call(api.url, "/command", {"command": "Start"})
    assert code == 409 and not doc["ok"]
    assert "Start" in doc["error"] and "Resetting" in doc["error"]
    assert machine.state == State.RESETTING


def test_bad_requests_are_400_or_404(api: ControlApi) -> None:
    assert call(api.url, "/command", {"command": "jump"})[0] == 400
    assert call(api.url, "/command", {"cmd": "hold"})[0] == 400
    assert call(api.url, "/command", raw=b"{not json")[0] == 400
    assert call(api.url, "/command", raw=b"[1, 2]")[0] == 400
    assert call(api.url, "/nothing")[0] == 404
    assert call(api.url, "/nothing", {"a": 1})[0] == 404


def test_mode_change(api: ControlApi, machine: StateMachine) -> None:
    assert call(api.url, "/mode", {"mode": "manual"})[0] == 200
    assert machine.mode == Mode.MANUAL
    assert call(api.url, "/mode", {"mode": "turbo"})[0] == 400
    machine.command("reset")
    code, doc = call(api.url, "/mode", {"mode": "produce"})
    assert code == 409 and "Resetting" in doc["error"]


def test_status_with_journal_interlocks_and_extra(tmp_path: Path, machine: StateMachine) -> None:
    journal = Journal.open(tmp_path / "j.sqlite")
    journal.start_job("J", "d", die_count=24)
    unit = journal.record_unit("W1-R00C00", site_id="S1-00")
    journal.record_fault("vacuum_not_reached", "no vacuum", die_id="W1-R00C00", action="retry 1/2")
    interlocks = Interlocks(machine, lambda: SafetyInputs(door_open=True), debounce_s=0.0)
    interlocks.poll()
    try:
        with ControlApi(
            machine, journal=journal, interlocks=interlocks, extra_status=lambda: {"uph": 321.0}
        ) as server:
            code, doc = call(server.url, "/status")
    finally:
        interlocks.close()
        journal.close()
    assert code == 200
    assert doc["job"]["job_id"] == "J" and doc["counters"]["planned"] == 24
    assert doc["current_unit"]["unit_id"] == unit
    assert doc["last_faults"][0]["fault_class"] == "vacuum_not_reached"
    assert doc["interlocks"] == ["door open"]
    assert doc["legal_commands"] == ["Reset", "Abort"]
    assert doc["allowed_commands"] == ["Abort"]  # no Reset with the door open
    assert doc["uph"] == 321.0


def test_token_is_required_when_set(machine: StateMachine) -> None:
    with ControlApi(machine, token="s3cret") as server:
        assert call(server.url, "/status")[0] == 401
        assert call(server.url, "/status", token="wrong")[0] == 401
        assert call(server.url, "/command", {"command": "reset"})[0] == 401
        assert machine.state == State.STOPPED
        assert call(server.url, "/status", token="s3cret")[0] == 200


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.20", "::", "station.local"])
def test_non_loopback_bind_needs_a_token(host: str, machine: StateMachine) -> None:
    with pytest.raises(ApiConfigError, match=r"api\.token: required"):
        check_bind(host, "")
    with pytest.raises(ApiConfigError):
        ControlApi(machine, host=host)  # refused before binding anything
    check_bind(host, "tok")  # with a token it is allowed


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "127.0.0.5"])
def test_loopback_needs_no_token(host: str) -> None:
    check_bind(host, "")


def test_close_is_idempotent(machine: StateMachine) -> None:
    server = ControlApi(machine)
    server.start()
    url = server.url
    server.close()
    server.close()
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(url + "/status", timeout=2)
