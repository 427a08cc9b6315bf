"""The OPC UA PackML server (controller/line/opcua.py) judged by an independent asyncua client.

- Against a running station (``run_job`` in a thread, ``chipcell-sim`` subprocess at 10x): the
  client browses the PackML nodes and the Machinery identification, reads the state while the
  job runs, calls Hold and Unhold and sees the state (TR88 numbers, the nested state
  machines) and the PackTags counters change; a refused command (Start while Held) returns
  BadInvalidState with the reason in Status/LastCommandResult; a write is refused.
- Off loopback (a second endpoint on this machine's non-loopback address, with a generated
  certificate): only Basic256Sha256 Sign&Encrypt is offered; an anonymous session may read but
  its write and its method call are refused with BadUserAccessDenied; the configured operator
  login may call Reset; a wrong password is refused. The config check refuses a non-loopback
  endpoint without certificate or users.
- On loopback with ``anonymous_commands_on_loopback = false``: anonymous and viewer sessions
  read but their calls are refused; the operator login calls Reset.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import socket
import threading
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua
from asyncua.common.node import Node
from asyncua.common.structures104 import load_custom_struct
from asyncua.crypto import security_policies
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from cryptography.x509.oid import ExtendedKeyUsageOID

from controller.config import ConfigError, parse_station_config
from controller.job.run import run_job
from controller.line.opcua import NS_DI, NS_MACHINERY, NS_PACKML, OpcUaServer
from controller.line.opcua_config import OpcUaConfig, OpcUaUser
from controller.station.access import StationAccess
from controller.station.states import State, StateMachine
from tests.integration.job_support import (
    TIME_SCALE,
    calibration_for,
    job_with,
    journal_units,
    station_config,
    station_data,
)
from tests.support.simproc import SimProcess
from tests.support.waits import free_port

SEED = 1
DIES = 6
WAIT_S = 60.0


def non_loopback_address() -> str | None:
    """This machine's address on its default route (no packet is sent), if not loopback."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.254", 9))
            addr = str(s.getsockname()[0])
        except OSError:
            return None
    return None if addr.startswith("127.") else addr


async def until(what: str, probe: Callable[[], Awaitable[Any]], ok: Callable[[Any], bool],
                timeout: float = WAIT_S) -> Any:
    """Poll ``probe`` until ``ok(value)``; fail naming ``what`` and the last value."""
    deadline = time.monotonic() + timeout
    value: Any = None
    while time.monotonic() < deadline:
        value = await probe()
        if ok(value):
            return value
        await asyncio.sleep(0.1)
    pytest.fail(f"{what}: still {value!r} after {timeout} s")


class PackML:
    """Node handles of the station's PackML object, found by browse names."""

    def __init__(self, client: Client) -> None:
        self.client = client

    async def find(self, structures: bool = True) -> None:
        c = self.client
        p = await c.get_namespace_index(NS_PACKML)
        self.p = p
        if structures:  # decode the PackML count and alarm structures (just those two)
            for name in ("PackMLCountDataType", "PackMLAlarmDataType"):
                await load_custom_struct(await c.nodes.base_structure_type.get_child(
                    [f"{p}:{name}"]))
        folder = await c.nodes.objects.get_child([f"{p}:PackMLObjects"])
        (self.root,) = await folder.get_children()
        self.status = await self.root.get_child([f"{p}:Status"])
        self.admin = await self.root.get_child([f"{p}:Admin"])
        self.base = await self.root.get_child([f"{p}:BaseStateMachine"])
        self.machine = await self.base.get_child([f"{p}:MachineState"])
        self.execute = await self.machine.get_child([f"{p}:ExecuteState"])
        v = (await self.root.read_browse_name()).NamespaceIndex
        self.state_current = await self.status.get_child([f"{v}:StateCurrent"])
        self.last_result = await self.status.get_child([f"{v}:LastCommandResult"])
        self.processed = await self.admin.get_child([f"{p}:ProdProcessedCount"])

    async def state(self) -> int:
        return int(await self.state_current.read_value())

    async def processed_acc(self) -> int:
        return int((await self.processed.read_value())[0].AccCount)

    async def current(self, machine: Node) -> str:
        cur = await machine.get_child(["0:CurrentState"])
        return str((await cur.read_value()).Text or "")


