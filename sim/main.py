"""``chipcell-sim``: start the whole simulated machine and serve it until SIGTERM/SIGINT.

Prints one JSON line ``{"event": "ready", ...}`` on stdout naming every endpoint, then logs to
stderr only. Exit status: 0 after a clean stop, 2 for a bad config or option, 1 if an endpoint
cannot be opened.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from sim.clock import ScaledClock
from sim.config import CANOPEN_AXES, MODBUS_AXES, SimConfig, load_config
from sim.config_errors import SimConfigError
from sim.control import ControlServer
from sim.faults import FaultBoard
from sim.motion import Axis
from sim.pty_bridge import PtyEndpoint

if TYPE_CHECKING:
    from sim.cia402_drive import Cia402Drive
    from sim.modbus_drive import AzDrive

_log = logging.getLogger("chipcell.sim")

STALL_S = 0.05  # wall s: a tick this late means the sim itself was stalled (CPU starved)
STALL_GRACE_S = 0.02  # wall s after a stall before the drives' watchdogs are checked again


class Machine:
    """Every part of the simulated machine, built from a config; ``start()`` then ``close()``."""

    def __init__(self, config: SimConfig, truth_out: str | None = None) -> None:
        self.config = config
        self.truth_out = truth_out
        self.clock = ScaledClock(config.sim.time_scale)
        self.faults = FaultBoard(clock=self.clock.now, seed=config.sim.seed)
        self.faults.schedule(config.scheduled_faults)
        self.axes = {name: Axis(cfg, self.clock, config.physics[name])
                     for name, cfg in config.axes.items()}
        self.stop_requested = threading.Event()
        self._closers: list[Callable[[], None]] = []
        self._tick_thread: threading.Thread | None = None
        self._tick_errors = 0
        self._ticks_stop = threading.Event()
        self.ready: dict[str, Any] = {}

    def _on_close(self, closer: Callable[[], None]) -> None:
        self._closers.append(closer)

    def start(self) -> dict[str, Any]:
        """Open every endpoint and start the physics tick; returns the ready message."""
        # the protocol stacks, numpy and OpenCV load here, so a bad config fails fast
        import canopen

        from drivers.protocol.cia402 import EDS_PATH
        from sim.camera_server import CameraServer
        from sim.can_bus import CanHub, HubBus
        from sim.can_hub import SocketcandServer
        from sim.cia402_drive import Cia402Drive
        from sim.ioboard import IoBoardServer
        from sim.modbus_drive import AzDrive
        from sim.modbus_server import ModbusDriveServer
        from sim.slcan_adapter import SlcanAdapter
        from sim.world import World

        c, e = self.config, self.config.endpoints
        pty_dir = e.pty_dir or tempfile.mkdtemp(prefix="chipcell-sim-")
        if not e.pty_dir:
            self._on_close(lambda: shutil.rmtree(pty_dir, ignore_errors=True))
        else:
            Path(pty_dir).mkdir(parents=True, exist_ok=True)

        def line_rate(baud: int) -> int | None:
            return baud if e.wire_delay else None

        self.world = World(c.world, self.clock, self.axes, self.faults, c.sim.seed,
                           self.truth_out, axis_truth=self._axis_truth, profile=c.profile)
        self._on_close(self.world.close)

        self.modbus_drives = {
            name: AzDrive(self.axes[name], self.faults, name, c.drives[name].counts_per_unit)
            for name in MODBUS_AXES
        }
        self.modbus = ModbusDriveServer(
            {c.drives[n].address: d for n, d in self.modbus_drives.items()},
            host=e.host, tcp_port=e.modbus_tcp_port,
            rtu_link_path=os.path.join(pty_dir, "modbus-rtu"),
            rtu_baudrate=e.modbus_rtu_baudrate, wire_delay=e.wire_delay,
        )
        self._on_close(self.modbus.close)
        self.modbus.start()

        self.hub = CanHub(self.faults, bitrate=e.can_bitrate)
        self.network = canopen.Network(HubBus(self.hub, channel=e.can_channel))
        self.network.NOTIFIER_CYCLE = 0.05  # s: a quick exit for the receive thread
        self.network.connect()
        self._on_close(self.network.disconnect)
        self.can_drives = {
            name: Cia402Drive(self.axes[name], self.faults, name, c.drives[name].address,
                              c.drives[name].counts_per_unit, self.network)
            for name in CANOPEN_AXES
        }
        for drive in self.can_drives.values():
            self._on_close(drive.close)
            drive.start()
        self.socketcand = SocketcandServer(self.hub, e.host, e.socketcand_port, e.can_channel)
        self._on_close(self.socketcand.close)
        self.socketcand.start()
        self.slcan = SlcanAdapter(self.hub, os.path.join(pty_dir, "slcan"),
                                  line_rate(e.io_baudrate))
        self._on_close(self.slcan.close)
        self.slcan.start()

        self.io_endpoint = PtyEndpoint(os.path.join(pty_dir, "io"), line_rate(e.io_baudrate))
        self._on_close(self.io_endpoint.close)
        self.ioboard = IoBoardServer(self.world, self.faults, self.io_endpoint)
        self._on_close(self.ioboard.close)
        self.ioboard.start()

        self.camera = CameraServer(self.world, host=e.host, port=e.camera_port)
        self._on_close(self.camera.close)
        self.camera.start()

        self.control = ControlServer(self.faults, self.status, self.stop_requested.set,
                                     host=e.host, port=e.control_port,
                                     motion_log=self.motion_log)
        self._on_close(self.control.close)
        self.control.start()

        self._tick_thread = threading.Thread(target=self._tick_loop, name="sim-physics",
                                             daemon=True)
        self._tick_thread.start()
        self._on_close(self._stop_ticks)

        self.ready = {
            "event": "ready",
            "pid": os.getpid(),
            "time_scale": c.sim.time_scale,
            "profile": c.profile,
            "seed": c.sim.seed,
            "modbus": {
                "tcp": {"host": e.host, "port": self.modbus.tcp_port},
                "rtu": {"port": self.modbus.rtu_path, "baudrate": e.modbus_rtu_baudrate},
                "devices": {n: c.drives[n].address for n in MODBUS_AXES},
            },
            "can": {
                "socketcand": {"host": e.host, "port": self.socketcand.port,
                               "channel": e.can_channel},
                "slcan": {"port": self.slcan.path},
                "bitrate": e.can_bitrate,
                "nodes": {n: c.drives[n].address for n in CANOPEN_AXES},
                "eds": str(EDS_PATH.resolve()),
            },
            "io": {"port": self.io_endpoint.path, "baudrate": e.io_baudrate},
            "camera": {"host": e.host, "port": self.camera.port},
            "control": {"host": e.host, "port": self.control.port},
        }
        return self.ready

    def _axis_truth(self) -> dict[str, Any]:
        return {name: axis.physics_truth() for name, axis in self.axes.items()}

    def _tick_loop(self) -> None:
        period = self.config.sim.tick_ms / 1000.0
        drives: list[AzDrive | Cia402Drive] = [*self.modbus_drives.values(),
                                               *self.can_drives.values()]
        next_t = last_tick = time.monotonic()
        watch_from = last_tick
        while not self._ticks_stop.is_set():
            try:
                now = time.monotonic()
                if now - last_tick > STALL_S:
                    # the sim was not running: frames and requests that came meanwhile are
                    # still queued, so the watchdogs wait until they are taken
                    watch_from = now + STALL_GRACE_S
                last_tick = now
                self.faults.poll()
                if now >= watch_from:
                    for drive in drives:
                        drive.check_watchdog()
                for drive in drives:
                    drive.poll()
                self.world.tick()
            except Exception:  # keep the machine running; the trace goes to stderr
                self._tick_errors += 1
                if self._tick_errors <= 10:
                    _log.exception("physics tick failed")
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -0.1:
                next_t = time.monotonic()
            self._ticks_stop.wait(max(0.0, delay))

    def _stop_ticks(self) -> None:
        self._ticks_stop.set()
        if self._tick_thread is not None:
            self._tick_thread.join(timeout=5.0)

    def status(self) -> dict[str, Any]:
        """Per-axis drive status for the control endpoint."""
        out: dict[str, Any] = {}
        for name, drive in self.modbus_drives.items():
            out[name] = drive.status()
        for name, can_drive in self.can_drives.items():
            out[name] = can_drive.status()
        return out

    def motion_log(self, axis: str | None = None,
                   since: float | None = None) -> dict[str, list[dict[str, Any]]]:
        """Motion log events by axis (machine time; all axes, or ``axis`` only), at
        ``t >= since`` if given. Raises ValueError for an unknown axis."""
        if axis is not None and axis not in self.axes:
            raise ValueError(f"axis must be one of {', '.join(self.axes)}, got {axis!r}")
        names = [axis] if axis is not None else list(self.axes)
        return {name: self.axes[name].motion_log(since) for name in names}

    def close(self) -> None:
        """Close everything opened, newest first. Safe to call twice."""
        while self._closers:
            closer = self._closers.pop()
            try:
                closer()
            except (OSError, RuntimeError, ValueError) as exc:
                _log.warning("closing %s failed: %s", getattr(closer, "__qualname__", closer), exc)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="chipcell-sim", description=__doc__.splitlines()[0])
    p.add_argument("--config", help="TOML config file laid over the profile")
    p.add_argument("--profile", help="error-model profile: ideal (default: every error model "
                   "off), realistic or harsh (sim/profiles/NAME.toml)")
    p.add_argument("--seed", type=int, help="random seed (overrides sim.seed)")
    p.add_argument("--time-scale", type=float, help="machine s per real s (overrides "
                   "sim.time_scale)")
    p.add_argument("--truth-out", help="JSON ground-truth file, replaced atomically")
    p.add_argument("--log-level", default="WARNING", help="stderr log level (default WARNING)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(stream=sys.stderr, level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for noisy in ("pymodbus", "canopen", "can"):
        logging.getLogger(noisy).setLevel(max(logging.WARNING, logging.getLogger().level))
    try:
        config = load_config(args.config, args.profile).with_overrides(args.seed,
                                                                      args.time_scale)
    except SimConfigError as exc:
        print(f"chipcell-sim: config error: {exc}", file=sys.stderr)
        return 2
    machine = Machine(config, args.truth_out)
    stop = machine.stop_requested

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        ready = machine.start()
    except (OSError, TimeoutError, ValueError) as exc:
        print(f"chipcell-sim: cannot start: {exc}", file=sys.stderr)
        machine.close()
        return 1
    print(json.dumps(ready), flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        machine.close()
    with contextlib.suppress(OSError):
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
