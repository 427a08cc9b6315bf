"""SECS/GEM process programs, equipment constants, status variable names and alarm lists,
judged by a secsgem host handler against :class:`SecsEquipment` on a bare station service
(a state machine without a job; no simulator needed for these messages):

- S7F19 lists the stored recipes; S7F3 stores a recipe only when the recipe parser accepts
  it (broken TOML, a bad die count, a bad PPID are refused with ACKC7 1 and the parser's
  reason on the host's terminal, S10F1); S7F5 returns the stored body; S7F3 of a stored PPID
  is an edit (ProcessProgramChanged 2);
- PP-SELECT of an unknown recipe: HCACK 3; of a valid recipe that is not the loaded job's:
  HCACK 2 with the reason;
- S2F13 / S2F15 / S2F29: equipment constants read, set, range-checked (EAC 3), named;
- S1F11 names the status variables; S5F5 lists every alarm; S5F3 disables one.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import secsgem.common
import secsgem.gem
import secsgem.hsms
import secsgem.secs

from controller.line.secs import SecsEquipment, SecsStartError, stop_secsgem_threads
from controller.line.secs_alarms import ALARMS
from controller.line.secs_config import SecsConfig
from controller.line.secs_model import CE, DV, SV
from controller.station.access import StationAccess
from controller.station.states import StateMachine

REPO = Path(__file__).resolve().parents[2]
JOB_TEXT = (REPO / "controller" / "defaults" / "job.toml").read_text(encoding="utf-8")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def until(what: str, probe: Callable[[], Any], timeout: float = 20.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = probe()
        if value:
            return value
        time.sleep(0.05)
    pytest.fail(f"{what}: not seen after {timeout} s")


class Host:
    def __init__(self, port: int) -> None:
        settings = secsgem.hsms.HsmsSettings(
            address="127.0.0.1", port=port, connect_mode=secsgem.hsms.HsmsConnectMode.ACTIVE,
            device_type=secsgem.common.DeviceType.HOST)
        self.h = secsgem.gem.GemHostHandler(settings)
        self.terminal: list[str] = []
        self.events: list[tuple[int, list[Any]]] = []
        self.lock = threading.Lock()
        self.h.register_stream_function(10, 1, self._s10f01)
        self.h.events.collection_event_received += self._event

    def _s10f01(self, handler: Any, message: Any) -> Any:
        text = self.h.settings.streams_functions.decode(message).TEXT.get()
        with self.lock:
            self.terminal.append(str(text))
        return self.h.stream_function(10, 2)(0)

    def _event(self, data: dict[str, Any]) -> None:
        with self.lock:
            self.events.append((int(data["ceid"].get()), [v["value"] for v in data["values"]]))

    def ask(self, stream: int, function: int, data: Any = None) -> Any:
        f = self.h.stream_function(stream, function)
        msg = f() if data is None else f(data)
        reply = self.h.send_and_waitfor_response(msg)
        assert reply is not None, f"no reply to S{stream}F{function}"
        return self.h.settings.streams_functions.decode(reply)


@pytest.fixture()
def host(tmp_path: Path) -> Any:
    recipes = tmp_path / "recipes"
    recipes.mkdir()
    (recipes / "demo-24.toml").write_text(JOB_TEXT, encoding="utf-8")
    port = free_port()
    access = StationAccess(StateMachine())
    equipment = SecsEquipment(SecsConfig(enabled=True, port=port, recipes=str(recipes)),
                              access)
    equipment.start()
    client = Host(port)
    client.h.enable()
    try:
        assert client.h.waitfor_communicating(20)
        assert client.h.go_online() == 0
        yield client, recipes
    finally:
        stop_secsgem_threads(client.h)
        equipment.close()
        access.close()


def test_process_programs_are_checked_by_the_recipe_parser(host: Any) -> None:
    client, recipes = host
    client.h.subscribe_collection_event(CE.PP_CHANGED, [DV.PPID, DV.PP_CHANGE_STATUS])
    assert client.ask(7, 19).get() == ["demo-24"]

    assert client.ask(7, 3, {"PPID": "broken", "PPBODY": "[job\nid="}).get() == 1
    until("terminal reason for broken TOML",
          lambda: [t for t in client.terminal if "broken: not valid TOML" in t])
    bad = JOB_TEXT.replace("die_count = 24", "die_count = -3")
    assert client.ask(7, 3, {"PPID": "bad-count", "PPBODY": bad}).get() == 1
    until("terminal reason for the die count",
          lambda: [t for t in client.terminal if "bad-count" in t and "die_count" in t])
    assert client.ask(7, 3, {"PPID": "../escape", "PPBODY": JOB_TEXT}).get() == 1
    assert sorted(p.name for p in recipes.iterdir()) == ["demo-24.toml"]

    small = JOB_TEXT.replace("die_count = 24", "die_count = 12")
    assert client.ask(7, 3, {"PPID": "demo-12", "PPBODY": small}).get() == 0
    assert client.ask(7, 19).get() == ["demo-12", "demo-24"]
    back = client.ask(7, 5, "demo-12")
    assert (back.PPID.get(), back.PPBODY.get()) == ("demo-12", small)
    assert client.ask(7, 3, {"PPID": "demo-12", "PPBODY": small}).get() == 0  # an edit
    until("two ProcessProgramChanged events", lambda: len(client.events) >= 2)
    assert client.events[:2] == [(CE.PP_CHANGED, ["demo-12", 1]),
                                 (CE.PP_CHANGED, ["demo-12", 2])]

    unknown = client.h.send_remote_command("PP-SELECT", [("PPID", "nope")])
    assert unknown.HCACK.get() == 3
    other = client.h.send_remote_command("PP-SELECT", [("PPID", "demo-12")])
    assert other.HCACK.get() == 2  # not the loaded job (this station has none loaded)
    until("terminal reason for PP-SELECT",
          lambda: [t for t in client.terminal if "PP-SELECT demo-12: the station runs job" in t])


def test_constants_variables_and_alarm_lists(host: Any) -> None:
    client, _recipes = host
    ecs = client.ask(2, 13, [1]).get()
    assert ecs == [10]  # EstablishCommunicationsTimeout, s
    assert client.ask(2, 15, [{"ECID": 1, "ECV": 30}]).get() == 0
    assert client.ask(2, 13, [1]).get() == [30]
    assert client.ask(2, 15, [{"ECID": 1, "ECV": 500}]).get() == 3  # beyond 120 s
    assert client.ask(2, 15, [{"ECID": 99, "ECV": 1}]).get() == 1  # no such constant
    names = {e["ECNAME"] for e in client.ask(2, 29, []).get()}
    assert names == {"EstablishCommunicationsTimeout", "TimeFormat"}

    svs = {s["SVID"]: s["SVNAME"] for s in client.ask(1, 11, []).get()}
    assert svs[SV.PACKML_STATE] == "PackMLState" and svs[SV.UPH] == "UPH"
    values = client.ask(1, 3, [SV.PACKML_STATE, SV.PACKML_STATE_NAME, SV.UNIT_MODE]).get()
    assert values == [2, "Stopped", "Produce"]

    listed = client.ask(5, 5, []).get()
    assert [a["ALID"] for a in listed] == [a.alid for a in ALARMS]
    assert all(not a["ALCD"] & 0x80 for a in listed)  # none set
    assert client.ask(5, 3, {"ALED": 0, "ALID": ALARMS[0].alid}).get() == 0
    enabled = [a["ALID"] for a in client.ask(5, 7).get()]
    assert ALARMS[0].alid not in enabled and ALARMS[1].alid in enabled


def test_a_taken_port_is_a_clear_error(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        access = StationAccess(StateMachine())
        equipment = SecsEquipment(SecsConfig(enabled=True, port=port), access)
        with pytest.raises(SecsStartError, match=rf"^secs\.port: cannot listen on 127\.0\.0\.1:"
                                                 rf"{port}"):
            equipment.start()
        missing = SecsEquipment(SecsConfig(enabled=True, port=port, recipes="nowhere"), access,
                                base=tmp_path)
        with pytest.raises(SecsStartError, match=r"^secs\.recipes: no such folder"):
            missing.start()
        access.close()
