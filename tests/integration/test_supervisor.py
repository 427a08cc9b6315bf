"""A station that runs job after job (``serve_station`` in a thread, ``chipcell-sim`` at 10x),
driven through its public interfaces: the control API with role tokens, and a secsgem host.

- no job is loaded at first: Reset is refused (409, "no recipe selected");
- ``POST /job/start`` of recipe A with the operator token is refused (403), with the engineer
  token it runs A to Complete; A again is refused (409: the journal holds it complete);
- a calibration run from the API (202) in Complete, with Reset refused while it runs; its
  result (new creation time, residuals) is shown by ``GET /calibration``;
- the host's PP-SELECT of recipe B in Complete: HCACK 0; START: HCACK 0, B runs; while it
  runs a PP-SELECT (HCACK 2) is refused; JobStarted and JobComplete name B, JobComplete with
  B's own placed count; the journal holds both jobs complete.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from controller.line.secs import stop_secsgem_threads
from controller.line.secs_config import SecsConfig
from controller.line.secs_model import CE, DV
from tests.integration.job_support import (
    TIME_SCALE,
    calibration_for,
    job_data,
    journal_rows,
    served_station,
    station_config,
    toml_text,
)
from tests.integration.test_secs_gem import Host
from tests.support import waits
from tests.support.simproc import SimProcess
from tests.support.waits import free_port, json_request

ENGINEER, OPERATOR = "eng-token", "op-token"
WAIT_S = 120.0


def recipes(folder: Path) -> Path:
    """Recipe A: 2 dies from row 0 onto the strip's first sites. Recipe B: 2 dies more,
    leaving row 0's first dies (A picked them; teach and reference dies elsewhere) onto
    sites from the strip's third column (A used the first two)."""
    folder.mkdir()
    a = job_data(2)
    a["job"]["id"] = "h3-a"
    (folder / "a.toml").write_text(toml_text(a))
    b = job_data(2)
    b["job"]["id"] = "h3-b"
    b["wafer"].update(skip=[[0, c] for c in range(4)], reference_dies=[[7, 0], [7, 7], [0, 7]])
    b["die"]["teach"] = {"row": 7, "col": 7}
    b["substrate"].update(cols=4, origin_mm=[208.0, 120.0])
    (folder / "b.toml").write_text(toml_text(b))
    (folder / "broken.toml").write_text("[job\n")
    return folder


class Api:
    def __init__(self, url: str) -> None:
        self.url = url

    def call(self, method: str, path: str, body: dict[str, Any] | None = None,
             token: str = ENGINEER) -> tuple[int, dict[str, Any]]:
        return json_request(self.url + path, method, body, token, timeout=30)


def until(what: str, probe: Callable[[], Any], ok: Callable[[Any], bool],
          lines: list[str], timeout: float = WAIT_S) -> Any:
    return waits.until(what, probe, ok, timeout=timeout, said=lines)


@pytest.mark.timeout(420)  # two jobs and a calibration; about 2 min on a quiet machine
def test_jobs_one_after_another_from_the_api_and_the_host(tmp_path: Path) -> None:
    calibration_for(1, tmp_path)
    folder = recipes(tmp_path / "recipes")
    secs_port = free_port()
    lines: list[str] = []
    with SimProcess("--seed", "1", "--time-scale", TIME_SCALE) as sim:
        config = station_config(tmp_path, sim.ready)
        config = dataclasses.replace(
            config, api=dataclasses.replace(config.api, port=0, engineer_token=ENGINEER,
                                            operator_token=OPERATOR, recipe_folder=folder),
            secs=SecsConfig(enabled=True, port=secs_port, reply_timeout_s=5.0,
                            recipes=str(folder)))
        with served_station(config, lines) as sup:
            host = Host(secs_port)
            try:
                _drive(Api(sup.session.api.url), host, lines)
            finally:
                stop_secsgem_threads(host.handler)
    jobs = {r["job_id"]: r["status"] for r in journal_rows(
        config.journal_path, "SELECT job_id, status FROM jobs")}
    assert jobs == {"h3-a": "complete", "h3-b": "complete"}
    placed = journal_rows(config.journal_path, "SELECT job_id, site_id FROM units WHERE "
                          "result='placed' ORDER BY unit_id")
    assert [r["job_id"] for r in placed] == ["h3-a"] * 2 + ["h3-b"] * 2


