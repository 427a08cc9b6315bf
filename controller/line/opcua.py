"""OPC UA server with the PackML structure of OPC 30050 over :class:`StationAccess` (asyncua).

:func:`start_opcua` serves ``[opcua]`` (:mod:`.opcua_config`) and returns the closer. The
server runs its own asyncio loop in a daemon thread of the controller process. It never
blocks the state machine: station events (``StationAccess.subscribe``) are handed to the loop
with ``call_soon_threadsafe`` and the loop re-reads ``StationAccess.status()`` in an executor
thread after each batch of events and at least every :data:`REFRESH_S` s (speed, counters).
Method calls run ``StationAccess.command`` in an executor thread too.

Address space (namespaces: PackML ``http://opcfoundation.org/UA/PackML/``, DI
``http://opcfoundation.org/UA/DI/``, Machinery ``http://opcfoundation.org/UA/Machinery/``,
and this station's ``urn:chipcell:<station id>`` for the node ids and vendor additions)::

    Objects/PackMLObjects/<station id>            (PackMLBaseObjectType structure)
        TagID, PackMLVersion                      properties
        Status/UnitModeCurrent                    Int32: 1 Produce, 2 Maintenance, 3 Manual
        Status/UnitSupportedModes                 Int32[] [1, 2, 3]
        Status/CurMachSpeed                       Float, placed units per hour (UPH)
        Status/StateChangeInProcess               Boolean: an acting state
        Status/EquipmentBlocked                   Boolean, always false (no downstream model)
        Status/EquipmentStarved                   Boolean: out of dies or sites (wafer_request,
                                                  substrate_full) until the next unit
        Status/StateCurrent      (vendor)         Int32, TR88 state number
        Status/LastCommandResult (vendor)         String: "Hold accepted" or the refusal reason
        Admin/ProdProcessedCount                  PackMLCountDataType[1]: units with a result
        Admin/ProdDefectiveCount                  PackMLCountDataType[1]: pick failed, dropped,
                                                  failed; Count since the last Reset, AccCount
                                                  for the whole job
        Admin/ProdPlacedCount    (vendor)         PackMLCountDataType[1]: placed (good) units
        Admin/Alarm, AlarmExtent                  PackMLAlarmDataType[]: the set alarms
        Admin/AlarmHistory, AlarmHistoryExtent    the last 32 alarms (Trigger false = cleared)
        Admin/AccTimeSinceReset                   Int32 s since the last Reset (or start)
        BaseStateMachine/CurrentState             LocalizedText (+ Number property)
        BaseStateMachine/Abort(), Clear()
        BaseStateMachine/MachineState/CurrentState, Stop()
        BaseStateMachine/MachineState/ExecuteState/CurrentState,
            Reset(), Start(), Hold(), Unhold(), Suspend(), Unsuspend()
        SetUnitMode(UnitMode Int32)
    Objects/Machines/<station id>/Identification  (OPC 40001-1 Machinery identification)
        Manufacturer, Model (LocalizedText), SerialNumber, SoftwareRevision, ProductInstanceUri

The asyncua library ships no PackML or Machinery nodeset, so this builds the same structure
and browse names on base types (object types are BaseObjectType / FolderType). A refused
method returns ``BadInvalidState`` (state table, mode or interlock guard), ``BadInvalidArgument``
(unknown unit mode) or ``BadUserAccessDenied`` (a session that may only read), and writes the
reason to ``Status/LastCommandResult``.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from asyncua import Server, ua
from asyncua.common.node import Node
from asyncua.common.structures104 import load_custom_struct, new_struct, new_struct_field
from asyncua.crypto.permission_rules import PermissionRuleset, User, UserRole

from controller.line.opcua_config import OpcUaConfig, OpcUaConfigError, endpoint_host_port
from controller.line.opcua_model import (
    BASE_METHODS,
    EXECUTE_METHODS,
    MACHINE_METHODS,
    MODE_NUMBERS,
    Counts,
    counts_of,
    mode_of_number,
    state_levels,
)
from controller.line.secs_alarms import AlarmChange, AlarmTracker
from controller.station.access import StationAccess, StationEvent
from controller.station.states import ACTING_STATES, Command, CommandRefused, Mode, State
from controller.version import software_version

__all__ = ["NS_DI", "NS_MACHINERY", "NS_PACKML", "OpcUaServer", "OpcUaStartError",
           "start_opcua"]

log = logging.getLogger(__name__)

NS_PACKML = "http://opcfoundation.org/UA/PackML/"
NS_DI = "http://opcfoundation.org/UA/DI/"
NS_MACHINERY = "http://opcfoundation.org/UA/Machinery/"
#: Status, speed and counters are re-read at least this often (s).
REFRESH_S = 1.0
#: Alarms kept in Admin/AlarmHistory.
ALARM_HISTORY = 32
#: How long start() waits for the server to listen, and close() for it to stop (s):
#: building the standard address space takes 2-15 s on a loaded 2-core machine.
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 60.0

_READ_REQUESTS = frozenset(ua.NodeId(ua.Int32(i)) for i in (
    ua.ObjectIds.CreateSessionRequest_Encoding_DefaultBinary,
    ua.ObjectIds.CloseSessionRequest_Encoding_DefaultBinary,
    ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary,
    ua.ObjectIds.ReadRequest_Encoding_DefaultBinary,
    ua.ObjectIds.BrowseRequest_Encoding_DefaultBinary,
    ua.ObjectIds.BrowseNextRequest_Encoding_DefaultBinary,
    ua.ObjectIds.GetEndpointsRequest_Encoding_DefaultBinary,
    ua.ObjectIds.FindServersRequest_Encoding_DefaultBinary,
    ua.ObjectIds.TranslateBrowsePathsToNodeIdsRequest_Encoding_DefaultBinary,
    ua.ObjectIds.CreateSubscriptionRequest_Encoding_DefaultBinary,
    ua.ObjectIds.ModifySubscriptionRequest_Encoding_DefaultBinary,
    ua.ObjectIds.DeleteSubscriptionsRequest_Encoding_DefaultBinary,
    ua.ObjectIds.TransferSubscriptionsRequest_Encoding_DefaultBinary,
    ua.ObjectIds.CreateMonitoredItemsRequest_Encoding_DefaultBinary,
    ua.ObjectIds.ModifyMonitoredItemsRequest_Encoding_DefaultBinary,
    ua.ObjectIds.DeleteMonitoredItemsRequest_Encoding_DefaultBinary,
    ua.ObjectIds.HistoryReadRequest_Encoding_DefaultBinary,
    ua.ObjectIds.PublishRequest_Encoding_DefaultBinary,
    ua.ObjectIds.RepublishRequest_Encoding_DefaultBinary,
    ua.ObjectIds.CloseSecureChannelRequest_Encoding_DefaultBinary,
    ua.ObjectIds.SetMonitoringModeRequest_Encoding_DefaultBinary,
    ua.ObjectIds.SetPublishingModeRequest_Encoding_DefaultBinary,
    ua.ObjectIds.RegisterNodesRequest_Encoding_DefaultBinary,
    ua.ObjectIds.UnregisterNodesRequest_Encoding_DefaultBinary,
))
_CALL = ua.NodeId(ua.Int32(ua.ObjectIds.CallRequest_Encoding_DefaultBinary))


def _status(code: int) -> ua.StatusCode:
    return ua.StatusCode(ua.UInt32(code))


class OpcUaStartError(RuntimeError):
    """The OPC UA server did not start (port in use, unreadable certificate, timeout)."""


@dataclass
class _Login(User):
    """A session's user; ``operator``: may call the methods."""

    operator: bool = False


