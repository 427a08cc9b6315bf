"""IO board: protocol answers, interlocks, garbage, and a plain pyserial client on a pty."""

from __future__ import annotations

import random
import time
from collections.abc import Iterator

import pytest
import serial

from drivers.protocol import ioboard as proto
from sim.clock import ManualClock
from sim.faults import FaultBoard
from sim.ioboard import IoBoardServer
from sim.pty_bridge import PtyEndpoint
from sim.world import World
from tests.unit.sim.world_fakes import FakeAxis, make_world


@pytest.fixture
def rig() -> Iterator[tuple[IoBoardServer, World, dict[str, FakeAxis], ManualClock, FaultBoard]]:
    world, axes, clock, faults = make_world(seed=2)
    endpoint = PtyEndpoint()
    board = IoBoardServer(world, faults, endpoint)
    yield board, world, axes, clock, faults
    board.close()
    endpoint.close()


def _ask(board: IoBoardServer, seq: int, command: str, *args: str) -> proto.Reply:
    return proto.decode_reply(board.answer(proto.Request(seq, command, args).encode()))


def test_ping_set_get_status(rig: tuple) -> None:
    board, world, *_ = rig
    ping = _ask(board, 1, "PING")
    assert (ping.seq, ping.ok, ping.values) == (1, True, {"banner": "CHIPCELL-IO 1"})
    assert _ask(board, 2, "SET", "LIGHT_TOP", "77").values == {"LIGHT_TOP": "77"}
    assert world.light("top") == 77
    assert _ask(board, 3, "GET", "LIGHT_TOP").values == {"LIGHT_TOP": "77"}
    status = _ask(board, 4, "STATUS")
    assert set(status.values) == {*proto.OUTPUTS, *proto.INPUTS}
    assert status.values["ESTOP"] == "0" and status.values["INDEX_DONE"] == "1"


def test_vacuum_reading_follows_the_valve(rig: tuple) -> None:
    board, world, _, clock, _ = rig
    assert float(_ask(board, 1, "GET", "VAC_KPA").values["VAC_KPA"]) < 1.5
    assert _ask(board, 2, "SET", "VAC", "1").values == {"VAC": "1"}
    assert world.vacuum
    clock.advance(0.2)
    assert 13.0 < float(_ask(board, 3, "GET", "VAC_KPA").values["VAC_KPA"]) < 17.0
    assert 78.0 < float(_ask(board, 4, "GET", "SUPPLY_KPA").values["SUPPLY_KPA"]) < 82.0


def test_inputs_come_from_the_fault_board(rig: tuple) -> None:
    board, _, _, _, faults = rig
    faults.apply({"kind": "estop", "on": True})
    faults.apply({"kind": "door", "open": True})
    faults.apply({"kind": "vacuum_supply", "kpa": 20.0})
    values = _ask(board, 9, "STATUS").values
    assert (values["ESTOP"], values["DOOR"]) == ("1", "1")
    assert 18.0 < float(values["SUPPLY_KPA"]) < 22.0


def test_index_runs_and_is_refused_with_the_door_open(rig: tuple) -> None:
    board, world, _, clock, faults = rig
    faults.apply({"kind": "door", "open": True})
    refused = _ask(board, 1, "SET", "INDEX", "1")
    assert (refused.ok, refused.code) == (False, proto.ERR_INTERLOCK)
    faults.apply({"kind": "door", "open": False})
    assert _ask(board, 2, "SET", "INDEX", "1").values == {"INDEX": "1"}
    assert _ask(board, 3, "GET", "INDEX_DONE").values == {"INDEX_DONE": "0"}
    clock.advance(1.6)
    world.tick()
    assert _ask(board, 4, "GET", "INDEX_DONE").values == {"INDEX_DONE": "1"}
    assert _ask(board, 5, "GET", "INDEX").values == {"INDEX": "0"}


@pytest.mark.parametrize(
    ("line", "code", "seq"),
    [
        (b"7 SET VAC 1*00\n", proto.ERR_CHECKSUM, 7),
        (proto.frame("7 FLY") , proto.ERR_UNKNOWN_COMMAND, 7),
        (proto.frame("8 SET VAC 2"), proto.ERR_ARGUMENT, 8),
        (proto.frame("9 GET NOTHING"), proto.ERR_ARGUMENT, 9),
        (b"hello\n", proto.ERR_MALFORMED, None),
        (b"\n", proto.ERR_MALFORMED, None),
        (b"\xff\xfe*12\n", proto.ERR_MALFORMED, None),
        (proto.frame("x PING"), proto.ERR_MALFORMED, None),
    ],
)
def test_bad_lines_get_an_error_reply(rig: tuple, line: bytes, code: str, seq: int | None) -> None:
    board = rig[0]
    reply = proto.decode_reply(board.answer(line))
    assert (reply.ok, reply.code, reply.seq) == (False, code, seq)


def test_overlong_line_gets_one_error_then_the_board_carries_on(rig: tuple) -> None:
    board = rig[0]
    replies = board.feed(b"A" * 150)
    replies += board.feed(b"B" * 150)
    replies += board.feed(b"C" * 10 + b"\n" + proto.Request(5, "PING").encode())
    decoded = [proto.decode_reply(r) for r in replies]
    assert [(r.ok, r.code) for r in decoded] == [(False, proto.ERR_TOO_LONG), (True, "")]
    assert decoded[1].seq == 5


def test_plain_pyserial_client_over_the_pty(rig: tuple) -> None:
    board, world, *_ = rig
    board.start()
    with serial.Serial(board.path, 115200, timeout=2.0) as port:
        port.write(proto.Request(11, "SET", ("VAC", "1")).encode())
        assert proto.decode_reply(port.readline()) == proto.Reply(11, True, {"VAC": "1"})
        port.write(b"garbage without checksum\n")
        bad = proto.decode_reply(port.readline())
        assert (bad.ok, bad.code) == (False, proto.ERR_MALFORMED)
        port.write(proto.Request(12, "GET", ("VAC",)).encode())
        assert proto.decode_reply(port.readline()).values == {"VAC": "1"}
    deadline = time.monotonic() + 1.0
    while board.lines_served < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert world.vacuum


def test_cr_and_crlf_line_ends_get_one_reply_each(rig: tuple) -> None:
    board = rig[0]
    ping = proto.Request(3, "PING").encode()[:-1]  # without its LF
    replies = board.feed(ping + b"\r")
    replies += board.feed(b"\n" + ping + b"\r\n" + ping + b"\n\n")
    decoded = [proto.decode_reply(r) for r in replies]
    assert [r.ok for r in decoded] == [True, True, True, False]  # the bare LF is an error
    assert decoded[3].code == proto.ERR_MALFORMED


def test_random_garbage_gets_one_decodable_reply_per_line(rig: tuple) -> None:
    board = rig[0]
    rng = random.Random(5)
    lines = []
    for _ in range(300):
        body = bytes(rng.choice(b" *0123456789ABCDEF-SETGVACLIHTOP\x00\xff~")
                     for _ in range(rng.randint(0, 60)))
        lines.append(body.replace(b"\n", b"").replace(b"\r", b"") + b"\n")
    replies = board.feed(b"".join(lines))
    assert len(replies) == len(lines)
    for reply in replies:
        proto.decode_reply(reply)  # checksummed and well-formed, whatever came in
    assert _ask(board, 1, "PING").ok
