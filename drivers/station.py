"""A whole station's drivers, connected from a :class:`DriversConfig` in one call.

:meth:`Station.connect` tries every part (each axis, the CAN network, the IO board, each
camera), checks that each answers, and if any fails closes what it opened and raises one
:class:`StationConnectError` whose ``failures`` names every failed part. The axes it hands out
are guarded (:mod:`drivers.safety`): every move is checked before anything is sent.

Watchdogs: the CAN network produces the controller's heartbeat and each drive with
``watchdog_s`` > 0 watches it (CANopen 0x1016) or times out on silence (AZ ``comm_timeout``);
one :class:`drivers.modbus_link.KeepAlive` thread per Modbus link keeps idle drives inside
their timeout from connect until :meth:`Station.close`.

:meth:`Station.make_safe` is what the controller runs before it closes, on any exit.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from drivers.axis import Axis, AxisStatus, wait_all
from drivers.camera import Camera, FolderCamera, OpenCVCamera, SimCamera
from drivers.can_network import CanNetwork
from drivers.canopen_axis import CanopenAxis
from drivers.config import AxisConfig, CameraConfig, DriversConfig
from drivers.errors import CommunicationTimeout, DriverError, MotionTimeout, StationConnectError
from drivers.ioboard import IoBoard
from drivers.modbus_axis import ModbusAxis
from drivers.modbus_link import KeepAlive, ModbusLink
from drivers.safety import GuardedAxis, MotionGuard

log = logging.getLogger(__name__)

_CONNECT_ERRORS = (DriverError, ValueError, OSError)
# what a part may raise while being made safe: reported as a line, never raised
_SAFE_ERRORS = (DriverError, ValueError, OSError, RuntimeError)
KEEP_ALIVE_FRACTION = 0.25  # a keep-alive goes out after watchdog_s / 4 without a request


class Station:
    """Guarded ``axes`` ("x", "y", "z", "theta"), the ``io`` board and ``cameras``."""

    def __init__(self, axes: dict[str, GuardedAxis], io: IoBoard, cameras: dict[str, Camera],
                 guard: MotionGuard, closers: list[Callable[[], None]], *,
                 keep_alives: list[KeepAlive] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.axes: dict[str, Axis] = dict(axes)
        self.keep_alives = list(keep_alives or [])  # one per Modbus link, running
        self.io = io
        self.cameras = cameras
        self.guard = guard
        self._closers = closers
        self._clock = clock
        self._sleep = sleep

    @classmethod
    def connect(cls, config: DriversConfig, timeout: float = 5.0) -> Station:
        """Connect every part; StationConnectError lists each one that failed.

        ``timeout`` (s) bounds the CAN and camera connection checks; Modbus and IO requests
        use their configured timeouts and retries.
        """
        failures: dict[str, Exception] = {}
        closers: list[Callable[[], None]] = []
        links: dict[tuple[object, ...], tuple[ModbusLink, KeepAlive]] = {}
        raw_axes: dict[str, Axis] = {}
        network: CanNetwork | None = None

        if any(a.kind == "canopen" for a in config.axes.values()):
            c = config.can
            network = CanNetwork(c.interface, c.channel, bitrate=c.bitrate, host=c.host,
                                 port=c.port, sync_period=c.sync_period,
                                 heartbeat_s=c.heartbeat_s, master_node_id=c.master_node_id)
            try:
                network.open()
                closers.append(network.close)
            except _CONNECT_ERRORS as exc:
                failures["can"] = exc
                network = None

        for name, ac in config.axes.items():
            if ac.kind == "canopen" and network is None:
                failures[name] = failures["can"]
                continue
            try:
                axis = _build_axis(ac, links, closers, network, timeout)
                axis.status  # noqa: B018 (the drive must answer)
                raw_axes[name] = axis
            except _CONNECT_ERRORS as exc:
                failures[name] = exc

        io: IoBoard | None = None
        try:
            io = IoBoard.open(config.io.port, config.io.baudrate, config.io.timeout,
                              config.io.retries)
            closers.append(io.close)
            io.ping()
        except _CONNECT_ERRORS as exc:
            failures["io"] = exc

        cameras: dict[str, Camera] = {}
        for name, cc in config.cameras.items():
            try:
                cam = _build_camera(cc, timeout)
                closers.append(cam.close)
                cameras[name] = cam
            except _CONNECT_ERRORS as exc:
                failures[f"camera.{name}"] = exc

        guard = MotionGuard(config.safety.limits, z_axis=config.safety.z_axis,
                            xy_axes=config.safety.xy_axes, z_safe=config.safety.z_safe,
                            xy_window=config.safety.xy_window,
                            require_homing=config.safety.require_homing)
        guarded: dict[str, GuardedAxis] = {}
        if not failures:
            try:
                guarded = {name: guard.wrap(axis) for name, axis in raw_axes.items()}
                guard.sync()
            except _CONNECT_ERRORS as exc:
                failures["safety"] = exc
        if failures or io is None:
            _close_all(closers)
            raise StationConnectError(failures)
        return cls(guarded, io, cameras, guard, closers,
                   keep_alives=[keeper for _, keeper in links.values()])

    def enable_all(self) -> None:
        """Enable every axis."""
        for axis in self.axes.values():
            axis.enable()

    def home_all(self, timeout: float = 30.0, order: tuple[str, ...] = ("z", "x", "y", "theta"),
                 cancel: threading.Event | None = None) -> None:
        """Home Z first (so X/Y may move), then the others in ``order`` (MotionCancelled once
        ``cancel`` is set)."""
        names = [n for n in order if n in self.axes] + [n for n in self.axes if n not in order]
        for name in names:
            self.axes[name].home(timeout, cancel)

    def wait_all(self, timeout: float, cancel: threading.Event | None = None) -> None:
        """Wait until every axis is in position (MotionCancelled once ``cancel`` is set)."""
        wait_all(self.axes.values(), timeout, cancel=cancel)

    def make_safe(self, z_up_to: float | None, timeout: float = 2.0) -> list[str]:
        """Bring the machine to a safe stand, as far as each part answers; never raises for a
        part that fails.

        1. Quick-stop every axis, Z first, each one even if another fails.
        2. Wait until the stopped axes stand still (``timeout`` s for all).
        3. If ``z_up_to`` (mm) is given and Z is homed, enabled, not in alarm and below it:
           move Z (only Z, no X/Y motion) up to it and wait (``timeout`` s).

        The IO board is not touched: vacuum and blow-off stay as they are (a held die stays
        held). Returns one human line per action or failure, e.g. ``"x: quick stop"``,
        ``"z: raised to -0.5 mm"``, ``"theta: no answer (CommunicationTimeout: ...)"``.
        :meth:`close` still only closes the connections: call this first.
        """
        lines: list[str] = []
        z_name = self.guard.z_axis
        names = sorted(self.axes, key=lambda n: n != z_name)  # Z first, then config order
        stopped: list[str] = []
        for name in names:
            try:
                self.axes[name].quick_stop()
            except _SAFE_ERRORS as exc:
                lines.append(f"{name}: {_failure('quick stop', exc)}")
            else:
                stopped.append(name)
                lines.append(f"{name}: quick stop")
        still = self._wait_still(stopped, timeout, lines)
        z = self.axes.get(z_name)
        if z_up_to is not None and z is not None and z_name in still:
            lines.append(self._raise_z(z, still[z_name], z_up_to, timeout))
        return lines

    def _wait_still(self, names: list[str], timeout: float, lines: list[str]
                    ) -> dict[str, AxisStatus]:
        """Poll ``names`` until each stands still; their last status, for those that do."""
        deadline = self._clock() + timeout
        pending = list(names)
        still: dict[str, AxisStatus] = {}
        alarmed: set[str] = set()
        while pending:
            for name in list(pending):
                try:
                    status = self.axes[name].status
                except _SAFE_ERRORS as exc:
                    pending.remove(name)
                    lines.append(f"{name}: {_failure('status', exc)}")
                    continue
                if status.alarm_code and name not in alarmed:
                    alarmed.add(name)
                    lines.append(f"{name}: drive alarm 0x{status.alarm_code:04X} "
                                 f"({status.alarm_text}) at {status.position:g} "
                                 f"{self.axes[name].unit}")
                if not status.moving:
                    pending.remove(name)
                    still[name] = status
            if not pending:
                break
            if self._clock() > deadline:
                for name in pending:
                    lines.append(f"{name}: still moving {timeout:g} s after the quick stop")
                break
            self._sleep(0.005)
        return still

    def _raise_z(self, z: Axis, status: AxisStatus, z_up_to: float, timeout: float) -> str:
        name = z.name
        if not status.homed:
            return f"{name}: not raised (not homed)"
        if not status.enabled:
            return f"{name}: not raised (not enabled)"
        if status.alarm_code:
            return f"{name}: not raised (drive alarm 0x{status.alarm_code:04X})"
        if status.position >= z_up_to - z.tolerance:
            return f"{name}: not raised (at {status.position:g} {z.unit}, at or above " \
                   f"{z_up_to:g})"
        try:
            z.move_to(z_up_to)
            z.wait_in_position(timeout)
        except MotionTimeout:
            return f"{name}: raising to {z_up_to:g} {z.unit} did not finish within {timeout:g} s"
        except _SAFE_ERRORS as exc:
            return f"{name}: {_failure(f'raise to {z_up_to:g} {z.unit}', exc)}"
        return f"{name}: raised to {z_up_to:g} {z.unit}"

    def close(self) -> None:
        """Close axes, buses, the IO board and cameras (stops the keep-alive threads first; a
        polite close switches the drives' watchdogs off). Safe to call twice."""
        closers, self._closers = self._closers, []
        _close_all(closers)

    def __enter__(self) -> Station:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _close_all(closers: list[Callable[[], None]]) -> None:
    for close in reversed(closers):
        try:
            close()
        except _CONNECT_ERRORS as exc:
            log.warning("error while closing: %s", exc)


def _failure(what: str, exc: BaseException) -> str:
    """``"no answer (CommunicationTimeout: ...)"`` or ``"<what> failed (Error: ...)"``."""
    kind = "no answer" if isinstance(exc, CommunicationTimeout) and not isinstance(
        exc, MotionTimeout) else f"{what} failed"
    return f"{kind} ({type(exc).__name__}: {exc})"


def _build_axis(ac: AxisConfig, links: dict[tuple[object, ...], tuple[ModbusLink, KeepAlive]],
                closers: list[Callable[[], None]], network: CanNetwork | None,
                timeout: float) -> Axis:
    common: dict[str, Any] = dict(unit=ac.unit, scale=ac.scale,
                                  default_velocity=ac.default_velocity,
                                  default_accel=ac.default_accel, tolerance=ac.tolerance,
                                  watchdog_s=ac.watchdog_s)
    if ac.modbus is not None:
        m = ac.modbus
        if m.link_key not in links:
            if m.transport == "tcp":
                link = ModbusLink.tcp(m.host, m.port, m.timeout, m.retries)
            else:
                link = ModbusLink.rtu(m.device, m.baudrate, m.parity, m.stopbits, m.timeout,
                                      m.retries)
            keeper = KeepAlive(link)
            links[m.link_key] = (link, keeper)
            closers.append(link.close)
            closers.append(keeper.stop)  # closed in reverse: the thread stops before the link
        link, keeper = links[m.link_key]
        drive = ModbusAxis(ac.name, link, m.device_id, register_map=m.register_map,
                           operating_current=m.operating_current, **common)
        drive.connect()
        closers.append(drive.close)  # switches the drive's watchdog off again
        if drive.watchdog_s > 0:
            keeper.add(m.device_id, drive.watchdog_s * KEEP_ALIVE_FRACTION, drive.keep_alive,
                       ac.name)
            keeper.start()
        return drive
    if ac.canopen is None or network is None:
        raise ValueError(f"axis {ac.name}: no backend configured")
    c = ac.canopen
    axis = CanopenAxis(ac.name, network, c.node_id, eds=c.eds, homing_method=c.homing_method,
                       sdo_timeout=c.sdo_timeout, retries=c.retries, ack_timeout=c.ack_timeout,
                       status_timeout=c.status_timeout, **common)
    axis.connect()
    closers.append(axis.close)
    return axis


def _build_camera(cc: CameraConfig, timeout: float) -> Camera:
    if cc.kind == "sim":
        return SimCamera(cc.host, cc.port, cc.camera, name=cc.name, connect_timeout=timeout)
    if cc.kind == "opencv":
        return OpenCVCamera(cc.source, name=cc.name, width=cc.width, height=cc.height,
                            open_timeout=timeout)
    return FolderCamera(cc.path, cc.loop, name=cc.name)