class _Users:
    """asyncua user manager: anonymous (if allowed) and the configured logins."""

    def __init__(self, passwords: Mapping[str, str], operators: set[str],
                 anonymous: bool, anonymous_operator: bool) -> None:
        self._passwords = dict(passwords)
        self._operators = operators
        self._anonymous = anonymous
        self._anonymous_operator = anonymous_operator

    def get_user(self, iserver: Any, username: str | None = None, password: str | None = None,
                 certificate: Any = None) -> User | None:
        del iserver, certificate
        if username is None:
            if not self._anonymous:
                return None
            return _Login(role=UserRole.Anonymous, operator=self._anonymous_operator)
        expected = self._passwords.get(username)
        given = password or ""
        if expected is None or not hmac.compare_digest(expected.encode(), given.encode()):
            log.warning("opcua: login refused for user %r", username)
            return None
        return _Login(role=UserRole.User, name=username, operator=username in self._operators)


class _Rules(PermissionRuleset):
    """Reading for every session; Call for operators only; no Write, no node management."""

    def check_validity(self, user: Any, action_type_id: Any, body: Any) -> bool:
        del body
        if action_type_id in _READ_REQUESTS:
            return True
        if action_type_id == _CALL:
            return bool(getattr(user, "operator", False))
        return False  # Write (nothing is writable), AddNodes, DeleteNodes, ...


