"""Register map of a Modbus drive, modelled on Oriental Motor AZ "direct data operation".

The map is data: a :class:`RegisterMap` names each register by role. The drivers read and write
by role, so a drive with another layout is a different map, not different code.

32-bit values occupy two holding registers, **upper word at the lower address** (AZ order).
Addresses below are 0-based protocol addresses (``mbpoll -r`` is 1-based: add 1).

Default map (:data:`ORIENTAL_AZ`):

=========================  ========  =====  ==========================================
role                       address   words  meaning (units)
=========================  ========  =====  ==========================================
operation_data_number      0x0058    2      operation data number (0)
operation_type             0x005A    2      1 absolute, 2 incremental, 16 continuous
target_position            0x005C    2      target position (steps, signed)
speed                      0x005E    2      operating speed (Hz = steps/s, > 0)
acceleration               0x0060    2      acceleration rate (Hz/s = steps/s^2, > 0)
deceleration               0x0062    2      deceleration rate (Hz/s = steps/s^2, > 0)
operating_current          0x0064    2      operating current (0.1 %, 0..1000)
trigger                    0x0066    2      1 = apply all direct data and start
input_command              0x007C    2      bits in the lower word (0x007D), see INPUT_*
output_status              0x007E    2      bits in the lower word (0x007F), see OUTPUT_*
present_alarm              0x0080    2      present alarm code (0 = none), see ALARM_TEXT
command_position           0x00C6    2      command position (steps, signed)
feedback_position          0x00CC    2      feedback (encoder) position (steps, signed)
feedback_speed             0x00D0    2      feedback speed (Hz, signed)
comm_timeout               0x00F0    2      communication timeout (ms, unsigned; 0 = off)
=========================  ========  =====  ==========================================

``comm_timeout``: once non-zero, a drive that receives no request addressed to it for that
long alarms with 0x85 (:data:`ALARM_COMM_TIMEOUT`) and stops at once. The address 0x00F0 is
chipcell's choice: the AZ's own "communication timeout" parameter address could not be
confirmed here and must be checked against the drive's manual (HM-60262E) before use on a
real drive (a different address is a register-map setting, not code).

Input command bits (write ``input_command``; the drive acts on the rising edge of each bit):
START bit 3, ZHOME bit 4 (return to home), STOP bit 5, FREE bit 6 (de-energise), ALM-RST bit 7.

Output status bits (read ``output_status``): HOME-END bit 4, READY bit 5, ALM-A bit 7,
SYS-BSY bit 8, MOVE bit 13, IN-POS bit 14.

Exception replies a drive sends (Modbus exception codes): 0x02 illegal data address for a
register outside the map, or a write to a read-only register; 0x03 illegal data value for a
value out of range (target beyond the hard limit, speed <= 0, unknown operation type);
0x04 server device failure for a start while in alarm or not READY.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# --- input command bits (lower word of input_command) ---------------------------------------
INPUT_START = 1 << 3
INPUT_ZHOME = 1 << 4
INPUT_STOP = 1 << 5
INPUT_FREE = 1 << 6
INPUT_ALM_RST = 1 << 7

# --- output status bits (lower word of output_status) ---------------------------------------
OUTPUT_HOME_END = 1 << 4
OUTPUT_READY = 1 << 5
OUTPUT_ALM_A = 1 << 7
OUTPUT_SYS_BSY = 1 << 8
OUTPUT_MOVE = 1 << 13
OUTPUT_IN_POS = 1 << 14

# --- operation types --------------------------------------------------------------------------
OPERATION_ABSOLUTE = 1
OPERATION_INCREMENTAL = 2
OPERATION_CONTINUOUS = 16

TRIGGER_START_ALL = 1

# --- Modbus exception codes a drive answers with ---------------------------------------------
EXC_ILLEGAL_FUNCTION = 0x01
EXC_ILLEGAL_ADDRESS = 0x02
EXC_ILLEGAL_VALUE = 0x03
EXC_DEVICE_FAILURE = 0x04
EXC_DEVICE_BUSY = 0x06

EXCEPTION_TEXT: dict[int, str] = {
    EXC_ILLEGAL_FUNCTION: "illegal function",
    EXC_ILLEGAL_ADDRESS: "illegal data address",
    EXC_ILLEGAL_VALUE: "illegal data value",
    EXC_DEVICE_FAILURE: "server device failure",
    EXC_DEVICE_BUSY: "server device busy",
}

# --- alarm codes (after the AZ alarm list) -----------------------------------------------------
ALARM_NONE = 0x00
ALARM_POSITION_DEVIATION = 0x10
ALARM_OVERCURRENT = 0x20
ALARM_OVERLOAD = 0x30
ALARM_OVERSPEED = 0x31
ALARM_HOME_INCOMPLETE = 0x4A
ALARM_HARDWARE_OVERTRAVEL = 0x66
ALARM_SOFTWARE_OVERTRAVEL = 0x67
ALARM_EMERGENCY_STOP = 0x68
ALARM_OPERATION_DATA = 0x70
ALARM_NETWORK_BUS = 0x81
ALARM_COMM_TIMEOUT = 0x85

ALARM_TEXT: dict[int, str] = {
    ALARM_NONE: "no alarm",
    ALARM_POSITION_DEVIATION: "excessive position deviation (following error)",
    ALARM_OVERCURRENT: "overcurrent",
    ALARM_OVERLOAD: "overload",
    ALARM_OVERSPEED: "overspeed",
    ALARM_HOME_INCOMPLETE: "return-to-home incomplete",
    ALARM_HARDWARE_OVERTRAVEL: "hardware overtravel",
    ALARM_SOFTWARE_OVERTRAVEL: "software overtravel",
    ALARM_EMERGENCY_STOP: "emergency stop",
    ALARM_OPERATION_DATA: "abnormal operation data",
    ALARM_NETWORK_BUS: "network bus error",
    ALARM_COMM_TIMEOUT: "RS-485 communication timeout",
}


def alarm_text(code: int) -> str:
    """Human-readable text of an alarm code; unknown codes are named by their hex value."""
    return ALARM_TEXT.get(code, f"alarm 0x{code:02X}")


@dataclass(frozen=True)
class Register:
    """One value in the map: start address, number of 16-bit words, signedness, writability."""

    address: int
    words: int = 2
    signed: bool = False
    writable: bool = True

    @property
    def addresses(self) -> range:
        return range(self.address, self.address + self.words)


@dataclass(frozen=True)
class RegisterMap:
    """Addresses of a drive's registers by role. Every role is a :class:`Register`."""

    name: str
    operation_data_number: Register
    operation_type: Register
    target_position: Register
    speed: Register
    acceleration: Register
    deceleration: Register
    operating_current: Register
    trigger: Register
    input_command: Register
    output_status: Register
    present_alarm: Register
    command_position: Register
    feedback_position: Register
    feedback_speed: Register
    comm_timeout: Register
    # roles written as one block to start a direct-data move, in address order
    direct_data_roles: tuple[str, ...] = field(
        default=(
            "operation_data_number",
            "operation_type",
            "target_position",
            "speed",
            "acceleration",
            "deceleration",
            "operating_current",
            "trigger",
        )
    )

    def roles(self) -> dict[str, Register]:
        """All registers by role name."""
        return {
            name: value for name, value in vars(self).items() if isinstance(value, Register)
        }

    @classmethod
    def from_dict(cls, name: str, addresses: dict[str, int]) -> RegisterMap:
        """Build a map from ``{role: address}`` (hex strings allowed in config files upstream).

        Raises ValueError naming a missing or unknown role.
        """
        default = ORIENTAL_AZ.roles()
        unknown = sorted(set(addresses) - set(default))
        if unknown:
            raise ValueError(f"register map {name!r}: unknown role(s) {', '.join(unknown)}")
        regs = {
            role: Register(int(addresses.get(role, reg.address)), reg.words, reg.signed,
                           reg.writable)
            for role, reg in default.items()
        }
        return cls(name, **regs)  # type: ignore[arg-type]


