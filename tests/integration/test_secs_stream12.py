"""Stream 12 wafer maps (controller/line/secs_maps_link.py) over real HSMS on loopback.

The equipment is a plain secsgem ``GemEquipmentHandler`` (passive, a free port) carrying a
:class:`HostMapLink`; the host is an independent secsgem ``GemHostHandler`` (active) written
here, which answers S12F3 / S12F15 from map files this test writes (its own encoding, not the
module's) and records S12F1 / S12F5 / S12F9, granting or refusing. Checked:

- ``request`` returns the host's map: every cell, the classes by the station's bin table,
  the origin (a lower-left E142 map), the reference die and the pitch;
- ``upload`` delivers the bins: the host rebuilds the grid from STRP, PRAXI and BINLT;
- a refusing host (SDACK, GRNT1, MDACK not 0; S12F0; its S12F19; S9F7 about our message;
  S9F5 from a host without stream 12) raises MapTransferError with the code; a bad map from
  the host raises S12DataError and the host gets S12F19 naming the item;
- a silent host times out within the timeout.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Generator, Iterator
from pathlib import Path
from typing import Any, ClassVar

import pytest
import secsgem.common
import secsgem.gem
import secsgem.hsms
from secsgem.gem.communication_state_machine import CommunicationState

from controller.job.maps import BinClass, DieMap, read_map
from controller.line.secs import stop_secsgem_threads, tcp_nodelay
from controller.line.secs_hsms import connect_before_dispatch
from controller.line.secs_maps import S12DataError
from controller.line.secs_maps_link import (
    HostMapLink,
    MapTransferError,
    MapTransferTimeoutError,
)
from tests.support.waits import free_port

#: short T3 and comm delay on both sides: secsgem drops an S1F13 that arrives before its own
#: select is processed and retries only after T3 + the comm delay (the link does not use T3)
T3_S = 2.0
COMM_DELAY_S = 1
#: the host's connect retry (T5, 10 s by default): its first connect may come before the
#: equipment's listening thread is up. Below 1 s secsgem 0.3.0's retry loop never looks at
#: its stop flag (it idles int(T5) * 5 steps of 0.2 s): a host whose equipment went away
#: first then never disables; these tests stop the host first
T5_S = 0.2
CONNECT_S = 30.0
TABLE = {"01": BinClass.GOOD, "02": BinClass.GOOD, "0B": BinClass.BAD, "FF": BinClass.SKIP}

SINF = """DEVICE:RFID-7
LOT:L42
WAFER:W1
FNLOC:0
ROWCT:3
COLCT:4
BCEQU:01 02
REFPX:1
REFPY:1
DUTMS:mm
XDIES:0.75
YDIES:0.5
RowData:01 01 0B __
RowData:02 FF 01 01
RowData:__ 0B 01 02
"""

E142 = """<?xml version="1.0" encoding="UTF-8"?>
<MapData xmlns="urn:semi-org:xsd.E142-1.V1005.SubstrateMap">
  <Layouts><Layout LayoutId="L" DefaultUnits="mm"><Dimension X="3" Y="2"/>
    <StepSize X="1.0" Y="1.25"/></Layout></Layouts>
  <SubstrateMaps>
    <SubstrateMap SubstrateType="Wafer" SubstrateId="W2" LayoutSpecifier="L"
                  OriginLocation="LowerLeft" AxisDirection="UpRight" Orientation="0">
      <Overlay MapName="Sort">
        <BinCodeMap BinType="HexaDecimal" NullBin="FF">
          <BinDefinitions>
            <BinDefinition BinCode="01" BinQuality="Pass"/>
            <BinDefinition BinCode="0B" BinQuality="Fail"/>
          </BinDefinitions>
          <BinCode>010B01</BinCode>
          <BinCode>FF0101</BinCode>
        </BinCodeMap>
      </Overlay>
    </SubstrateMap>
  </SubstrateMaps>