async def browse_names(node: Node) -> set[str]:
    return {(await ch.read_browse_name()).Name for ch in await node.get_children()}


def test_packml_server_on_a_running_job(tmp_path: Path) -> None:
    calibration_for(SEED, tmp_path)
    port = free_port()
    url = f"opc.tcp://127.0.0.1:{port}/chipcell/"
    machine = StateMachine()
    outcome: dict[str, Any] = {}
    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE) as sim:
        config = station_config(tmp_path, sim.ready)
        config = dataclasses.replace(config, opcua=OpcUaConfig(enabled=True, endpoint=url))
        lines: list[str] = []

        def job() -> None:
            try:
                outcome["result"] = run_job(config, job_with(DIES), time_scale=float(TIME_SCALE),
                                            machine=machine, say=lines.append,
                                            operator_timeout_s=30.0, api=False, progress=False)
            except BaseException as exc:  # reported by the test
                outcome["error"] = exc

        runner = threading.Thread(target=job, name="job")
        runner.start()
        try:
            asyncio.run(_drive(url, machine, outcome))
        except BaseException:
            with contextlib.suppress(ValueError):  # end the job of a failed test
                machine.command("Abort", reason="test failed")
            raise
        finally:
            runner.join(120)
        assert not runner.is_alive(), "job thread did not end"
        assert "error" not in outcome, outcome.get("error")
        assert any(line.startswith(f"OPC UA PackML server on {url}") for line in lines), lines
    result = outcome["result"]
    assert result.status == "complete", result
    placed = [u for u in journal_units(config.journal_path) if u["result"] == "placed"]
    assert len(placed) == DIES


async def _drive(url: str, machine: StateMachine, outcome: dict[str, Any]) -> None:
    client = Client(url, timeout=10)
    deadline = time.monotonic() + WAIT_S
    while True:  # the server starts with the job
        try:
            await client.connect()
            break
        except (TimeoutError, OSError, ua.UaError):
            if time.monotonic() > deadline or "error" in outcome:
                pytest.fail(f"no OPC UA server on {url}: {outcome.get('error')}")
            await asyncio.sleep(0.2)
    try:
        pk = PackML(client)
        await pk.find()
        p = pk.p
        assert {"TagID", "PackMLVersion", "Status", "Admin", "BaseStateMachine",
                "SetUnitMode"} <= await browse_names(pk.root)
        assert {"UnitModeCurrent", "UnitSupportedModes", "CurMachSpeed", "EquipmentBlocked",
                "EquipmentStarved", "StateChangeInProcess"} <= await browse_names(pk.status)
        assert {"ProdProcessedCount", "ProdDefectiveCount", "Alarm", "AlarmExtent",
                "AlarmHistory", "AccTimeSinceReset"} <= await browse_names(pk.admin)
        assert {"Abort", "Clear", "CurrentState", "MachineState"} <= await browse_names(pk.base)
        assert {"Stop", "ExecuteState"} <= await browse_names(pk.machine)
        assert {"Reset", "Start", "Hold", "Unhold", "Suspend", "Unsuspend"} <= \
            await browse_names(pk.execute)
        mach, di = (await client.get_namespace_index(NS_MACHINERY),
                    await client.get_namespace_index(NS_DI))
        (station,) = await (await client.nodes.objects.get_child(
            [f"{mach}:Machines"])).get_children()
        ident = await station.get_child([f"{di}:Identification"])
        manufacturer = await (await ident.get_child([f"{di}:Manufacturer"])).read_value()
        assert manufacturer.Text == "chipcell"
        revision = await (await ident.get_child([f"{di}:SoftwareRevision"])).read_value()
        assert revision
        mode = await (await pk.status.get_child([f"{p}:UnitModeCurrent"])).read_value()
        assert mode == 1  # Produce

        # the job runs: Execute (TR88 6) in the execute level
        await until("state Execute", pk.state, lambda s: s == 6)
        assert await pk.current(pk.base) == "Cleared"
        assert await pk.current(pk.machine) == "Running"
        assert await pk.current(pk.execute) == "Execute"
        await until("a first unit processed", pk.processed_acc, lambda n: n >= 1)

        await pk.execute.call_method(f"{p}:Hold")
        await until("state Held", pk.state, lambda s: s == 11)
        assert await pk.current(pk.execute) == "Held"
        assert machine.state is State.HELD
        held_count = await pk.processed_acc()

        # a refused command: Start is not legal in Held
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await pk.execute.call_method(f"{p}:Start")
        assert refused.value.code == ua.StatusCodes.BadInvalidState
        reason = await pk.last_result.read_value()
        assert "Start refused in state Held" in reason, reason
        assert machine.state is State.HELD

        # nothing is writable, for anyone
        with pytest.raises(ua.UaStatusCodeError) as denied:
            await pk.last_result.write_value("x")
        assert denied.value.code == ua.StatusCodes.BadUserAccessDenied

        await pk.execute.call_method(f"{p}:Unhold")
        await until("counters move after Unhold", pk.processed_acc,
                    lambda n: n > held_count)
        assert await pk.state() in (6, 16, 17)  # Execute, Completing, Complete
        speed = await (await pk.status.get_child([f"{p}:CurMachSpeed"])).read_value()
        assert speed > 0.0
    finally:
        await client.disconnect()


