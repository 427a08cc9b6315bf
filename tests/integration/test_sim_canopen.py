"""A canopen BaseNode402 master enables, homes and moves Z and theta of the sim process,
over the socketcand hub and over the emulated SLCAN adapter."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from tests.support.simproc import SimProcess

MOVES = {"z": (-80_000, -8.0), "theta": (90_000, 90.0)}  # counts, machine units


@pytest.fixture(scope="module")
def sim() -> Iterator[SimProcess]:
    with SimProcess("--time-scale", "10", "--seed", "2") as proc:
        yield proc


def _wait_status(node: BaseNode402, mask: int, value: int, timeout: float = 5.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sw = int(node.check_statusword())
        if sw & mask == value:
            return sw
    raise TimeoutError(f"node {node.id}: statusword never had {value:#06x} under {mask:#06x}")


def _exercise(network: canopen.Network, ready: dict[str, Any], sim: SimProcess) -> None:
    eds = ready["can"]["eds"]
    nodes = {name: BaseNode402(node_id, eds) for name, node_id in ready["can"]["nodes"].items()}
    for node in nodes.values():
        network.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = 1.0
        # generous real-time limits: CI machines are loaded (2 cores)
        node.TIMEOUT_SWITCH_STATE_FINAL = 5.0
        node.TIMEOUT_SWITCH_STATE_SINGLE = 2.0
        node.TIMEOUT_SWITCH_OP_MODE = 2.0
        node.TIMEOUT_CHECK_TPDO = 1.0
        node.nmt.state = "PRE-OPERATIONAL"
        node.setup_402_state_machine(read_pdos=True)
        node.nmt.state = "OPERATIONAL"
    network.sync.start(0.01)  # 10 ms SYNC: 4 TPDOs each
    try:
        for name, node in nodes.items():
            assert node.sdo[0x1000].raw == 0x00020192
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED"
            assert node.homing(timeout=10), f"{name}: homing failed"
            # homing() may have seen a TPDO taken before its start command (a drive homed
            # earlier still says "attained"): wait for attained on fresh statuswords
            _wait_status(node, 0x3400, 0x1400)
            assert node.is_homed()
            node.controlword = 0x0F  # bit 4 low again after homing (canopen 2.4 quirk)
            node.op_mode = "PROFILED POSITION"
            assert node.op_mode == "PROFILED POSITION"
            counts, _ = MOVES[name]
            node.rpdo[1]["Target position"].raw = counts
            node.controlword = 0x3F  # new set-point, change immediately
            _wait_status(node, 0x1000, 0x1000)  # set-point acknowledged
            node.controlword = 0x0F
            _wait_status(node, 0x1400, 0x0400)  # target reached, ack dropped
            assert node.tpdo_values[0x6064] == counts
        axes = sim.control({"cmd": "status"})["axes"]
        for name, (_, units) in MOVES.items():
            assert axes[name]["position"] == pytest.approx(units, abs=1e-3)
            assert axes[name]["homed"] and axes[name]["alarm"] == 0
    finally:
        network.sync.stop()
        for node in nodes.values():
            node.controlword = 0x06  # leave the drives ready, not enabled
        network.disconnect()


def test_base_node_402_over_socketcand_hub(sim: SimProcess) -> None:
    ep = sim.ready["can"]["socketcand"]
    network = canopen.Network()
    network.connect(interface="socketcand", host=ep["host"], port=ep["port"],
                    channel=ep["channel"], tcp_tune=True)
    _exercise(network, sim.ready, sim)


def test_base_node_402_over_slcan(sim: SimProcess) -> None:
    network = canopen.Network()
    network.connect(interface="slcan", channel=sim.ready["can"]["slcan"]["port"],
                    bitrate=sim.ready["can"]["bitrate"], sleep_after_open=0)
    _exercise(network, sim.ready, sim)
