"""A whole station's drivers, connected from a :class:`DriversConfig` in one call.

:meth:`Station.connect` tries every part (each axis, the CAN network, the IO board, each
camera), checks that each answers, and if any fails closes what it opened and raises one
:class:`StationConnectError` whose ``failures`` names every failed part. The axes it hands out
are guarded (:mod:`drivers.safety`): every move is checked before anything is sent.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from drivers.axis import Axis, wait_all
from drivers.camera import Camera, FolderCamera, OpenCVCamera, SimCamera
from drivers.can_network import CanNetwork
from drivers.canopen_axis import CanopenAxis
from drivers.config import AxisConfig, CameraConfig, DriversConfig
from drivers.errors import DriverError, StationConnectError
from drivers.ioboard import IoBoard
from drivers.modbus_axis import ModbusAxis
from drivers.modbus_link import ModbusLink
from drivers.safety import GuardedAxis, MotionGuard

log = logging.getLogger(__name__)

_CONNECT_ERRORS = (DriverError, ValueError, OSError)


class Station:
    """Guarded ``axes`` ("x", "y", "z", "theta"), the ``io`` board and ``cameras``."""

    def __init__(self, axes: dict[str, GuardedAxis], io: IoBoard, cameras: dict[str, Camera],
                 guard: MotionGuard, closers: list[Callable[[], None]]) -> None:
        self.axes: dict[str, Axis] = dict(axes)
        self.io = io
        self.cameras = cameras
        self.guard = guard
        self._closers = closers

    @classmethod
    def connect(cls, config: DriversConfig, timeout: float = 5.0) -> Station:
        """Connect every part; StationConnectError lists each one that failed.

        ``timeout`` (s) bounds the CAN and camera connection checks; Modbus and IO requests
        use their configured timeouts and retries.
        """
        failures: dict[str, Exception] = {}
        closers: list[Callable[[], None]] = []
        links: dict[tuple[object, ...], ModbusLink] = {}
        raw_axes: dict[str, Axis] = {}
        network: CanNetwork | None = None

        if any(a.kind == "canopen" for a in config.axes.values()):
            c = config.can
            network = CanNetwork(c.interface, c.channel, bitrate=c.bitrate, host=c.host,
                                 port=c.port, sync_period=c.sync_period)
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
        return cls(guarded, io, cameras, guard, closers)

    def enable_all(self) -> None:
        """Enable every axis."""
        for axis in self.axes.values():
            axis.enable()

    def home_all(self, timeout: float = 30.0, order: tuple[str, ...] = ("z", "x", "y", "theta")
                 ) -> None:
        """Home Z first (so X/Y may move), then the others in ``order``."""
        names = [n for n in order if n in self.axes] + [n for n in self.axes if n not in order]
        for name in names:
            self.axes[name].home(timeout)

    def wait_all(self, timeout: float) -> None:
        """Wait until every axis is in position."""
        wait_all(self.axes.values(), timeout)

    def close(self) -> None:
        """Close axes, buses, the IO board and cameras. Safe to call twice."""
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


def _build_axis(ac: AxisConfig, links: dict[tuple[object, ...], ModbusLink],
                closers: list[Callable[[], None]], network: CanNetwork | None,
                timeout: float) -> Axis:
    common: dict[str, Any] = dict(unit=ac.unit, scale=ac.scale,
                                  default_velocity=ac.default_velocity,
                                  default_accel=ac.default_accel, tolerance=ac.tolerance)
    if ac.modbus is not None:
        m = ac.modbus
        link = links.get(m.link_key)
        if link is None:
            if m.transport == "tcp":
                link = ModbusLink.tcp(m.host, m.port, m.timeout, m.retries)
            else:
                link = ModbusLink.rtu(m.device, m.baudrate, m.parity, m.stopbits, m.timeout,
                                      m.retries)
            links[m.link_key] = link
            closers.append(link.close)
        return ModbusAxis(ac.name, link, m.device_id, register_map=m.register_map,
                          operating_current=m.operating_current, **common)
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

