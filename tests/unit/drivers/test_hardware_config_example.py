"""The real-hardware example config given in the README parses and means what it says."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

from controller.demo.ready import MACHINE_AXES
from drivers.config import DriversConfig

README = Path(__file__).resolve().parents[3] / "README.md"

EXAMPLE = r'''
[drivers.axes.x]                 # Oriental AZ over Modbus TCP (e.g. through a gateway)
kind = "modbus"
transport = "tcp"
host = "192.168.10.20"
port = 502
device_id = 1
unit = "mm"
scale = 10000.0                  # counts per mm
default_velocity = 200.0         # mm/s
default_accel = 2000.0           # mm/s^2
timeout = 0.1                    # s per try
retries = 2
watchdog_s = 0.5                 # s: drive's communication timeout; 0 = off

[drivers.axes.y]                 # same drive family on RS-485 (Modbus RTU)
kind = "modbus"
transport = "rtu"
device = "/dev/ttyUSB0"
baudrate = 115200
parity = "E"
stopbits = 1
device_id = 2
unit = "mm"
scale = 10000.0
default_velocity = 200.0
default_accel = 2000.0
register_map = "oriental_az"     # or a table: { target_position = "0x005C", ... }

[drivers.axes.z]                 # CiA 402 drive
kind = "canopen"
node_id = 3
eds = "/etc/chipcell/z_drive.eds" # the drive vendor's EDS (default: chipcell's own)
homing_method = 21
watchdog_s = 0.3                 # s: heartbeat consumer time (0x1016:01); 0 = off
unit = "mm"
scale = 10000.0
default_velocity = 50.0
default_accel = 1000.0

[drivers.axes.theta]
kind = "canopen"
node_id = 4
unit = "deg"
scale = 1000.0
default_velocity = 360.0
default_accel = 3600.0

[drivers.can]
interface = "socketcan"          # or "slcan" (channel = "/dev/ttyACM0") or "socketcand"
channel = "can0"
bitrate = 500000
sync_period = 0.005              # s; 0 if another node produces SYNC
heartbeat_s = 0.1                # s: the controller's heartbeat; at most half of watchdog_s
master_node_id = 127             # node id of that heartbeat

[drivers.io]
port = "/dev/ttyUSB1"
baudrate = 115200
timeout = 0.2
retries = 2

[drivers.cameras.top]
kind = "opencv"
source = 0                       # /dev/video0; or "rtsp://..." / a file
width = 800
height = 800

[drivers.cameras.bottom]
kind = "folder"                  # replay recorded frames
path = "/var/lib/chipcell/frames/bottom"
loop = true

[drivers.safety]
z_safe = -1.0                    # mm: X/Y may move only with Z at or above this
xy_window = 0.05                 # mm: X/Y correction allowed while Z is down

[drivers.safety.limits.x]
min = 0.0
max = 300.0
max_velocity = 400.0
max_accel = 4000.0

[drivers.safety.limits.y]
min = 0.0
max = 200.0
max_velocity = 400.0
max_accel = 4000.0

[drivers.safety.limits.z]
min = -10.0
max = 0.0
max_velocity = 100.0
max_accel = 2000.0

[drivers.safety.limits.theta]
min = -200.0
max = 200.0
max_velocity = 720.0
max_accel = 7200.0
'''


def test_hardware_example_parses() -> None:
    cfg = DriversConfig.from_mapping(tomllib.loads(EXAMPLE)["drivers"])
    x, y, z = cfg.axes["x"].modbus, cfg.axes["y"].modbus, cfg.axes["z"].canopen
    assert x is not None and x.transport == "tcp" and x.host == "192.168.10.20"
    assert y is not None and y.transport == "rtu" and y.parity == "E" and y.link_key != x.link_key
    assert z is not None and z.homing_method == 21 and z.eds == "/etc/chipcell/z_drive.eds"
    assert cfg.can.interface == "socketcan" and cfg.can.host is None
    assert cfg.cameras["top"].kind == "opencv" and cfg.cameras["top"].source == 0
    assert cfg.cameras["bottom"].loop is True
    assert cfg.safety.limits["theta"].max_velocity == 720.0
    assert cfg.axes["x"].watchdog_s == 0.5 and cfg.axes["z"].watchdog_s == 0.3
    assert cfg.axes["theta"].watchdog_s == 0.5  # the default
    assert cfg.can.heartbeat_s == 0.1 and cfg.can.master_node_id == 127


def test_every_key_of_the_readme_drivers_example_loads() -> None:
    """The README's first ```toml block with [drivers.axes.*], as written there (it shows the
    soft limits of x only; the other axes get the standard machine's)."""
    blocks = re.findall(r"```toml\n(.*?)```", README.read_text("utf-8"), re.S)
    examples = [b for b in blocks if "[drivers.axes." in b]
    assert examples, "no [drivers] example in README.md"
    drivers = tomllib.loads(examples[0])["drivers"]
    limits = drivers["safety"].setdefault("limits", {})
    for name in drivers["axes"]:
        m = MACHINE_AXES[name]
        limits.setdefault(name, {"min": m["min"], "max": m["max"], "max_velocity": m["v"],
                                 "max_accel": m["a"]})
    cfg = DriversConfig.from_mapping(drivers)
    assert set(cfg.axes) == set(drivers["axes"])
