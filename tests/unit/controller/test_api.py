"""Control API over real HTTP on 127.0.0.1 (ephemeral port): the first version's contract
(status, commands, 409, token), and the ASGI server's additions: 413, 405, typed 400s,
/openapi.json, token roles, the same-origin rule, the event stream, fault acknowledge, the
camera views and the read models."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from controller.api import ApiConfigError, CameraFeed, ControlApi, check_bind
from controller.api.auth import AccessDenied, Role, TokenRoles, check_same_origin
from controller.api.views import A2, quality, xbar_chart
from controller.cycle.model import DieTarget, Pose, SiteTarget, UnitState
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


# ---- the first version's contract ----------------------------------------------------------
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


def test_bad_requests_are_400_404_405_naming_the_problem(api: ControlApi) -> None:
    code, doc = call(api.url, "/command", {"command": "jump"})
    assert code == 400 and "unknown command 'jump'" in doc["error"]
    code, doc = call(api.url, "/command", {"cmd": "hold"})
    assert code == 400 and "command: Field required" in doc["error"]
    assert "cmd: Extra inputs are not permitted" in doc["error"]
    code, doc = call(api.url, "/command", {"command": 7})
    assert code == 400 and doc["error"].startswith("command:")
    code, doc = call(api.url, "/command", raw=b"{not json")
    assert code == 400 and "not valid JSON" in doc["error"]
    code, doc = call(api.url, "/command", raw=b"[1, 2]")
    assert code == 400 and doc == {"ok": False, "error": "body must be a JSON object"}
    code, doc = call(api.url, "/nothing")
    assert (code, doc["error"]) == (404, "no such endpoint /nothing")
    assert call(api.url, "/nothing", {"a": 1})[0] == 404
    with httpx.Client(base_url=api.url, timeout=5) as client:
        reply = client.get("/command")
        assert reply.status_code == 405 and "GET not allowed" in reply.json()["error"]
        assert client.delete("/status").status_code == 405


def test_body_over_the_limit_is_413(machine: StateMachine) -> None:
    with ControlApi(machine, body_limit=1024) as server, \
            httpx.Client(base_url=server.url, timeout=5) as client:
        big = json.dumps({"command": "reset", "pad": "x" * 5000})
        reply = client.post("/command", content=big,
                            headers={"Content-Type": "application/json"})
        assert reply.status_code == 413 and "limit of 1024 bytes" in reply.json()["error"]

        def chunks() -> Iterator[bytes]:  # no Content-Length: counted while read
            for _ in range(8):
                yield b" " * 512

        reply = client.post("/command", content=chunks(),
                            headers={"Content-Type": "application/json"})
        assert reply.status_code == 413
    assert machine.state == State.STOPPED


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
    check_bind(host, TokenRoles(operator_token="op"))  # a role token is enough


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "127.0.0.5"])
def test_loopback_needs_no_token(host: str) -> None:
    check_bind(host, "")


def test_bad_limits_are_refused(machine: StateMachine) -> None:
    with pytest.raises(ApiConfigError, match=r"api\.body_limit_bytes"):
        ControlApi(machine, body_limit=0)
    with pytest.raises(ApiConfigError, match=r"api\.read_timeout_s"):
        ControlApi(machine, read_timeout_s=0)


def test_close_is_idempotent(machine: StateMachine) -> None:
    server = ControlApi(machine)
    server.start()
    url = server.url
    server.close()
    server.close()
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(url + "/status", timeout=2)


def test_port_in_use_is_an_oserror(machine: StateMachine, api: ControlApi) -> None:
    with pytest.raises(OSError):
        ControlApi(machine, port=api.port).start()


# ---- OpenAPI, roles, same origin --------------------------------------------------------------
def test_openapi_document_lists_the_endpoints(api: ControlApi) -> None:
    code, doc = call(api.url, "/openapi.json")
    assert code == 200 and doc["openapi"].startswith("3.")
    paths = doc["paths"]
    for path in ("/status", "/command", "/mode", "/events", "/faults", "/production",
                 "/quality", "/wafer", "/calibration", "/recipes", "/vision"):
        assert path in paths, path
    schema = paths["/command"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert schema["$ref"].endswith("/CommandRequest")
    assert "409" in paths["/command"]["post"]["responses"]


def test_role_of_a_request() -> None:
    roles = TokenRoles(operator_token="op", engineer_token="eng")
    assert roles.role_of("Bearer eng", "10.0.0.5") == Role.ENGINEER
    assert roles.role_of("Bearer op", "10.0.0.5") == Role.OPERATOR
    assert roles.role_of(None, "127.0.0.1") == Role.OPERATOR  # engineer is protected
    assert TokenRoles().role_of(None, "::1") == Role.ENGINEER  # nothing protected
    for header, client in (("Bearer nope", "127.0.0.1"), (None, "10.0.0.5"),
                           ("Basic b3A=", "127.0.0.1"), ("Bearer ", "127.0.0.1")):
        with pytest.raises(AccessDenied) as info:
            roles.role_of(header, client)
        assert info.value.status == 401
    with pytest.raises(AccessDenied):
        TokenRoles(token="all").role_of(None, "127.0.0.1")  # the all-access token: always


def test_operator_and_engineer_tokens(machine: StateMachine) -> None:
    with ControlApi(machine, operator_token="op", engineer_token="eng") as server:
        code, doc = call(server.url, "/mode", {"mode": "manual"}, token="op")
        assert code == 403 and "engineer role" in doc["error"]
        code, doc = call(server.url, "/mode", {"mode": "manual"})  # loopback, no token
        assert code == 401 and "engineer role" in doc["error"]
        assert machine.mode == Mode.PRODUCE
        assert call(server.url, "/mode", {"mode": "manual"}, token="eng")[0] == 200
        assert call(server.url, "/command", {"command": "reset"})[0] == 200  # loopback operator
        assert call(server.url, "/command", {"command": "stop"}, token="op")[0] == 200
        assert call(server.url, "/command", {"command": "abort"}, token="bad")[0] == 401
        assert call(server.url, "/whoami", token="op")[1]["role"] == "operator"
    assert machine.mode == Mode.MANUAL and machine.state == State.STOPPING


def test_same_origin_rule() -> None:
    check_same_origin({}, has_token=False)  # a non-browser client
    check_same_origin({"origin": "http://127.0.0.1:8765", "host": "127.0.0.1:8765",
                       "sec-fetch-site": "same-origin"}, has_token=False)
    check_same_origin({"origin": "http://evil.example", "host": "127.0.0.1:8765"},
                      has_token=True)  # a bearer token is never sent by a page on its own
    check_same_origin({"host": "[::1]:8765"}, has_token=False)
    check_same_origin({"host": "station.local:8765"}, has_token=False, bind_host="station.local")
    for headers in ({"origin": "http://evil.example", "host": "127.0.0.1:8765"},
                    {"sec-fetch-site": "cross-site"}, {"sec-fetch-site": "same-site"},
                    # DNS rebinding: a page of evil.example resolved to 127.0.0.1
                    {"origin": "http://evil.example:8765", "host": "evil.example:8765",
                     "sec-fetch-site": "same-origin"}):
        with pytest.raises(AccessDenied) as info:
            check_same_origin(headers, has_token=False)
        assert info.value.status == 403


def test_cross_site_post_is_refused_and_changes_nothing(api: ControlApi,
                                                        machine: StateMachine) -> None:
    with httpx.Client(base_url=api.url, timeout=5) as client:
        reply = client.post("/command", json={"command": "reset"},
                            headers={"Origin": "http://evil.example",
                                     "Sec-Fetch-Site": "cross-site"})
        assert reply.status_code == 403 and "cross-site" in reply.json()["error"]
        assert machine.state == State.STOPPED
        reply = client.post("/command", json={"command": "reset"},
                            headers={"Origin": api.url, "Sec-Fetch-Site": "same-origin"})
        assert reply.status_code == 200
        assert client.get("/status", headers={"Origin": "http://evil.example"}).status_code \
            == 200  # reading is not a change (and no CORS header lets the page read it)
        assert "access-control-allow-origin" not in client.get("/status").headers


# ---- events, faults, read models --------------------------------------------------------------
def test_event_stream_sends_status_then_transitions(api: ControlApi,
                                                    machine: StateMachine) -> None:
    with httpx.Client(base_url=api.url, timeout=5) as client, \
            client.stream("GET", "/events") as stream:
        assert stream.headers["content-type"].startswith("text/event-stream")
        lines = stream.iter_lines()
        seen: list[dict[str, Any]] = []
        kinds: list[str] = []
        for line in lines:
            if line.startswith("event: "):
                kinds.append(line[7:])
            elif line.startswith("data: "):
                seen.append(json.loads(line[6:]))
                if kinds[-1] == "status":
                    machine.command("reset", reason="test")
                if kinds[-1] == "state":
                    break
    assert kinds == ["status", "state"]
    assert seen[0]["data"]["state"] == "Stopped"
    since = seen[1]["data"].pop("since")  # the target state's since: a status doc older
    assert since >= seen[0]["data"]["since"]  # than it is stale (the HMI drops it)
    assert seen[1]["data"] == {"source": "Stopped", "target": "Resetting", "cause": "Reset",
                               "mode": "Produce", "reason": "test"}


def test_faults_are_listed_and_acknowledged(tmp_path: Path, machine: StateMachine) -> None:
    with Journal.open(tmp_path / "j.sqlite") as journal:
        journal.start_job("J", "d", die_count=4)
        journal.record_fault("die_not_found", "no die", die_id="W1-R00C02", site_id="S1-02",
                             action="skip_unit")
        with ControlApi(machine, journal=journal) as server:
            code, doc = call(server.url, "/faults")
            assert code == 200 and len(doc["active"]) == 1 and doc["past"] == []
            fault = doc["active"][0]
            assert (fault["fault_class"], fault["die_id"], fault["site_id"], fault["action"]) \
                == ("die_not_found", "W1-R00C02", "S1-02", "skip_unit")
            fid = fault["fault_id"]
            assert call(server.url, f"/faults/{fid}/ack", {})[0] == 200
            assert call(server.url, f"/faults/{fid}/ack", {})[0] == 409
            assert call(server.url, "/faults/999/ack", {})[0] == 404
            assert call(server.url, "/faults/x/ack", {})[0] == 400
            code, doc = call(server.url, "/faults")
            assert doc["active"] == [] and doc["past"][0]["acknowledged_by"] == "engineer"
        assert [e.ref for e in journal.events("fault_ack")] == [str(fid)]


def test_xbar_chart_limits() -> None:
    values = [1.0, 2.0, 3.0, 4.0, 3.0, 4.0, 5.0, 6.0]  # means 2.5, 4.5; ranges 3, 3
    chart = xbar_chart(values, "x", "um", subgroup=4)
    assert chart["means"] == [2.5, 4.5] and chart["centre"] == 3.5
    assert chart["ucl"] == pytest.approx(3.5 + A2[4] * 3.0)
    assert chart["lcl"] == pytest.approx(3.5 - A2[4] * 3.0)
    assert xbar_chart(values[:6], "x", "um", subgroup=4)["ucl"] is None  # one subgroup


def test_quality_from_post_place_offsets(tmp_path: Path) -> None:
    with Journal.open(tmp_path / "j.sqlite") as journal:
        journal.start_job("J", "d", die_count=2)
        for i, dx in enumerate((0.0001, -0.0002)):
            unit = journal.record_unit(f"W1-R00C0{i}", site_id=f"S1-0{i}")
            journal.update_unit(unit, post_dx_mm=dx, post_dy_mm=0.0, post_dtheta_deg=0.01,
                                result="placed")
        journal.record_unit("W1-R00C05", result="missing")  # not placed: not a point
        doc = quality(journal, 0.02, 0.2)
    assert [round(p["dx_um"], 6) for p in doc["points"]] == [0.1, -0.2]
    assert doc["tolerance_um"] == 20.0


# ---- camera views ----------------------------------------------------------------------------
class _Cal:
    """Identity-like calibration: 5 um pixels, image y down = machine -y, camera at the head."""

    def head_for_camera_at(self, x: float, y: float) -> tuple[float, float]:
        return x, y

    def top_pixel(self, x: float, y: float, hx: float, hy: float) -> tuple[float, float]:
        return 399.5 + (x - hx) / 0.005, 399.5 - (y - hy) / 0.005

    def top_angle(self, image_angle: float) -> float:
        return image_angle

    def bottom_pixel(self, x: float, y: float) -> tuple[float, float]:
        return 319.5 + (x - 150.0) / 0.005, 319.5 + (y - 20.0) / 0.005

    def bottom_angle(self, image_angle: float) -> float:
        return -image_angle


def _unit() -> UnitState:
    return UnitState(DieTarget("W1-R00C00", 0, 0, 60.0, 140.0),
                     SiteTarget("S1-00", 1, 0, 200.0, 120.0), unit_id=1)


def test_camera_feed_maps_results_to_pixels_and_draws_them() -> None:
    feed = CameraFeed(_Cal(), (180.0, 180.0), bottom_axis=(150.0, 20.0), clock=lambda: 1000.0)
    assert feed.snapshot("top") is None
    image = np.full((800, 800), 40, np.uint8)
    feed.frame("top", "locate_die", image)
    unit = _unit()
    unit.die_pose, unit.score = Pose(60.010, 139.995, 1.5), 0.97
    feed.step_done(unit, "locate_die", 0.1)
    top = feed.vision()["top"]
    assert top["seq"] == 1 and top["grab_time"] == 1000.0
    v = top["vision"]
    assert (v["kind"], v["die_id"], v["score"]) == ("die", "W1-R00C00", 0.97)
    assert v["u"] == pytest.approx(401.5) and v["v"] == pytest.approx(400.5)
    assert v["angle"] == pytest.approx(1.5)
    snap = feed.snapshot("top")
    assert snap is not None and snap.seq == 1
    drawn = cv2.imdecode(np.frombuffer(snap.jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert drawn.shape == (800, 800, 3)
    edge = drawn[400, 401 - 90 - 2:401 - 90 + 3]  # the outline's left side, green
    assert (edge[:, 1].astype(int) - edge[:, 2].astype(int)).max() > 80
    unit.nozzle_offset, unit.nozzle_measured, unit.pick_theta = (0.010, 0.0, 0.2), True, 0.0
    feed.frame("bottom", "measure_on_nozzle", np.full((640, 640), 50, np.uint8))
    feed.step_done(unit, "move_to_site", 0.1)
    b = feed.vision()["bottom"]["vision"]
    assert b["nozzle"]["dx_um"] == pytest.approx(10.0) and b["u"] == pytest.approx(321.5)


def test_camera_endpoints(machine: StateMachine) -> None:
    feed = CameraFeed(_Cal(), (180.0, 180.0))
    with ControlApi(machine, camera=feed) as server, \
            httpx.Client(base_url=server.url, timeout=5) as client:
        assert client.get("/camera/top.jpg").status_code == 204
        assert client.get("/camera/left.jpg").status_code == 404
        feed.frame("top", "locate_site", np.full((800, 800), 90, np.uint8))
        reply = client.get("/camera/top.jpg")
        assert reply.status_code == 200 and reply.headers["content-type"] == "image/jpeg"
        assert reply.headers["x-frame-seq"] == "1" and reply.content[:2] == b"\xff\xd8"
        again = client.get("/camera/top.jpg", headers={"If-None-Match": reply.headers["etag"]})
        assert again.status_code == 304
        with client.stream("GET", "/camera/top.mjpg") as stream:
            assert stream.headers["content-type"].startswith("multipart/x-mixed-replace")
            data = b""
            for chunk in stream.iter_bytes():
                data += chunk
                if data.count(b"--frame") >= 2:
                    break
        assert data.startswith(b"--frame\r\nContent-Type: image/jpeg")
        assert client.get("/vision").json()["cameras"]["top"]["seq"] == 1


def test_production_yield_and_oee_note(tmp_path: Path) -> None:
    from controller.api.views import production

    with Journal.open(tmp_path / "j.sqlite") as journal:
        journal.start_job("J", "d", die_count=4)
        for i, result in enumerate(("placed", "placed", "placed", "missing")):
            journal.record_unit(f"W1-R00C0{i}", result=result)
        doc = production(journal, time_scale=10.0)
    assert doc["counters"]["placed"] == 3 and doc["yield_pct"] == pytest.approx(75.0)
    assert doc["time_scale"] == 10.0
    assert doc["oee"] is None and "planned production time" in doc["oee_note"]
