"""Build raw driver objects against a running ``chipcell-sim`` (for the integration tests and
the benchmark): one backend = (bus, axis name). Everything built is closed by the context
manager, so no socket, thread or serial port outlives a test."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

from controller.demo.ready import MACHINE_AXES
from drivers.axis import Axis
from drivers.can_network import CanNetwork
from drivers.canopen_axis import CanopenAxis
from drivers.modbus_axis import ModbusAxis
from drivers.modbus_link import ModbusLink

BACKENDS: tuple[tuple[str, str], ...] = (
    ("modbus-tcp", "x"), ("modbus-tcp", "y"), ("modbus-rtu", "x"), ("modbus-rtu", "y"),
    ("canopen-socketcand", "z"), ("canopen-socketcand", "theta"),
    ("canopen-slcan", "z"), ("canopen-slcan", "theta"),
)


def modbus_link(ready: dict[str, Any], transport: str, timeout: float = 0.25,
                retries: int = 2) -> ModbusLink:
    mb = ready["modbus"]
    if transport == "tcp":
        return ModbusLink.tcp(mb["tcp"]["host"], mb["tcp"]["port"], timeout, retries)
    return ModbusLink.rtu(mb["rtu"]["port"], mb["rtu"]["baudrate"], timeout=timeout,
                          retries=retries)


def can_network(ready: dict[str, Any], interface: str) -> CanNetwork:
    cn = ready["can"]
    if interface == "socketcand":
        sc = cn["socketcand"]
        return CanNetwork("socketcand", sc["channel"], host=sc["host"], port=sc["port"],
                          bitrate=cn["bitrate"])
    return CanNetwork("slcan", cn["slcan"]["port"], bitrate=cn["bitrate"])


@contextlib.contextmanager
def sim_axis(ready: dict[str, Any], backend: str, name: str, **options: Any) -> Iterator[Axis]:
    """A raw (unguarded) axis ``name`` over ``backend``; ``options`` go to the link/axis."""
    m = MACHINE_AXES[name]
    common = dict(unit=m["unit"], scale=m["scale"], default_velocity=m["v"],
                  default_accel=m["a"])
    with contextlib.ExitStack() as stack:
        if backend.startswith("modbus"):
            link = modbus_link(ready, backend.split("-")[1],
                               timeout=options.pop("timeout", 0.25),
                               retries=options.pop("retries", 2))
            stack.callback(link.close)
            drive = ModbusAxis(name, link, ready["modbus"]["devices"][name], **common,
                               **options)
            drive.connect()  # writes the comm_timeout when given a watchdog_s
            stack.callback(drive.close)
            yield drive
        else:
            net = can_network(ready, backend.split("-")[1]).open()
            stack.callback(net.close)
            axis = CanopenAxis(name, net, ready["can"]["nodes"][name], eds=ready["can"]["eds"],
                               **common, **options)
            axis.connect()
            stack.callback(axis.close)
            yield axis
