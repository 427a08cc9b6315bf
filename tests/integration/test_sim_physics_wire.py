"""``chipcell-sim --profile realistic`` over its wires: X reports IN-POS (Modbus, read by a
plain pymodbus client) and theta target reached (CiA 402 statusword bit 10, a canopen master
over socketcand) only once the ringing after a move is inside the in-position window; the IO
board reads the machine temperature and loads a wafer from the magazine in its realistic
time; the truth file holds the exact parameters of every error model."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import canopen
import pytest
from pymodbus.client import ModbusTcpClient

from drivers.errors import IoBoardError
from drivers.ioboard import IoBoard
from drivers.protocol import az_map, cia402
from drivers.protocol.az_map import ORIENTAL_AZ as M
from drivers.protocol.az_map import join32, split32
from tests.support.simproc import SimProcess

X_COUNTS = 10_000  # counts per mm (sim default)
THETA_COUNTS = 1_000  # counts per deg


@pytest.fixture(scope="module")
def realtime() -> Iterator[SimProcess]:
    with SimProcess("--profile", "realistic", "--seed", "3") as proc:
        yield proc


@pytest.fixture(scope="module")
def fast() -> Iterator[SimProcess]:
    with SimProcess("--profile", "realistic", "--seed", "3", "--time-scale", "20",
                    truth=True) as proc:
        yield proc


def _words(value: int) -> list[int]:
    return list(split32(value, True))


def test_modbus_in_pos_only_inside_the_window(realtime: SimProcess) -> None:
    assert realtime.ready["profile"] == "realistic"
    ep = realtime.ready["modbus"]["tcp"]
    device = realtime.ready["modbus"]["devices"]["x"]
    client = ModbusTcpClient(ep["host"], port=ep["port"], timeout=2.0, retries=0)
    assert client.connect()
    try:
        target = 100 * X_COUNTS  # 100 mm from the power-up position
        block = [*_words(0), *_words(az_map.OPERATION_ABSOLUTE), *_words(target),
                 *_words(400 * X_COUNTS), *_words(4000 * X_COUNTS), *_words(4000 * X_COUNTS),
                 *_words(1000), *_words(az_map.TRIGGER_START_ALL)]
        done = client.write_registers(M.operation_data_number.address, block, device_id=device)
        assert not done.isError()
        samples: list[tuple[float, int, int]] = []  # (read gap s, feedback, output status)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            t0 = time.monotonic()
            fb = client.read_holding_registers(M.feedback_position.address, count=2,
                                               device_id=device)
            st = client.read_holding_registers(M.output_status.address, count=2,
                                               device_id=device)
            assert not fb.isError() and not st.isError()
            gap = time.monotonic() - t0
            feedback = join32(fb.registers[0], fb.registers[1], True)
            samples.append((gap, feedback, st.registers[1]))
            if st.registers[1] & az_map.OUTPUT_IN_POS and len(samples) > 5:
                break
    finally:
        client.close()
    window = 10  # counts: 1 um, the realistic in-position window
    stopped = [s for s in samples if not s[2] & az_map.OUTPUT_MOVE]
    in_pos = [s for s in stopped if s[2] & az_map.OUTPUT_IN_POS]
    assert in_pos, f"IN-POS never came; last samples {samples[-5:]}"
    # the feedback was read just before the status: within the 10 ms window time
    for gap, feedback, _ in in_pos:
        if gap < 0.005:
            assert abs(feedback - target) <= window
    ringing = [s for s in stopped if not s[2] & az_map.OUTPUT_IN_POS
               and window < abs(s[1] - target) < 200]
    assert ringing, "no sample of the ringing after the move (MOVE off, IN-POS off)"


def test_canopen_target_reached_only_inside_the_window(realtime: SimProcess) -> None:
    ep = realtime.ready["can"]["socketcand"]
    network = canopen.Network()
    network.connect(interface="socketcand", host=ep["host"], port=ep["port"],
                    channel=ep["channel"], tcp_tune=True)
    node_id = realtime.ready["can"]["nodes"]["theta"]
    node = canopen.RemoteNode(node_id, realtime.ready["can"]["eds"])
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    try:
        assert int(node.sdo[0x6067].raw) == 1  # 0.001 deg in counts
        assert int(node.sdo[0x6068].raw) == 10  # ms
        node.sdo[0x6060].raw = cia402.MODE_PROFILE_POSITION
        for value in (0x06, 0x07, 0x0F):
            node.sdo[0x6040].raw = value
        target = 90 * THETA_COUNTS
        node.sdo[0x6083].raw = 7200 * THETA_COUNTS  # the axis maxima: the hardest ring
        node.sdo[0x6084].raw = 7200 * THETA_COUNTS
        node.sdo[0x6081].raw = 720 * THETA_COUNTS
        node.sdo[0x607A].raw = target
        node.sdo[0x6040].raw = 0x3F  # new set-point, change immediately
        node.sdo[0x6040].raw = 0x0F
        samples: list[tuple[float, int, int]] = []
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            t0 = time.monotonic()
            position = int(node.sdo[0x6064].raw)
            sw = int(node.sdo[0x6041].raw)
            samples.append((time.monotonic() - t0, position, sw))
            if sw & cia402.SW_TARGET_REACHED and abs(position - target) < 50:
                break
        node.sdo[0x6040].raw = 0x06
    finally:
        network.disconnect()
    reached = [s for s in samples if s[2] & cia402.SW_TARGET_REACHED]
    assert reached, f"target never reached; last samples {samples[-5:]}"
    for gap, position, _ in reached:
        if gap < 0.005:
            assert abs(position - target) <= 1
    ringing = [s for s in samples if not s[2] & cia402.SW_TARGET_REACHED
               and 1 < abs(s[1] - target) < 20]
    assert ringing, "no sample of the ringing near the target before bit 10"


def test_temperature_and_wafer_load_over_the_io_board(fast: SimProcess) -> None:
    board = IoBoard.open(fast.ready["io"]["port"], timeout=1.0)
    try:
        thermal = fast.truth()["imperfections"]["thermal"]
        t_power_up = thermal["ambient_c"] + thermal["ambient_swing_k"] * math.sin(
            math.radians(thermal["phase_deg"]))
        reading = board.temperature_c()
        assert t_power_up - 0.15 <= reading <= t_power_up + 0.6  # a minute's warm-up at most
        assert board.wafer_slot() == 1 and board.wafer_done()
        start = time.monotonic()
        board.load_wafer(3)
        assert not board.wafer_done()
        while not board.wafer_done():
            assert time.monotonic() - start < 10.0, "wafer exchange never finished"
            time.sleep(0.02)
        machine_s = (time.monotonic() - start) * 20.0
        assert machine_s >= 0.9 * (6.0 + 8.0)  # realistic unload + load
        assert board.wafer_slot() == 3
        with pytest.raises(ValueError, match="wafer slot"):
            board.load_wafer(0)
        with pytest.raises(IoBoardError) as refused:
            board.request("SET", "WAFER", "7")
        assert refused.value.code == "E03"
    finally:
        board.close()
    deadline = time.monotonic() + 5.0
    while fast.truth()["wafer"]["loaded"] != 3:
        assert time.monotonic() < deadline, "truth never showed wafer 3 on the chuck"
        time.sleep(0.05)
    truth = fast.truth()
    imp = truth["imperfections"]
    assert imp["profile"] == "realistic"
    assert imp["axes"]["x"]["settling"]["excitation"] == 0.12
    assert imp["axes"]["x"]["backlash"]["play"] == 0.003
    assert imp["axes"]["theta"]["in_position_time_s"] == 0.01
    assert imp["magazine"]["exchanges"][0]["to"] == 3
    assert [s["id"] for s in imp["magazine"]["slots"]] == ["W1", "W2", "W3", "W4"]
    assert set(imp["tape"]["wafers"]) == {"W1", "W2", "W3", "W4"}
    assert imp["pick"]["enabled"] and imp["place"]["enabled"] and imp["optics"]["enabled"]
    assert {d["wafer"] for d in truth["dies"]} == {"W1", "W2", "W3", "W4"}