# ---- security off loopback --------------------------------------------------------------

def test_off_loopback_config_needs_certificate_and_users(tmp_path: Path) -> None:
    data = station_data(None)
    data["opcua"] = {"enabled": True, "endpoint": "opc.tcp://192.0.2.2:4840/chipcell/"}
    with pytest.raises(ConfigError, match=r"^opcua\.certificate: required when the endpoint"):
        parse_station_config(data, tmp_path)
    data["opcua"].update(certificate="c.der", private_key="k.pem")
    with pytest.raises(ConfigError, match=r"^opcua\.users: at least one"):
        parse_station_config(data, tmp_path)
    data["opcua"]["users"] = [{"name": "line", "password_env": "X_PW", "role": "root"}]
    with pytest.raises(ConfigError, match=r"^opcua\.users\[0\]\.role: must be one of"):
        parse_station_config(data, tmp_path)
    data["opcua"]["users"][0]["role"] = "viewer"
    assert parse_station_config(data, tmp_path).opcua.users[0].role == "viewer"
    data["opcua"]["endpoint"] = "http://127.0.0.1:4840/"
    with pytest.raises(ConfigError, match=r"^opcua\.endpoint: must be an opc.tcp:// URL"):
        parse_station_config(data, tmp_path)


ADDRESS = non_loopback_address()


@pytest.mark.skipif(ADDRESS is None, reason="this machine has no non-loopback IPv4 address")
def test_off_loopback_anonymous_may_only_read(tmp_path: Path) -> None:
    assert ADDRESS is not None
    asyncio.run(_certificates(tmp_path, ADDRESS))
    port = free_port(ADDRESS)
    url = f"opc.tcp://{ADDRESS}:{port}/chipcell/"
    config = OpcUaConfig(
        enabled=True, endpoint=url, certificate=str(tmp_path / "server.der"),
        private_key=str(tmp_path / "server.pem"),
        users=[OpcUaUser(name="line", password_env="TEST_OPCUA_LINE", role="operator")])
    machine = StateMachine()
    access = StationAccess(machine)
    # no password in the environment: refused before anything listens
    unset = OpcUaServer(config, access, station_id="sec-1", environ={})
    with pytest.raises(ValueError, match=r"opcua\.users\[0\]\.password_env: .*TEST_OPCUA_LINE"):
        unset.start()
    server = OpcUaServer(config, access, station_id="sec-1",
                         environ={"TEST_OPCUA_LINE": "s3cret"})
    assert server.start() == url
    try:
        asyncio.run(_secured(url, tmp_path, machine))
    finally:
        server.close()
        access.close()


async def _certificates(folder: Path, address: str) -> None:
    for name, uri, use in (("server", "urn:chipcell:sec-1", ExtendedKeyUsageOID.SERVER_AUTH),
                           ("client", "urn:chipcell:test-client",
                            ExtendedKeyUsageOID.CLIENT_AUTH)):
        await setup_self_signed_certificate(folder / f"{name}.pem", folder / f"{name}.der", uri,
                                            address, [use], {"commonName": name})