def _drive(api: Api, host: Host, lines: list[str]) -> None:
    status = lambda: api.call("GET", "/status")[1]  # noqa: E731
    code, info = api.call("GET", "/job")
    assert code == 200 and info["loaded"] is None and info["can_select"]
    code, doc = api.call("POST", "/command", {"command": "reset"})
    assert code == 409 and "no recipe selected" in doc["error"]

    # recipe A from the API: the operator may not, the engineer may
    code, doc = api.call("POST", "/job/start", {"recipe": "a.toml"}, token=OPERATOR)
    assert code == 403, doc
    assert api.call("POST", "/job/start", {"recipe": "nope.toml"})[0] == 404
    code, doc = api.call("POST", "/job/select", {"recipe": "broken.toml"})
    assert code == 400 and "broken.toml" in doc["error"]
    code, doc = api.call("POST", "/job/start", {"recipe": "a.toml"})
    assert code == 200 and doc["job_id"] == "h3-a", doc
    until("job A runs", lambda: status()["state"], lambda s: s == "Execute", lines)
    code, doc = api.call("POST", "/job/select", {"recipe": "b.toml"})
    assert code == 409 and "refused in state" in doc["error"], doc
    code, doc = api.call("POST", "/calibration/run")
    assert code == 409 and "allowed only in" in doc["error"], doc
    until("job A complete", status, lambda d: d["state"] == "Complete"
          and d["job"]["job_id"] == "h3-a" and d["job"]["status"] == "complete", lines)
    code, doc = api.call("POST", "/job/start", {"recipe": "a.toml"})
    assert code == 409 and "already complete" in doc["error"], doc

    # a calibration from the API, its result shown
    before = api.call("GET", "/calibration")[1]
    code, doc = api.call("POST", "/calibration/run", token=OPERATOR)
    assert code == 403
    code, doc = api.call("POST", "/calibration/run")
    assert code == 202 and doc["running"], doc
    code, doc = api.call("POST", "/command", {"command": "reset"})
    assert code == 409 and "calibration is running" in doc["error"], doc
    after = until("calibration done", lambda: api.call("GET", "/calibration")[1],
                  lambda d: not d["run"]["running"], lines)
    assert after["run"]["ok"], after["run"]
    assert after["created"] != before["created"] and after["residuals"]["top_rms_um"] < 1.0

    # recipe B from the host
    h = host.handler
    h.enable()
    assert h.waitfor_communicating(40)
    h.subscribe_collection_event(CE.JOB_STARTED, [DV.JOB_ID])
    h.subscribe_collection_event(CE.JOB_COMPLETE, [DV.JOB_ID, DV.UNITS_PLACED])
    assert h.go_online() == 0
    until("online remote", lambda: host.sv(1002), lambda v: v == 5, lines, 20)
    assert host.rcmd("PP-SELECT", [("PPID", "missing")]) == 3
    assert host.rcmd("PP-SELECT", [("PPID", "b")]) == 0
    assert api.call("GET", "/job")[1]["loaded"]["job_id"] == "h3-b"
    assert host.rcmd("START") == 0
    until("job B runs", lambda: status()["state"], lambda s: s == "Execute", lines)
    assert host.rcmd("PP-SELECT", [("PPID", "a")]) == 2
    until("JobComplete for B", lambda: host.of(CE.JOB_COMPLETE), bool, lines)
    assert [e[DV.JOB_ID] for e in host.of(CE.JOB_STARTED)] == ["h3-b"]
    assert [(e[DV.JOB_ID], e[DV.UNITS_PLACED]) for e in host.of(CE.JOB_COMPLETE)] == [
        ("h3-b", 2)]  # B's own units, not A's too
    doc = status()
    assert doc["state"] == "Complete" and doc["job"]["job_id"] == "h3-b"
    assert doc["counters"]["placed"] == 2
