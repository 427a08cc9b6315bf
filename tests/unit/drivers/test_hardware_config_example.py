"""The real-hardware example config given in the README parses and means what it says."""

from __future__ import annotations

import tomllib

from drivers.config import DriversConfig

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