class OpcUaServer:
    """The PackML server for ``access``; :meth:`start` it, :meth:`close` it."""

    def __init__(self, config: OpcUaConfig, access: StationAccess, *, station_id: str = "",
                 base: Path | None = None, environ: Mapping[str, str] | None = None) -> None:
        self.config = config
        self.access = access
        self.station_id = station_id or "chipcell"
        self._base = base
        self._environ = environ
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queue: asyncio.Queue[StationEvent] | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._closing = threading.Event()
        self._announce: Callable[[str], None] | None = None
        self._error: BaseException | None = None
        self._unsubscribe: Callable[[], None] | None = None
        self._nodes: dict[str, Node] = {}
        self._alarms = AlarmTracker()
        self._history: deque[AlarmChange] = deque(maxlen=ALARM_HISTORY)
        self._baseline = Counts(0, 0, 0)
        self._reset_pending = False
        self._reset_time = time.time()
        self._starved = False
        self._structs: dict[str, type] = {}
        self._struct_ids: dict[str, ua.NodeId] = {}

    # ---- life ----------------------------------------------------------------------------
    def check(self) -> dict[str, str]:
        """Check what the config needs at start (security off loopback, files, passwords);
        returns the passwords; :class:`OpcUaConfigError` naming the key otherwise."""
        cfg = self.config
        host, _port = endpoint_host_port(cfg.endpoint)
        if not cfg.loopback:
            if not (cfg.certificate and cfg.private_key):
                raise OpcUaConfigError(
                    f"opcua.certificate: endpoint host {host} is not loopback: a certificate "
                    "and private_key (Basic256Sha256 Sign&Encrypt) are required")
            if not cfg.users:
                raise OpcUaConfigError(
                    f"opcua.users: endpoint host {host} is not loopback: at least one user "
                    "login is required")
        for key in ("certificate", "private_key"):
            value = getattr(cfg, key)
            if value and not cfg.resolve_path(value, self._base).is_file():
                raise OpcUaConfigError(f"opcua.{key}: no such file "
                                       f"{cfg.resolve_path(value, self._base)}")
        return cfg.passwords(self._environ)

    def start(self, wait: bool = True, announce: Callable[[str], None] | None = None) -> str:
        """Start serving; returns the endpoint URL. The config check and a test bind of the
        endpoint's port are done at once: OpcUaConfigError for a config that may not be
        served, OpcUaStartError when the port is taken. With ``wait`` (default) it returns
        once the server listens (OpcUaStartError if it cannot); without, at once, and
        ``announce`` gets the line saying that it listens, or why it could not start."""
        passwords = self.check()
        host, port = endpoint_host_port(self.config.endpoint)
        probe = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
        try:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind((host, port))
        except OSError as exc:
            raise OpcUaStartError(f"opcua.endpoint: cannot listen on {host}:{port}: "
                                  f"{exc.strerror or exc}") from exc
        finally:
            probe.close()
        self._announce = announce
        self._thread = threading.Thread(target=self._run, args=(passwords,),
                                        name="opcua-server", daemon=True)
        self._thread.start()
        if not wait:
            return self.config.endpoint
        if not self._ready.wait(START_TIMEOUT_S):
            self.close()
            raise OpcUaStartError(f"opcua: server not listening after {START_TIMEOUT_S} s")
        if self._error is not None:
            err = self._error
            self.close()
            raise OpcUaStartError(f"opcua.endpoint: cannot serve {self.config.endpoint}: "
                                  f"{type(err).__name__}: {err}") from err
        return self.config.endpoint

    def close(self) -> None:
        """Stop the server and its thread (idempotent); also while it is still starting."""
        self._closing.set()
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None:
            with contextlib.suppress(RuntimeError):  # the loop has closed already
                loop.call_soon_threadsafe(stop.set)
        if self._thread is not None:
            self._thread.join(STOP_TIMEOUT_S)
            if self._thread.is_alive():
                log.warning("opcua: server thread did not stop within %s s", STOP_TIMEOUT_S)
            self._thread = None

    def _run(self, passwords: dict[str, str]) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main(passwords))
        except BaseException as exc:  # reported to start() or announced; logged after
            if not self._ready.is_set():
                self._error = exc
                if self._announce is not None:
                    self._announce(f"OPC UA server not started: cannot serve "
                                   f"{self.config.endpoint}: {type(exc).__name__}: {exc}")
            else:
                log.exception("opcua: server loop failed")
        finally:
            self._ready.set()
            try:
                loop.run_until_complete(loop.shutdown_default_executor())
            finally:
                loop.close()

    async def _main(self, passwords: dict[str, str]) -> None:
        self._queue = asyncio.Queue()
        self._stop = asyncio.Event()
        server = await self._build(passwords)
        if self._closing.is_set():
            return
        await server.start()
        try:
            loop = asyncio.get_running_loop()
            queue = self._queue

            def hand_over(event: StationEvent) -> None:
                with contextlib.suppress(RuntimeError):  # the loop has closed meanwhile
                    loop.call_soon_threadsafe(queue.put_nowait, event)

            if not self._closing.is_set():
                self._unsubscribe = self.access.subscribe(hand_over)
            await self._refresh([])
            self._ready.set()
            if self._announce is not None:
                self._announce(self.ready_line())
            await self._serve()
        finally:
            await server.stop()

    def ready_line(self) -> str:
        """"OPC UA PackML server on URL (security)"."""
        cfg = self.config
        security = (["no security"] if cfg.loopback else []) + (
            ["Basic256Sha256 Sign&Encrypt"] if cfg.certificate else [])
        return f"OPC UA PackML server on {cfg.endpoint} ({' + '.join(security)})"

    async def _serve(self) -> None:
        assert self._queue is not None and self._stop is not None
        queue, stop = self._queue, self._stop
        while not (stop.is_set() or self._closing.is_set()):
            events: list[StationEvent] = []
            getter = asyncio.ensure_future(queue.get())
            stopper = asyncio.ensure_future(stop.wait())
            done, _ = await asyncio.wait({getter, stopper}, timeout=REFRESH_S,
                                         return_when=asyncio.FIRST_COMPLETED)
            for task in (getter, stopper):
                if task not in done:
                    task.cancel()
            if getter in done:
                events.append(getter.result())
            while not queue.empty():
                events.append(queue.get_nowait())
            if stop.is_set():
                break
            try:
                await self._refresh(events)
            except Exception:  # a status read failed (closing journal): next round
                log.exception("opcua: status refresh failed")

    # ---- address space -------------------------------------------------------------------
    async def _build(self, passwords: dict[str, str]) -> Server:
        cfg = self.config
        operators = {u.name for u in cfg.users if u.role == "operator"}
        users = _Users(passwords, operators, cfg.allow_anonymous_read,
                       cfg.loopback and cfg.anonymous_commands_on_loopback)
        server = Server(user_manager=users)  # type: ignore[arg-type]
        await server.init()
        server.set_endpoint(cfg.endpoint)
        server.set_server_name(f"chipcell {self.station_id}")
        await server.set_application_uri(f"urn:chipcell:{self.station_id}")
        policies = []
        if cfg.loopback:
            policies.append(ua.SecurityPolicyType.NoSecurity)
        if cfg.certificate:
            await server.load_certificate(str(cfg.resolve_path(cfg.certificate, self._base)))
            await server.load_private_key(str(cfg.resolve_path(cfg.private_key, self._base)))
            policies.append(ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt)
        server.set_security_policy(policies, permission_ruleset=_Rules())  # type: ignore[arg-type]
        tokens: list[type] = []
        if cfg.allow_anonymous_read:
            tokens.append(ua.AnonymousIdentityToken)
        if cfg.users:
            tokens.append(ua.UserNameIdentityToken)
        server.set_identity_tokens(tokens)
        await self._address_space(server)
        return server

    async def _address_space(self, server: Server) -> None:
        p = await server.register_namespace(NS_PACKML)
        di = await server.register_namespace(NS_DI)
        mach = await server.register_namespace(NS_MACHINERY)
        v = await server.register_namespace(f"urn:chipcell:{self.station_id}")
        await self._struct_types(server, p)

        def nid(path: str) -> ua.NodeId:
            return ua.NodeId(ua.String(path), ua.Int16(v))

        folder = await server.nodes.objects.add_folder(nid("PackMLObjects"),
                                                       ua.QualifiedName("PackMLObjects", p))
        root = await folder.add_object(nid("PackML"), ua.QualifiedName(self.station_id, v))
        await root.add_property(nid("PackML.TagID"), ua.QualifiedName("TagID", p),
                                self.station_id, ua.VariantType.String)
        await root.add_property(nid("PackML.PackMLVersion"),
                                ua.QualifiedName("PackMLVersion", p),
                                "ISA-TR88.00.02-2015 (OPC 30050 1.01 structure)",
                                ua.VariantType.String)
        status = await root.add_object(nid("PackML.Status"), ua.QualifiedName("Status", p))
        admin = await root.add_object(nid("PackML.Admin"), ua.QualifiedName("Admin", p))

        async def var(parent: Node, path: str, name: str, ns: int, value: Any,
                      vtype: ua.VariantType, datatype: ua.NodeId | None = None) -> Node:
            node = await parent.add_variable(nid(path), ua.QualifiedName(name, ns), value,
                                             vtype, datatype)
            self._nodes[path] = node
            return node

        S = "PackML.Status."
        await var(status, S + "UnitModeCurrent", "UnitModeCurrent", p, 1, ua.VariantType.Int32)
        await status.add_property(nid(S + "UnitSupportedModes"),
                                  ua.QualifiedName("UnitSupportedModes", p),
                                  sorted(MODE_NUMBERS.values()), ua.VariantType.Int32)
        await var(status, S + "CurMachSpeed", "CurMachSpeed", p, 0.0, ua.VariantType.Float)
        await var(status, S + "StateChangeInProcess", "StateChangeInProcess", p, False,
                  ua.VariantType.Boolean)
        await var(status, S + "EquipmentBlocked", "EquipmentBlocked", p, False,
                  ua.VariantType.Boolean)
        await var(status, S + "EquipmentStarved", "EquipmentStarved", p, False,
                  ua.VariantType.Boolean)
        await var(status, S + "StateCurrent", "StateCurrent", v, 0, ua.VariantType.Int32)
        await var(status, S + "LastCommandResult", "LastCommandResult", v, "",
                  ua.VariantType.String)

        A = "PackML.Admin."
        count_t = self._structs["PackMLCountDataType"]
        count_dt = self._struct_ids["PackMLCountDataType"]
        alarm_dt = self._struct_ids["PackMLAlarmDataType"]
        for name, ns in (("ProdProcessedCount", p), ("ProdDefectiveCount", p),
                         ("ProdPlacedCount", v)):
            await var(admin, A + name, name, ns, [count_t()], ua.VariantType.ExtensionObject,
                      count_dt)
        await var(admin, A + "Alarm", "Alarm", p, [], ua.VariantType.ExtensionObject, alarm_dt)
        await var(admin, A + "AlarmExtent", "AlarmExtent", p, 0, ua.VariantType.Int32)
        await var(admin, A + "AlarmHistory", "AlarmHistory", p, [],
                  ua.VariantType.ExtensionObject, alarm_dt)
        await var(admin, A + "AlarmHistoryExtent", "AlarmHistoryExtent", p, ALARM_HISTORY,
                  ua.VariantType.Int32)
        await var(admin, A + "AccTimeSinceReset", "AccTimeSinceReset", p, 0,
                  ua.VariantType.Int32)

        base = await root.add_object(nid("PackML.Base"), ua.QualifiedName("BaseStateMachine", p))
        machine = await base.add_object(nid("PackML.Machine"),
                                        ua.QualifiedName("MachineState", p))
        execute = await machine.add_object(nid("PackML.Execute"),
                                           ua.QualifiedName("ExecuteState", p))
        for key, node, commands in (("Base", base, BASE_METHODS),
                                    ("Machine", machine, MACHINE_METHODS),
                                    ("Execute", execute, EXECUTE_METHODS)):
            cur = await var(node, f"PackML.{key}.CurrentState", "CurrentState", 0,
                            ua.LocalizedText(""), ua.VariantType.LocalizedText)
            number = await cur.add_property(nid(f"PackML.{key}.CurrentState.Number"),
                                            ua.QualifiedName("Number", 0), 0,
                                            ua.VariantType.UInt32)
            self._nodes[f"PackML.{key}.CurrentState.Number"] = number
            for command in commands:
                await node.add_method(nid(f"PackML.{key}.{command.value}"),
                                      ua.QualifiedName(command.value, p),
                                      self._method(command), [], [])
        arg = ua.Argument()
        arg.Name = "UnitMode"
        arg.DataType = ua.NodeId(ua.Int32(ua.ObjectIds.Int32))
        arg.ValueRank = -1
        arg.Description = ua.LocalizedText("1 Produce, 2 Maintenance, 3 Manual")
        await root.add_method(nid("PackML.SetUnitMode"), ua.QualifiedName("SetUnitMode", p),
                              self._set_unit_mode, [arg], [])

        machines = await server.nodes.objects.add_folder(nid("Machines"),
                                                         ua.QualifiedName("Machines", mach))
        station = await machines.add_object(nid("Machine"), ua.QualifiedName(self.station_id, v))
        ident = await station.add_object(nid("Machine.Identification"),
                                         ua.QualifiedName("Identification", di))
        serial = self.config.serial_number or self.station_id
        for name, value, vtype in (
                ("Manufacturer", ua.LocalizedText(self.config.manufacturer),
                 ua.VariantType.LocalizedText),
                ("Model", ua.LocalizedText(self.config.model), ua.VariantType.LocalizedText),
                ("SerialNumber", serial, ua.VariantType.String),
                ("SoftwareRevision", software_version(), ua.VariantType.String),
                ("ProductInstanceUri", f"urn:chipcell:{serial}", ua.VariantType.String)):
            await ident.add_property(nid(f"Machine.Identification.{name}"),
                                     ua.QualifiedName(name, di), value, vtype)

    async def _struct_types(self, server: Server, ns: int) -> None:
        int32, string = ua.VariantType.Int32, ua.VariantType.String
        defs = {
            "PackMLCountDataType": [
                new_struct_field("ID", int32), new_struct_field("Name", string),
                new_struct_field("Unit", string), new_struct_field("Count", int32),
                new_struct_field("AccCount", int32)],
            "PackMLAlarmDataType": [
                new_struct_field("ID", int32), new_struct_field("Value", int32),
                new_struct_field("Message", string), new_struct_field("Category", int32),
                new_struct_field("DateTime", ua.VariantType.DateTime),
                new_struct_field("AckDateTime", ua.VariantType.DateTime),
                new_struct_field("Trigger", ua.VariantType.Boolean)],
        }
        for name, fields in defs.items():
            node, _encodings = await new_struct(server, ns, name, fields)
            self._struct_ids[name] = node.nodeid
            self._structs[name] = await load_custom_struct(node)  # only ours: cheap

    # ---- methods -------------------------------------------------------------------------
    def _method(self, command: Command) -> Callable[..., Any]:
        async def call(parent: ua.NodeId) -> Any:
            del parent
            return await self._command(command)

        return call

    async def _command(self, command: Command) -> Any:
        loop = asyncio.get_running_loop()
        try:
            state = await loop.run_in_executor(None, self.access.command, command, "opcua")
        except CommandRefused as exc:
            await self._write("PackML.Status.LastCommandResult", str(exc), ua.VariantType.String)
            log.info("opcua: %s", exc)
            return _status(ua.StatusCodes.BadInvalidState)
        await self._write("PackML.Status.LastCommandResult",
                          f"{command.value} accepted: state {state.value}", ua.VariantType.String)
        return []

    async def _set_unit_mode(self, parent: ua.NodeId, mode_number: Any) -> Any:
        del parent
        loop = asyncio.get_running_loop()
        number = mode_number.Value if isinstance(mode_number, ua.Variant) else mode_number
        try:
            mode = mode_of_number(int(number))
        except (TypeError, ValueError) as exc:
            await self._write("PackML.Status.LastCommandResult", str(exc), ua.VariantType.String)
            return _status(ua.StatusCodes.BadInvalidArgument)
        try:
            await loop.run_in_executor(None, self.access.set_mode, mode, "opcua")
        except CommandRefused as exc:
            await self._write("PackML.Status.LastCommandResult", str(exc), ua.VariantType.String)
            return _status(ua.StatusCodes.BadInvalidState)
        await self._write("PackML.Status.LastCommandResult",
                          f"SetUnitMode accepted: mode {mode.value}", ua.VariantType.String)
        return []

    # ---- values --------------------------------------------------------------------------
    async def _write(self, path: str, value: Any, vtype: ua.VariantType) -> None:
        await self._nodes[path].write_value(ua.Variant(value, vtype))

    async def _refresh(self, events: list[StationEvent]) -> None:
        for ev in events:
            for change in self._alarms.apply(ev.kind, ev.data, ev.time):
                self._history.append(change)
            if ev.kind == "state" and ev.data.get("target") == State.RESETTING.value:
                self._reset_pending = True
                self._reset_time = ev.time
            if ev.kind == "event" and ev.data.get("kind") in ("wafer_request", "substrate_full"):
                self._starved = True
            elif ev.kind == "unit":
                self._starved = False
        loop = asyncio.get_running_loop()
        status = await loop.run_in_executor(None, self.access.status)
        state = State.parse(status["state"])
        mode = Mode.parse(status["mode"])
        counts = counts_of(status)
        if self._reset_pending:
            self._baseline, self._reset_pending = counts, False
        since = counts.minus(self._baseline)
        levels = state_levels(state)
        I32, B = ua.VariantType.Int32, ua.VariantType.Boolean
        S, A = "PackML.Status.", "PackML.Admin."
        await self._write(S + "StateCurrent", levels.number, I32)
        await self._write(S + "UnitModeCurrent", MODE_NUMBERS[mode], I32)
        await self._write(S + "CurMachSpeed", float(status.get("uph") or 0.0),
                          ua.VariantType.Float)
        await self._write(S + "StateChangeInProcess", state in ACTING_STATES, B)
        await self._write(S + "EquipmentStarved", self._starved, B)
        for key, name in (("Base", levels.base), ("Machine", levels.machine),
                          ("Execute", levels.execute)):
            await self._write(f"PackML.{key}.CurrentState", ua.LocalizedText(name),
                              ua.VariantType.LocalizedText)
            await self._write(f"PackML.{key}.CurrentState.Number",
                              levels.number if name == state.value else 0, ua.VariantType.UInt32)
        count_t = self._structs["PackMLCountDataType"]
        for name, now, acc in (("ProdProcessedCount", since.processed, counts.processed),
                               ("ProdDefectiveCount", since.defective, counts.defective),
                               ("ProdPlacedCount", since.placed, counts.placed)):
            value = [count_t(ID=1, Name=name[4:-5].lower(), Unit="units", Count=now,
                             AccCount=acc)]
            await self._write(A + name, value, ua.VariantType.ExtensionObject)
        active = self._alarms.active
        await self._write(A + "Alarm", [self._alarm(c, True) for c in active],
                          ua.VariantType.ExtensionObject)
        await self._write(A + "AlarmExtent", len(active), I32)
        history = [self._alarm(c, c in active) for c in self._history if c.on]
        await self._write(A + "AlarmHistory", history, ua.VariantType.ExtensionObject)
        await self._write(A + "AccTimeSinceReset", int(time.time() - self._reset_time), I32)

    def _alarm(self, change: AlarmChange, trigger: bool) -> Any:
        alarm_t = self._structs["PackMLAlarmDataType"]
        return alarm_t(ID=change.alarm.alid, Value=change.fault_id, Message=change.text,
                       Category=change.alarm.category,
                       DateTime=datetime.fromtimestamp(change.time, UTC),
                       AckDateTime=datetime(1601, 1, 1, tzinfo=UTC), Trigger=trigger)


def start_opcua(config: OpcUaConfig, access: StationAccess, say: Callable[[str], None], *,
                station_id: str = "", base: Path | None = None) -> Callable[[], None]:
    """Start the OPC UA server of ``config`` on ``access`` and return its closer, without
    waiting for it: building the address space takes seconds, and the job need not wait.
    The config check and the port are checked at once (OpcUaConfigError, OpcUaStartError);
    ``say`` gets "OPC UA PackML server on URL (...)" once it listens, or why it failed."""
    server = OpcUaServer(config, access, station_id=station_id, base=base)
    server.start(wait=False, announce=say)
    return server.close
