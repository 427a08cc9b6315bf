"""CanNetwork.close on python-can's in-process virtual bus: the SYNC and heartbeat send
threads have ended before the bus is shut, so none of them sends on a closed bus (on
socketcand that raised OSError in the send thread: CI saw it at a test's teardown)."""

from __future__ import annotations

import threading

from drivers.can_network import CanNetwork


def _send_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("Cyclic send task")]


def test_close_waits_for_the_sync_and_heartbeat_send_threads() -> None:
    # periods long enough that a send thread is still asleep in its period when close returns,
    # unless close waited for it
    net = CanNetwork("virtual", "close-test", sync_period=0.4, heartbeat_s=0.4)
    before = set(_send_threads())
    net.open()
    started = [t for t in _send_threads() if t not in before]
    assert {t.name for t in started} == {"Cyclic send task for 0x80",
                                         f"Cyclic send task for 0x{0x700 + 127:X}"}
    net.close()
    assert [t.name for t in started if t.is_alive()] == []
    net.close()  # safe twice
