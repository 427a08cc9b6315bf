"""Line protocol of the chipcell serial IO board (pure codec, no I/O).

Every message is one ASCII line::

    <body>*<CC>\\n

``CC`` is the CRC-8 (polynomial 0x07, init 0x00, as in SMBus) of the body bytes, as two
upper-case hex digits. ``body`` is printable ASCII, at most :data:`MAX_LINE` bytes in all.

Requests: ``<seq> <COMMAND> [ARG ...]``, ``seq`` a decimal 0..255 the reply repeats.

==========================  =======================================================
request                     reply payload
==========================  =======================================================
``PING``                    ``CHIPCELL-IO <protocol version>``
``SET <OUTPUT> <VALUE>``    ``<OUTPUT>=<VALUE>`` (the value now in force)
``GET <NAME>``              ``<NAME>=<VALUE>``
``STATUS``                  every ``NAME=VALUE`` pair, space-separated
==========================  =======================================================

Outputs (SET and GET): ``VAC`` vacuum valve 0/1, ``BLOW`` blow-off valve 0/1, ``LIGHT_TOP`` and
``LIGHT_BOT`` light intensity 0..255, ``INDEX`` substrate-index output 0/1 (1 starts an index;
the board drops it when done), ``WAFER`` wafer magazine slot 0..99 (1..N loads that slot's
wafer onto the chuck, unloading the one there first; 0 unloads; the value reads back the slot
asked for, ``WAFER_DONE`` says when the exchange has finished).
Inputs (GET only): ``VAC_KPA`` nozzle vacuum in kPa below ambient (>= 0, larger = stronger),
``SUPPLY_KPA`` vacuum supply in kPa below ambient, ``ESTOP`` 1 = pressed, ``DOOR`` 1 = open,
``INDEX_DONE`` 1 = last index finished, ``WAFER_DONE`` 1 = last wafer exchange finished,
``TEMP_C`` machine temperature in degrees Celsius (two decimals).

Replies: ``<seq> OK [payload]`` or ``<seq> ERR <code> <text>``. When a request is too garbled to
read its sequence number, the reply's seq is ``-``. Error codes:

====  ================================
E01   bad checksum
E02   unknown command
E03   bad or missing argument
E04   line too long
E05   malformed line (no ``*CC``, bad seq)
E06   refused by an interlock (e.g. INDEX with the door open, WAFER while the nozzle is down)
====  ================================

Example (seq 7 turns vacuum on)::

    7 SET VAC 1*11\\n   ->   7 OK VAC=1*EC\\n
"""

from __future__ import annotations

from dataclasses import dataclass

PROTOCOL_VERSION = "1"
MAX_LINE = 200  # bytes, including "*CC\n"

OUTPUTS: dict[str, tuple[int, int]] = {
    "VAC": (0, 1),
    "BLOW": (0, 1),
    "LIGHT_TOP": (0, 255),
    "LIGHT_BOT": (0, 255),
    "INDEX": (0, 1),
    "WAFER": (0, 99),
}
INPUTS: tuple[str, ...] = ("VAC_KPA", "SUPPLY_KPA", "ESTOP", "DOOR", "INDEX_DONE", "WAFER_DONE",
                           "TEMP_C")
COMMANDS: tuple[str, ...] = ("PING", "SET", "GET", "STATUS")

ERR_CHECKSUM = "E01"
ERR_UNKNOWN_COMMAND = "E02"
ERR_ARGUMENT = "E03"
ERR_TOO_LONG = "E04"
ERR_MALFORMED = "E05"
ERR_INTERLOCK = "E06"