async def _client(url: str, folder: Path, user: str | None = None,
                  password: str | None = None) -> Client:
    client = Client(url, timeout=30)
    client.application_uri = "urn:chipcell:test-client"
    await client.set_security(security_policies.SecurityPolicyBasic256Sha256,
                              str(folder / "client.der"), str(folder / "client.pem"),
                              server_certificate=str(folder / "server.der"),
                              mode=ua.MessageSecurityMode.SignAndEncrypt)
    if user is not None:
        client.set_user(user)
        client.set_password(password or "")
    return client


async def _secured(url: str, folder: Path, machine: StateMachine) -> None:
    plain = Client(url, timeout=10)
    endpoints = await plain.connect_and_get_server_endpoints()
    assert {(e.SecurityPolicyUri.rsplit("#", 1)[-1], e.SecurityMode) for e in endpoints} == {
        ("Basic256Sha256", ua.MessageSecurityMode.SignAndEncrypt)}
    with pytest.raises((ua.UaError, OSError, asyncio.TimeoutError)):
        await plain.connect()  # no security: not offered
    with contextlib.suppress(Exception):  # the failed connect may have closed it already
        await plain.disconnect()

    anonymous = await _client(url, folder)
    await anonymous.connect()
    try:
        pk = PackML(anonymous)
        await pk.find(structures=False)
        assert await pk.state() == 2  # Stopped, readable
        with pytest.raises(ua.UaStatusCodeError) as write:
            await pk.last_result.write_value("x")
        assert write.value.code == ua.StatusCodes.BadUserAccessDenied
        with pytest.raises(ua.UaStatusCodeError) as call:
            await pk.execute.call_method(f"{pk.p}:Reset")
        assert call.value.code == ua.StatusCodes.BadUserAccessDenied
        assert machine.state is State.STOPPED
    finally:
        await anonymous.disconnect()

    wrong = await _client(url, folder, "line", "guess")
    with pytest.raises(ua.UaStatusCodeError):
        await wrong.connect()
    with contextlib.suppress(Exception):
        await wrong.disconnect()

    operator = await _client(url, folder, "line", "s3cret")
    await operator.connect()
    try:
        pk = PackML(operator)
        await pk.find(structures=False)
        await pk.execute.call_method(f"{pk.p}:Reset")
        assert machine.state is State.RESETTING
        await until("state Resetting", pk.state, lambda s: s == 15)
    finally:
        await operator.disconnect()


def test_loopback_roles_without_anonymous_commands() -> None:
    url = f"opc.tcp://127.0.0.1:{free_port()}/chipcell/"
    config = OpcUaConfig(
        enabled=True, endpoint=url, anonymous_commands_on_loopback=False,
        users=[OpcUaUser(name="op", password_env="T_OP", role="operator"),
               OpcUaUser(name="view", password_env="T_VIEW", role="viewer")])
    machine = StateMachine()
    access = StationAccess(machine)
    server = OpcUaServer(config, access, station_id="roles-1",
                         environ={"T_OP": "op-pw", "T_VIEW": "view-pw"})
    server.start()
    try:
        asyncio.run(_roles(url, machine))
    finally:
        server.close()
        access.close()


async def _roles(url: str, machine: StateMachine) -> None:
    for user, password, allowed in ((None, None, False), ("view", "view-pw", False),
                                    ("op", "op-pw", True)):
        client = Client(url, timeout=30)
        if user is not None:
            client.set_user(user)
            client.set_password(password or "")
        await client.connect()
        try:
            pk = PackML(client)
            await pk.find(structures=False)
            assert await pk.state() in (2, 15)  # readable by everyone
            if allowed:
                await pk.execute.call_method(f"{pk.p}:Reset")
                assert machine.state is State.RESETTING
            else:
                with pytest.raises(ua.UaStatusCodeError) as call:
                    await pk.execute.call_method(f"{pk.p}:Reset")
                assert call.value.code == ua.StatusCodes.BadUserAccessDenied, user
                assert machine.state is State.STOPPED
        finally:
            await client.disconnect()
