"""CiA 402 (CANopen drive profile) object dictionary of a chipcell axis, as data.

The same dictionary serves the simulated drive (``sim/cia402_drive.py``, a canopen
``LocalNode``) and the master, which loads the exported EDS ``cia402_axis.eds`` beside this
file (:data:`EDS_PATH`). Positions are in drive counts, velocities in counts/s and
accelerations in counts/s^2 (the counts per mm or deg are a drive setting, see machine.md).

PDOs (the drive's default mapping):

=======  =======  ===========  ===========================================  =============
PDO      COB-ID   trans. type  mapped objects                               when
=======  =======  ===========  ===========================================  =============
RPDO1    0x200+n  255          0x6040 controlword (16), 0x607A target (32)   applied on receipt
TPDO1    0x180+n  1            0x6041 statusword (16), 0x6064 position (32)  every SYNC
TPDO2    0x280+n  1            0x6061 mode display (8), 0x606C velocity (32) every SYNC
=======  =======  ===========  ===========================================  =============

Target reached (statusword bit 10) in profile position: at rest with the position actual
value within 0x6067 position window (counts) of the target for 0x6068 position window time
(ms).

PDOs run only in NMT OPERATIONAL. EMCY (0x080+n) on entering FAULT; the error code is in
0x603F and :data:`EMCY_CODES` (0x8130 :data:`EMCY_HEARTBEAT` when a consumed heartbeat times
out). Heartbeat: 0x1017 producer time (ms); 0x1016:01 consumer time (bits 16-23 producer node
id, bits 0-15 time in ms, 0 = off; see :func:`consumer_heartbeat`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from canopen import objectdictionary as od
from canopen.objectdictionary import datatypes as dt

EDS_PATH = Path(__file__).with_name("cia402_axis.eds")

DEVICE_TYPE_CIA402 = 0x00020192

# statusword bits
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # 1 = quick stop NOT active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_SET_POINT_ACK = 1 << 12  # homing attained in homing mode
SW_FOLLOWING_ERROR = 1 << 13  # homing error in homing mode

# controlword bits
CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2  # 0 = quick stop
CW_ENABLE_OPERATION = 1 << 3
CW_NEW_SET_POINT = 1 << 4  # homing start in homing mode
CW_CHANGE_IMMEDIATELY = 1 << 5
CW_RELATIVE = 1 << 6
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8

MODE_PROFILE_POSITION = 1
MODE_HOMING = 6
SUPPORTED_MODES = (MODE_PROFILE_POSITION, MODE_HOMING)
SUPPORTED_DRIVE_MODES_BITS = 0x00000021  # 0x6502: PP (bit 0) and homing (bit 5)

# EMCY / 0x603F error codes for the drive's alarm codes (AZ-style, sim/motion.py)
EMCY_CODES: dict[int, int] = {
    0x10: 0x8611,  # following error
    0x66: 0x8612,  # reference limit (hardware overtravel)
    0x67: 0x8612,  # reference limit (software overtravel)
    0x68: 0x9000,  # external error (emergency stop input)
    0x85: 0x8130,  # communication timeout: heartbeat error (CiA 301 life guard / heartbeat)
}

# EMCY / 0x603F codes of the drive's own communication faults (CiA 301)
EMCY_HEARTBEAT = 0x8130  # life guard / heartbeat error (a consumed heartbeat timed out)

EMCY_TEXT: dict[int, str] = {
    0x8130: "heartbeat error (life guard / heartbeat, CiA 301)",
    0x8611: "following error",
    0x8612: "reference limit",
    0x9000: "external error",
}

# 0x1016:01 consumer heartbeat time: bits 16-23 producer node id, bits 0-15 time (ms); 0 = off
HEARTBEAT_CONSUMER_ENTRIES = 1


def consumer_heartbeat(producer: int, time_ms: int) -> int:
    """The 0x1016:01 value for watching ``producer`` (1..127) with ``time_ms`` (0..65535 ms).

    Raises ValueError for a producer id or time out of range.
    """
    if not 1 <= producer <= 127:
        raise ValueError(f"heartbeat producer node id must be 1..127, got {producer}")
    if not 0 <= time_ms <= 0xFFFF:
        raise ValueError(f"consumer heartbeat time must be 0..65535 ms, got {time_ms}")
    return (producer << 16) | time_ms


def split_consumer_heartbeat(value: int) -> tuple[int, int]:
    """(producer node id, time in ms) of a 0x1016 sub-entry value."""
    return (value >> 16) & 0xFF, value & 0xFFFF


def emcy_code(alarm: int) -> int:
    """EMCY error code for a drive alarm; manufacturer-specific 0xFF00+alarm if unlisted."""
    return EMCY_CODES.get(alarm, 0xFF00 | (alarm & 0xFF))


@dataclass(frozen=True)
class Entry:
    """One variable: index, subindex, name, CANopen data type, access, default, PDO-mappable.

    ``default`` may be a string like ``"$NODEID+0x180"`` (relative to the node id).
    """

    index: int
    subindex: int
    name: str
    data_type: int
    access: str
    default: int | str
    pdo: bool = False


def _pdo_map(index: int, subindex: int, bits: int) -> int:
    return (index << 16) | (subindex << 8) | bits


U8, U16, U32 = dt.UNSIGNED8, dt.UNSIGNED16, dt.UNSIGNED32
I8, I16, I32 = dt.INTEGER8, dt.INTEGER16, dt.INTEGER32

# top-level variables (subindex 0)
VARIABLES: tuple[Entry, ...] = (
    Entry(0x1000, 0, "Device type", U32, "ro", DEVICE_TYPE_CIA402),
    Entry(0x1001, 0, "Error register", U8, "ro", 0, pdo=True),
    Entry(0x1005, 0, "COB-ID SYNC", U32, "rw", 0x80),
    Entry(0x1014, 0, "COB-ID EMCY", U32, "ro", "$NODEID+0x80"),
    Entry(0x1017, 0, "Producer heartbeat time", U16, "rw", 0),
    Entry(0x603F, 0, "Error code", U16, "ro", 0, pdo=True),
    Entry(0x6040, 0, "Controlword", U16, "rw", 0, pdo=True),
    Entry(0x6041, 0, "Statusword", U16, "ro", 0, pdo=True),
    Entry(0x605A, 0, "Quick stop option code", I16, "rw", 2),
    Entry(0x6060, 0, "Modes of operation", I8, "rw", MODE_PROFILE_POSITION, pdo=True),
    Entry(0x6061, 0, "Modes of operation display", I8, "ro", MODE_PROFILE_POSITION, pdo=True),
    Entry(0x6062, 0, "Position demand value", I32, "ro", 0, pdo=True),
    Entry(0x6064, 0, "Position actual value", I32, "ro", 0, pdo=True),
    Entry(0x6065, 0, "Following error window", U32, "ro", 5000),
    Entry(0x6067, 0, "Position window", U32, "rw", 10),
    Entry(0x6068, 0, "Position window time", U16, "rw", 0),
    Entry(0x606C, 0, "Velocity actual value", I32, "ro", 0, pdo=True),
    Entry(0x607A, 0, "Target position", I32, "rw", 0, pdo=True),
    Entry(0x607C, 0, "Home offset", I32, "ro", 0),
    Entry(0x607F, 0, "Max profile velocity", U32, "ro", 1_000_000),
    Entry(0x6081, 0, "Profile velocity", U32, "rw", 100_000, pdo=True),
    Entry(0x6083, 0, "Profile acceleration", U32, "rw", 1_000_000, pdo=True),
    Entry(0x6084, 0, "Profile deceleration", U32, "rw", 1_000_000, pdo=True),
    Entry(0x6085, 0, "Quick stop deceleration", U32, "rw", 4_000_000),
    Entry(0x6098, 0, "Homing method", I8, "rw", 21),
    Entry(0x609A, 0, "Homing acceleration", U32, "rw", 200_000),
    Entry(0x60F4, 0, "Following error actual value", I32, "ro", 0, pdo=True),
    Entry(0x6502, 0, "Supported drive modes", U32, "ro", SUPPORTED_DRIVE_MODES_BITS),
)

# records and arrays: index -> (name, kind, members)
RECORDS: dict[int, tuple[str, str, tuple[Entry, ...]]] = {
    0x1016: ("Consumer heartbeat time", "array", (
        Entry(0x1016, 0, "Number of entries", U8, "const", HEARTBEAT_CONSUMER_ENTRIES),
        Entry(0x1016, 1, "Consumer heartbeat time 1", U32, "rw", 0),
    )),
    0x1018: ("Identity object", "record", (
        Entry(0x1018, 0, "Highest sub-index supported", U8, "const", 4),
        Entry(0x1018, 1, "Vendor-ID", U32, "ro", 0x00000CC1),
        Entry(0x1018, 2, "Product code", U32, "ro", 0x00000402),
        Entry(0x1018, 3, "Revision number", U32, "ro", 0x00010000),
        Entry(0x1018, 4, "Serial number", U32, "ro", "$NODEID+0x1000"),
    )),
    0x1200: ("SDO server parameter", "record", (
        Entry(0x1200, 0, "Highest sub-index supported", U8, "const", 2),
        Entry(0x1200, 1, "COB-ID client to server", U32, "ro", "$NODEID+0x600"),
        Entry(0x1200, 2, "COB-ID server to client", U32, "ro", "$NODEID+0x580"),
    )),
    0x1400: ("RPDO1 communication parameter", "record", (
        Entry(0x1400, 0, "Highest sub-index supported", U8, "const", 2),
        Entry(0x1400, 1, "COB-ID used by RPDO", U32, "rw", "$NODEID+0x200"),
        Entry(0x1400, 2, "Transmission type", U8, "rw", 255),
    )),
    0x1600: ("RPDO1 mapping parameter", "record", (
        Entry(0x1600, 0, "Number of mapped objects", U8, "rw", 2),
        Entry(0x1600, 1, "Mapping entry 1", U32, "rw", _pdo_map(0x6040, 0, 16)),
        Entry(0x1600, 2, "Mapping entry 2", U32, "rw", _pdo_map(0x607A, 0, 32)),
    )),
    0x1800: ("TPDO1 communication parameter", "record", (
        Entry(0x1800, 0, "Highest sub-index supported", U8, "const", 5),
        Entry(0x1800, 1, "COB-ID used by TPDO", U32, "rw", "$NODEID+0x180"),
        Entry(0x1800, 2, "Transmission type", U8, "rw", 1),
        Entry(0x1800, 3, "Inhibit time", U16, "rw", 0),
        Entry(0x1800, 5, "Event timer", U16, "rw", 0),
    )),
    0x1801: ("TPDO2 communication parameter", "record", (
        Entry(0x1801, 0, "Highest sub-index supported", U8, "const", 5),
        Entry(0x1801, 1, "COB-ID used by TPDO", U32, "rw", "$NODEID+0x280"),
        Entry(0x1801, 2, "Transmission type", U8, "rw", 1),
        Entry(0x1801, 3, "Inhibit time", U16, "rw", 0),
        Entry(0x1801, 5, "Event timer", U16, "rw", 0),
    )),
    0x1A00: ("TPDO1 mapping parameter", "record", (
        Entry(0x1A00, 0, "Number of mapped objects", U8, "rw", 2),
        Entry(0x1A00, 1, "Mapping entry 1", U32, "rw", _pdo_map(0x6041, 0, 16)),
        Entry(0x1A00, 2, "Mapping entry 2", U32, "rw", _pdo_map(0x6064, 0, 32)),
    )),
    0x1A01: ("TPDO2 mapping parameter", "record", (
        Entry(0x1A01, 0, "Number of mapped objects", U8, "rw", 2),
        Entry(0x1A01, 1, "Mapping entry 1", U32, "rw", _pdo_map(0x6061, 0, 8)),
        Entry(0x1A01, 2, "Mapping entry 2", U32, "rw", _pdo_map(0x606C, 0, 32)),
    )),
    0x607D: ("Software position limit", "array", (
        Entry(0x607D, 0, "Highest sub-index supported", U8, "const", 2),
        Entry(0x607D, 1, "Min position limit", I32, "ro", -(1 << 31)),
        Entry(0x607D, 2, "Max position limit", I32, "ro", (1 << 31) - 1),
    )),
    0x6099: ("Homing speeds", "array", (
        Entry(0x6099, 0, "Highest sub-index supported", U8, "const", 2),
        Entry(0x6099, 1, "Speed during search for switch", U32, "rw", 100_000),
        Entry(0x6099, 2, "Speed during search for zero", U32, "rw", 10_000),
    )),
}

RPDO_COM = (0x1400,)
RPDO_MAP = (0x1600,)
TPDO_COM = (0x1800, 0x1801)
TPDO_MAP = (0x1A00, 0x1A01)


def resolve(default: int | str, node_id: int | None) -> int:
    """A default's integer value; ``$NODEID+x`` needs ``node_id`` (else counts it as 0)."""
    if isinstance(default, int):
        return default
    text = default.replace(" ", "")
    if not text.startswith("$NODEID"):
        return int(text, 0)
    rest = text[len("$NODEID"):]
    base = node_id or 0
    return base + (int(rest.lstrip("+"), 0) if rest else 0)