class FrameError(ValueError):
    """A line that does not decode: ``code`` is the protocol error code it deserves."""

    def __init__(self, code: str, message: str, seq: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.seq = seq


def crc8(data: bytes) -> int:
    """CRC-8, polynomial 0x07, initial value 0, no reflection, no final xor."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def frame(body: str) -> bytes:
    """Wrap a body into a checksummed line."""
    raw = body.encode("ascii")
    return raw + b"*" + f"{crc8(raw):02X}".encode("ascii") + b"\n"


def unframe(line: bytes) -> str:
    """Check a line's checksum and return its body. Raises :class:`FrameError`."""
    if len(line) > MAX_LINE:
        raise FrameError(ERR_TOO_LONG, f"line of {len(line)} bytes exceeds {MAX_LINE}")
    stripped = line.rstrip(b"\r\n")
    body, star, check = stripped.rpartition(b"*")
    if not star or len(check) != 2:
        raise FrameError(ERR_MALFORMED, "line has no '*CC' checksum suffix")
    try:
        text = body.decode("ascii")
        expected = int(check.decode("ascii"), 16)
    except (UnicodeDecodeError, ValueError) as exc:
        raise FrameError(ERR_MALFORMED, "line is not ASCII with a hex checksum") from exc
    if not text.isprintable():
        raise FrameError(ERR_MALFORMED, "line body has non-printable characters")
    if crc8(body) != expected:
        raise FrameError(ERR_CHECKSUM, f"checksum {expected:02X} != computed {crc8(body):02X}",
                         seq=_leading_seq(text))
    return text


def _leading_seq(text: str) -> int | None:
    head = text.split(" ", 1)[0]
    if head.isdigit() and 0 <= int(head) <= 255:
        return int(head)
    return None


@dataclass(frozen=True)
class Request:
    """A request: sequence number, command word and its arguments."""

    seq: int
    command: str
    args: tuple[str, ...] = ()

    def encode(self) -> bytes:
        return frame(" ".join((str(self.seq), self.command, *self.args)))


@dataclass(frozen=True)
class Reply:
    """A reply: ``ok`` with ``values`` (NAME -> text value, or the PING banner under
    ``"banner"``), or an error with ``code`` and ``text``. ``seq`` is None for ``-``."""

    seq: int | None
    ok: bool
    values: dict[str, str]
    code: str = ""
    text: str = ""

    def encode(self) -> bytes:
        seq = "-" if self.seq is None else str(self.seq)
        if self.ok:
            if "banner" in self.values:
                payload = self.values["banner"]
            else:
                payload = " ".join(f"{k}={v}" for k, v in self.values.items())
            return frame(f"{seq} OK {payload}".rstrip())
        return frame(f"{seq} ERR {self.code} {self.text}".rstrip())


def decode_request(line: bytes) -> Request:
    """Parse and validate a request line. Raises :class:`FrameError` with the code to answer."""
    text = unframe(line)
    parts = text.split()
    if not parts or _leading_seq(parts[0]) is None:
        raise FrameError(ERR_MALFORMED, "request must start with a sequence number 0..255")
    seq = int(parts[0])
    if len(parts) < 2:
        raise FrameError(ERR_MALFORMED, "request has no command", seq)
    command, args = parts[1].upper(), tuple(parts[2:])
    if command not in COMMANDS:
        raise FrameError(ERR_UNKNOWN_COMMAND, f"unknown command {parts[1]!r}", seq)
    if command in ("PING", "STATUS") and args:
        raise FrameError(ERR_ARGUMENT, f"{command} takes no argument", seq)
    if command == "GET":
        if len(args) != 1 or args[0].upper() not in (*OUTPUTS, *INPUTS):
            raise FrameError(ERR_ARGUMENT, f"GET needs one of {', '.join((*OUTPUTS, *INPUTS))}",
                             seq)
        args = (args[0].upper(),)
    if command == "SET":
        if len(args) != 2 or args[0].upper() not in OUTPUTS:
            raise FrameError(ERR_ARGUMENT, f"SET needs an output ({', '.join(OUTPUTS)}) and a "
                             "value", seq)
        name = args[0].upper()
        lo, hi = OUTPUTS[name]
        if not args[1].isdigit() or not lo <= int(args[1]) <= hi:
            raise FrameError(ERR_ARGUMENT, f"{name} value must be an integer {lo}..{hi}", seq)
        args = (name, str(int(args[1])))
    return Request(seq, command, args)


def decode_reply(line: bytes) -> Reply:
    """Parse a reply line. Raises :class:`FrameError` if it is garbled."""
    text = unframe(line)
    parts = text.split(" ")
    if len(parts) < 2 or parts[1] not in ("OK", "ERR"):
        raise FrameError(ERR_MALFORMED, f"reply {text!r} is neither OK nor ERR")
    seq = None if parts[0] == "-" else _leading_seq(parts[0])
    if seq is None and parts[0] != "-":
        raise FrameError(ERR_MALFORMED, f"reply {text!r} has a bad sequence number")
    if parts[1] == "ERR":
        code = parts[2] if len(parts) > 2 else ""
        return Reply(seq, False, {}, code, " ".join(parts[3:]))
    payload = parts[2:]
    if payload and all("=" in p for p in payload):
        values = dict(p.split("=", 1) for p in payload)
    else:
        values = {"banner": " ".join(payload)}
    return Reply(seq, True, values)