ORIENTAL_AZ = RegisterMap(
    name="oriental-az-direct",
    operation_data_number=Register(0x0058),
    operation_type=Register(0x005A),
    target_position=Register(0x005C, signed=True),
    speed=Register(0x005E),
    acceleration=Register(0x0060),
    deceleration=Register(0x0062),
    operating_current=Register(0x0064),
    trigger=Register(0x0066),
    input_command=Register(0x007C),
    output_status=Register(0x007E, writable=False),
    present_alarm=Register(0x0080, writable=False),
    command_position=Register(0x00C6, signed=True, writable=False),
    feedback_position=Register(0x00CC, signed=True, writable=False),
    feedback_speed=Register(0x00D0, signed=True, writable=False),
    comm_timeout=Register(0x00F0),  # check against the AZ manual (see module docstring)
)


def split32(value: int, signed: bool = True) -> tuple[int, int]:
    """A 32-bit integer as (upper word, lower word). Raises ValueError if out of range."""
    lo_limit, hi_limit = (-(1 << 31), (1 << 31) - 1) if signed else (0, (1 << 32) - 1)
    if not lo_limit <= value <= hi_limit:
        kind = "signed" if signed else "unsigned"
        raise ValueError(f"{value} does not fit a {kind} 32-bit register pair")
    raw = value & 0xFFFFFFFF
    return raw >> 16, raw & 0xFFFF


def join32(upper: int, lower: int, signed: bool = True) -> int:
    """Combine (upper word, lower word) into a 32-bit integer."""
    raw = ((upper & 0xFFFF) << 16) | (lower & 0xFFFF)
    if signed and raw & 0x80000000:
        raw -= 1 << 32
    return raw