def _variable(entry: Entry, node_id: int | None) -> od.ODVariable:
    var = od.ODVariable(entry.name, entry.index, entry.subindex)
    var.data_type = entry.data_type
    var.access_type = entry.access
    var.pdo_mappable = entry.pdo
    if isinstance(entry.default, str):
        var.relative = True
        var.default_raw = entry.default  # type: ignore[attr-defined]
        var.default = resolve(entry.default, node_id) if node_id else None
    else:
        var.default = entry.default
    return var


def build_object_dictionary(node_id: int | None = None) -> od.ObjectDictionary:
    """The axis's object dictionary; with ``node_id`` the relative defaults are resolved."""
    dictionary = od.ObjectDictionary()
    dictionary.node_id = node_id
    dictionary.bitrate = 500_000
    info = dictionary.device_information
    info.vendor_name = "chipcell"
    info.product_name = "chipcell CiA 402 axis"
    info.nr_of_RXPDO = len(RPDO_COM)  # type: ignore[assignment]
    info.nr_of_TXPDO = len(TPDO_COM)  # type: ignore[assignment]
    info.allowed_baudrates = {500_000}
    entries: list[tuple[int, od.ODVariable | od.ODRecord | od.ODArray]] = []
    for entry in VARIABLES:
        entries.append((entry.index, _variable(entry, node_id)))
    for index, (name, kind, members) in RECORDS.items():
        group: od.ODRecord | od.ODArray = (
            od.ODRecord(name, index) if kind == "record" else od.ODArray(name, index)
        )
        for member in members:
            group.add_member(_variable(member, node_id))
        entries.append((index, group))
    for _, obj in sorted(entries, key=lambda item: item[0]):
        dictionary.add_object(obj)
    return dictionary


def entries() -> list[Entry]:
    """Every variable of the dictionary (records flattened), sorted by index and subindex."""
    found = list(VARIABLES)
    for _, _, members in RECORDS.values():
        found.extend(members)
    return sorted(found, key=lambda e: (e.index, e.subindex))


def export_eds(path: str | Path = EDS_PATH) -> Path:
    """Write the EDS file (no node id: COB-IDs stay ``$NODEID``-relative)."""
    target = Path(path)
    file_info = {
        "FileName": target.name,
        "FileVersion": 1,
        "FileRevision": 1,
        "EdsVersion": "4.0",
        "Description": "chipcell CiA 402 axis (profile position, homing)",
        "CreationDate": "12-13-2026",
        "CreationTime": "12:00PM",
        "ModificationDate": "12-13-2026",
        "ModificationTime": "12:00PM",
        "CreatedBy": "chipcell",
    }
    with target.open("w") as fh:
        od.eds.export_eds(build_object_dictionary(None), fh, file_info)
    return target


if __name__ == "__main__":  # regenerate: python -m drivers.protocol.cia402
    print(export_eds())