</MapData>
"""


def plain(value: Any) -> Any:
    value = value.get() if hasattr(value, "get") else value
    return value[0] if isinstance(value, list) and len(value) == 1 else value


class MapHost:
    """A GEM host with stream 12: serves ``maps`` (MID -> DieMap, origin upper or lower
    left), records what the equipment sends, answers with ``acks`` / ``mode``."""

    ORLOC: ClassVar[dict[str, int]] = {"UpperLeft": 2, "LowerLeft": 3}

    def __init__(self, port: int, stream12: bool = True, t3: float = T3_S,
                 t5: float = T5_S) -> None:
        settings = secsgem.hsms.HsmsSettings(
            address="127.0.0.1", port=port, connect_mode=secsgem.hsms.HsmsConnectMode.ACTIVE,
            device_type=secsgem.common.DeviceType.HOST, t3=t3, t5=t5,
            establish_communication_timeout=COMM_DELAY_S)
        self.h = secsgem.gem.GemHostHandler(settings)
        self.h.protocol.events.connected += lambda _d: tcp_nodelay(self.h)
        self.maps: dict[str, DieMap] = {}
        self.acks = {"SDACK": 0, "GRNT1": 0, "MDACK": 0}
        self.mode = "answer"  # answer | silent | abort | report | s9f7 | bad-binlt
        self.got: dict[str, list[dict[str, Any]]] = {}
        self.lock = threading.Lock()
        if stream12:
            for function in (1, 3, 5, 9, 15, 19):
                self.h.register_stream_function(12, function, self._on_s12)

    def received(self, name: str) -> list[dict[str, Any]]:
        with self.lock:
            return list(self.got.get(name, []))

    def _on_s12(self, handler: Any, message: Any) -> Any:
        function = message.header.function
        items = self.h.settings.streams_functions.decode(message).get()
        with self.lock:
            self.got.setdefault(f"S12F{function}", []).append(items)
        if function == 19:
            return None
        if self.mode == "silent":
            return None
        if self.mode == "abort":
            return self.h.stream_function(12, 0)()
        if self.mode == "s9f7":  # illegal data, as a primary message of the host's own
            self.h.send_stream_function(self.h.stream_function(9, 7)(message.header.encode()))
            return None
        if self.mode == "report" and function == 15:
            self.h.send_stream_function(self.h.stream_function(12, 19)({"MAPER": 0, "DATLC": 0}))
            return None
        reply: Any = {1: lambda: self.acks["SDACK"], 5: lambda: self.acks["GRNT1"],
                      9: lambda: self.acks["MDACK"], 3: lambda: self._setup(items),
                      15: lambda: self._data(items)}[function]()
        return self.h.stream_function(12, function + 1)(reply)

    def _setup(self, items: dict[str, Any]) -> dict[str, Any]:
        m = self.maps[items["MID"]]
        refp = [[c, (r if m.origin_location == "UpperLeft" else m.rows - 1 - r)]
                for r, c in m.reference_dies]
        px, py = m.pitch_mm or (0.0, 0.0)
        return {"MID": items["MID"], "IDTYP": 0, "FNLOC": 0, "ORLOC": self.ORLOC[m.origin_location],
                "RPSEL": 0, "REFP": refp, "DUTMS": "mm",
                "XDIES": secsgem.secs.variables.F8(px), "YDIES": secsgem.secs.variables.F8(py),
                "ROWCT": m.rows, "COLCT": m.cols, "PRDCT": 0, "BCEQU": [1, 2], "NULBC": 0xEE,
                "MLCL": 0}

    def _data(self, items: dict[str, Any]) -> dict[str, Any]:
        # the equipment asked for PRAXI 0: rows from the top, X increasing (left to right
        # for an origin on the left); the first die is (0, 0) from the upper left, (0,
        # rows - 1) from the lower left
        m = self.maps[items["MID"]]
        binlt = [0xEE if c is None else int(c, 16) for row in m.bins for c in row]
        if self.mode == "bad-binlt":
            binlt = binlt[:-1]
        strp = [0, 0 if m.origin_location == "UpperLeft" else m.rows - 1]
        return {"MID": items["MID"], "IDTYP": 0, "STRP": strp, "BINLT": binlt}


def wait_until(what: str, probe: Callable[[], Any], timeout: float = CONNECT_S) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = probe()
        if value:
            return value
        time.sleep(0.05)
    pytest.fail(f"{what}: not seen after {timeout} s")


Pair = tuple[HostMapLink, MapHost, secsgem.gem.GemEquipmentHandler]


@pytest.fixture()
def pair() -> Iterator[Pair]:
    yield from _pair(stream12=True)


def _pair(stream12: bool) -> Generator[Pair, None, None]:
    port = free_port()
    settings = secsgem.hsms.HsmsSettings(
        address="127.0.0.1", port=port, connect_mode=secsgem.hsms.HsmsConnectMode.PASSIVE,
        device_type=secsgem.common.DeviceType.EQUIPMENT, t3=T3_S,
        establish_communication_timeout=COMM_DELAY_S)
    equipment = secsgem.gem.GemEquipmentHandler(settings)
    equipment.protocol.events.connected += lambda _d: tcp_nodelay(equipment)
    connect_before_dispatch(equipment)
    link = HostMapLink(equipment, TABLE)
    host = MapHost(port, stream12=stream12)
    equipment.enable()
    try:
        host.h.enable()
        assert host.h.waitfor_communicating(CONNECT_S), "no established communication"
        wait_until("equipment communicating", lambda: equipment.communication_state.current
                   == CommunicationState.COMMUNICATING)
        yield link, host, equipment
    finally:
        link.close()
        stop_secsgem_threads(host.h)
        stop_secsgem_threads(equipment)


def test_request_returns_the_hosts_map(pair: Any, tmp_path: Path) -> None:
    link, host, _eq = pair
    (tmp_path / "w1.sinf").write_text(SINF, encoding="utf-8")
    (tmp_path / "w2.xml").write_text(E142, encoding="utf-8")
    w1, w2 = read_map(tmp_path / "w1.sinf"), read_map(tmp_path / "w2.xml")
    host.maps = {"W1": w1, "W2": w2}

    got = link.request("W1", timeout_s=10)
    assert got.bins == w1.bins and (got.rows, got.cols) == (3, 4)
    assert got.cells(BinClass.GOOD) == w1.cells(BinClass.GOOD)
    assert got.cells(BinClass.BAD) == {(0, 2), (2, 1)}
    assert got.reference_dies == ((1, 1),)
    assert got.pitch_mm == pytest.approx((0.75, 0.5))
    f3 = host.received("S12F3")[0]
    assert (f3["MID"], f3["MAPFT"], f3["PRAXI"]) == ("W1", 1, 0)

    low = link.request("W2", timeout_s=10)
    assert low.bins == (("01", "0B", "01"), (None, "01", "01"))
    assert (low.origin_location, low.axis_direction) == ("LowerLeft", "UpRight")
    assert low.logical(1, 1) == w2.logical(1, 1) == (1, 0)
    assert low.pitch_mm == pytest.approx((1.0, 1.25))


def test_upload_delivers_the_bins(pair: Any, tmp_path: Path) -> None:
    link, host, _eq = pair
    (tmp_path / "w2.xml").write_text(E142, encoding="utf-8")
    result = read_map(tmp_path / "w2.xml")
    link.upload("W2", result, timeout_s=10)
    f1, f5, f9 = host.received("S12F1")[0], host.received("S12F5")[0], host.received("S12F9")[0]
    assert (f1["MID"], f1["ROWCT"], f1["COLCT"], f1["ORLOC"]) == ("W2", 2, 3, 3)
    assert (f5["MID"], f5["MAPFT"]) == ("W2", 1) and f5["MLCL"] > 0
    # rebuild the grid: PRAXI 0 from the lower left starts at the top left die (0, rows-1)
    assert f1["PRAXI"] == 0 and f9["STRP"] == [0, 1]
    bins = f9["BINLT"]
    grid = [[None if b == f1["NULBC"] else f"{b:02X}" for b in bins[r * 3:(r + 1) * 3]]
            for r in range(2)]
    assert tuple(map(tuple, grid)) == result.bins


@pytest.mark.parametrize(("ack", "value", "step"), [("SDACK", 1, "S12F1"),
                                                     ("GRNT1", 2, "S12F5"),
                                                     ("MDACK", 1, "S12F9")])
def test_a_refusing_host_raises_the_typed_error(pair: Any, tmp_path: Path, ack: str,
                                                value: int, step: str) -> None:
    link, host, _eq = pair
    (tmp_path / "w2.xml").write_text(E142, encoding="utf-8")
    host.acks[ack] = value
    with pytest.raises(MapTransferError) as info:
        link.upload("W2", read_map(tmp_path / "w2.xml"), timeout_s=10)
    assert (info.value.step, info.value.code, info.value.mid) == (step, value, "W2")
    assert f"{ack} {value}" in str(info.value)
    assert not isinstance(info.value, TimeoutError)
    if step != "S12F9":
        assert host.received("S12F9") == []  # nothing sent after the refusal


def test_abort_error_report_and_bad_data(pair: Any, tmp_path: Path) -> None:
    link, host, _eq = pair
    (tmp_path / "w1.sinf").write_text(SINF, encoding="utf-8")
    host.maps = {"W1": read_map(tmp_path / "w1.sinf")}
    host.mode = "abort"
    with pytest.raises(MapTransferError, match=r"S12F3 \(MID 'W1'\): the host aborted .*S12F0"):
        link.request("W1", timeout_s=10)
    host.mode = "report"
    with pytest.raises(MapTransferError, match=r"S12F15 .*S12F19.*MAPER 0 \(ID not found\)"):
        link.request("W1", timeout_s=10)
    host.mode = "s9f7"
    with pytest.raises(MapTransferError, match=r"S12F3 .*S9F7 \(illegal data\) to S12F3") as s9:
        link.request("W1", timeout_s=10)
    assert s9.value.code == 7
    host.mode = "bad-binlt"
    with pytest.raises(S12DataError, match=r"S12F16 \(MID 'W1'\): BINLT: 11 bins"):
        link.request("W1", timeout_s=10)
    report = wait_until("S12F19 at the host", lambda: host.received("S12F19"), 10)
    assert report == [{"MAPER": 1, "DATLC": 3}]  # invalid data, item 3 (BINLT)
    host.mode = "abort"
    with pytest.raises(MapTransferError, match="host aborted"):
        link.upload("W1", host.maps["W1"], timeout_s=10)


def test_a_silent_host_times_out_within_the_timeout(pair: Any, tmp_path: Path) -> None:
    link, host, _eq = pair
    (tmp_path / "w1.sinf").write_text(SINF, encoding="utf-8")
    host.maps = {"W1": read_map(tmp_path / "w1.sinf")}
    host.mode = "silent"
    for call in (lambda: link.request("W1", timeout_s=0.8),
                 lambda: link.upload("W1", host.maps["W1"], timeout_s=0.8)):
        start = time.monotonic()
        with pytest.raises(MapTransferTimeoutError) as info:
            call()
        elapsed = time.monotonic() - start
        assert isinstance(info.value, TimeoutError) and isinstance(info.value, MapTransferError)
        assert 0.75 <= elapsed < 0.8 + 1.0, elapsed  # the deadline, not T3
        assert "no reply before the deadline" in str(info.value)
    start = time.monotonic()  # a deadline beyond T3 is waited for in full
    with pytest.raises(MapTransferTimeoutError):
        link.request("W1", timeout_s=T3_S + 1.0)
    assert time.monotonic() - start >= T3_S + 0.95
    host.mode = "answer"  # the link works again afterwards
    assert link.request("W1", timeout_s=10).rows == 3


def test_a_host_without_stream_12_answers_s9f5() -> None:
    gen = _pair(stream12=False)
    link, _host, _eq = next(gen)
    try:
        with pytest.raises(MapTransferError, match=r"S9F5 \(unrecognized function\) to "
                                                   r"S12F3") as info:
            link.request("W1", timeout_s=10)
        assert info.value.code == 5
    finally:
        gen.close()


def test_no_host_and_bad_arguments(tmp_path: Path) -> None:
    settings = secsgem.hsms.HsmsSettings(
        address="127.0.0.1", port=free_port(), connect_mode=secsgem.hsms.HsmsConnectMode.PASSIVE,
        device_type=secsgem.common.DeviceType.EQUIPMENT, t3=T3_S)
    equipment = secsgem.gem.GemEquipmentHandler(settings)
    link = HostMapLink(equipment, TABLE)
    with pytest.raises(ValueError, match="S12F19 already has a callback"):
        HostMapLink(equipment, TABLE)
    with pytest.raises(MapTransferError, match="not communicating"):
        link.request("W1", timeout_s=1)
    with pytest.raises(ValueError, match="timeout_s"):
        link.request("W1", timeout_s=0)
    with pytest.raises(ValueError, match="MID"):
        link.request("", timeout_s=1)
    with pytest.raises(ValueError, match="bin_table"):
        HostMapLink(equipment, {})
    link.close()
    HostMapLink(equipment, TABLE).close()  # the callbacks were given back
