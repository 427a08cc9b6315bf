"""Cancellable waits, stops that overtake other threads' requests, the Modbus keep-alive and
watchdog registers, CANopen watchdog settings, Station.make_safe and the OpenCV camera's
buffer handling. Injected clocks; real sockets only against in-process loopback peers."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pymodbus.client import ModbusTcpClient

from drivers.axis import DriveState, wait_all
from drivers.camera import OpenCVCamera
from drivers.can_network import CanNetwork
from drivers.canopen_axis import CanopenAxis, _emcy_text
from drivers.errors import (
    CommunicationTimeout,
    DriveAlarm,
    DriverConfigError,
    MotionCancelled,
)
from drivers.ioboard import IoBoard
from drivers.modbus_axis import ModbusAxis
from drivers.modbus_link import KeepAlive, ModbusLink, RequestGate
from drivers.protocol import ioboard as proto
from drivers.safety import AxisLimits, MotionGuard
from drivers.station import Station
from sim.clock import ManualClock
from tests.unit.drivers.fakes import (
    MemoryAxis,
    RecordingLink,
    ScriptedSerial,
    peer,
    standard_answer,
)

STOP_ON = bytes.fromhex("0000 000B 01 10 007C 0002 04 0000 0020")
STOP_OFF = bytes.fromhex("0000 000B 01 10 007C 0002 04 0000 0000")
COMM_TIMEOUT_ADDRESS = 0x00F0


# --- cancellable waits -------------------------------------------------------------------------
class CountingAxis(MemoryAxis):
    """A MemoryAxis that counts status reads and runs ``on_sleep`` after each poll's sleep."""

    def __init__(self, name: str, clock: ManualClock, **kw: Any) -> None:
        super().__init__(name, **kw)
        self.reads = 0
        self.on_sleep: Callable[[int], None] = lambda polls: None
        self._clock = clock.now
        self.polls = 0

        def sleep(dt: float) -> None:
            clock.sleep(dt)
            self.polls += 1
            self.on_sleep(self.polls)

        self._sleep = sleep

    def _read_state(self) -> DriveState:
        self.reads += 1
        return super()._read_state()


def cancel_after(axis: CountingAxis, polls: int) -> threading.Event:
    cancel = threading.Event()

    def on_sleep(n: int) -> None:
        if n == polls:
            cancel.set()

    axis.on_sleep = on_sleep
    return cancel


def test_wait_in_position_raises_motion_cancelled_at_the_next_poll() -> None:
    axis = CountingAxis("x", ManualClock())
    axis.move_to(5.0)
    axis.moving = True
    cancel = cancel_after(axis, 3)
    with pytest.raises(MotionCancelled) as info:
        axis.wait_in_position(10.0, cancel=cancel)
    assert info.value.axis == "x"
    assert axis.reads == 3, "no status read after the poll on which the event was seen"
    assert axis.moving and ("stop", ()) not in axis.calls, "cancelling does not stop the axis"


def test_a_wait_whose_move_another_thread_stopped_is_not_reported_done() -> None:
    axis = CountingAxis("x", ManualClock())
    axis.move_to(5.0)
    axis.moving = True

    def stop_elsewhere(polls: int) -> None:
        if polls == 2:
            axis.quick_stop()  # the state listener, from its own thread
            axis.moving = False

    axis.on_sleep = stop_elsewhere
    with pytest.raises(MotionCancelled, match="stopped while waiting"):
        axis.wait_in_position(10.0)
    axis.wait_in_position(1.0)  # a new wait after the stop: waits for rest, as before
    homing = CountingAxis("z", ManualClock(), homed=False)

    def start_homing() -> None:  # a homing that the stop interrupts: never homed
        homing.moving = True

    homing._start_homing = start_homing  # type: ignore[method-assign]
    homing.homed = False
    homing.on_sleep = lambda polls: homing.stop() if polls == 1 else None
    with pytest.raises(MotionCancelled, match="homing was stopped"):
        homing.home(30.0)
    assert homing.reads == 2


def test_homing_and_wait_all_are_cancellable_and_guarded_axes_pass_it_on() -> None:
    clock = ManualClock()
    axis = CountingAxis("z", clock, homed=False)
    axis.homed = False

    def start_homing() -> None:  # a homing that never ends
        axis.calls.append(("home", ()))
        axis.moving = True

    axis._start_homing = start_homing  # type: ignore[method-assign]
    guard = MotionGuard({"z": AxisLimits(-10.0, 0.0, 100.0, 1000.0)})
    z = guard.wrap(axis)
    with pytest.raises(MotionCancelled):
        z.home(30.0, cancel_after(axis, 2))
    assert axis.reads == 2 and "z" not in guard.homed
    x = CountingAxis("x", clock)
    x.move_to(1.0)
    x.moving = True
    reads_before = x.reads
    with pytest.raises(MotionCancelled):
        wait_all([x], 5.0, clock=clock.now, cancel=cancel_after(x, 1))
    assert x.reads - reads_before == 1
    already = threading.Event()
    already.set()
    with pytest.raises(MotionCancelled):
        guard.axes["z"].wait_in_position(1.0, already)
    x.moving = False
    wait_all([x], 1.0, clock=clock.now, cancel=threading.Event())  # an unset event: no effect


# --- Modbus: stops go first and void moves they overtake ---------------------------------------
def test_a_stop_goes_before_a_waiting_move_and_the_move_is_not_sent() -> None:
    release = threading.Event()
    first_read = threading.Event()

    def answer(frame: bytes) -> bytes | None:
        if frame[7] == 3 and not first_read.is_set():
            first_read.set()
            release.wait(5.0)  # the poll stays in flight until the other two wait
        return standard_answer({})(frame)

    with peer(answer) as server:
        link = ModbusLink.tcp("127.0.0.1", server.port, timeout=2.0, retries=0)
        axis = ModbusAxis("x", link, 1, unit="mm", scale=10000, default_velocity=50.0,
                          default_accel=1000.0)
        results: dict[str, object] = {}

        def run(name: str, call: Callable[[], object]) -> threading.Thread:
            def body() -> None:
                try:
                    results[name] = call()
                except Exception as exc:  # reported by the assertions
                    results[name] = exc

            thread = threading.Thread(target=body, name=name)
            thread.start()
            return thread

        try:
            threads = [run("poll", axis.keep_alive)]  # one read
            assert first_read.wait(2.0)
            threads.append(run("poll2", axis.keep_alive))
            _wait_until(lambda: link._gate.waiting == 1)
            threads.append(run("move", lambda: axis.move_to(50.0)))
            _wait_until(lambda: link._gate.waiting == 2)
            threads.append(run("stop", axis.quick_stop))
            _wait_until(lambda: link._gate.waiting == 3)
            release.set()
            for thread in threads:
                thread.join(5.0)
        finally:
            release.set()
            link.close()
    assert isinstance(results["move"], MotionCancelled)
    kinds = ["read" if f[7] == 3 else f[2:] for f in server.frames]
    assert kinds[1:3] == [STOP_ON, STOP_OFF], "the stop goes before the poll queued earlier"
    assert kinds == ["read", STOP_ON, STOP_OFF, "read"], "the overtaken move is never sent"


def gate_order(gate: RequestGate) -> list[str]:
    """Who enters ``gate`` in what order: "first" holds it while "poll" and "move" (ordinary)
    and then "stop" (urgent) line up."""
    order: list[str] = []
    hold = threading.Event()

    def enter(name: str, urgent: bool) -> None:
        with gate.turn(name, urgent):
            order.append(name)
            if name == "first":
                hold.wait(2.0)

    threads = [threading.Thread(target=enter, args=("first", False))]
    threads[0].start()
    _wait_until(lambda: order == ["first"])
    for waiting, (name, urgent) in enumerate((("poll", False), ("move", False),
                                              ("stop", True)), start=1):
        threads.append(threading.Thread(target=enter, args=(name, urgent)))
        threads[-1].start()
        _wait_until(lambda n=waiting: gate.waiting == n)  # type: ignore[misc]
    hold.set()
    for thread in threads:
        thread.join(2.0)
    return order


def test_urgent_requests_enter_the_gate_before_ordinary_ones_waiting() -> None:
    gate = RequestGate("test link")
    for _ in range(20):  # without the priority the order is the scheduler's: it varies
        order = gate_order(gate)
        assert order[:2] == ["first", "stop"], order


def test_a_retry_queues_behind_requests_that_arrived_meanwhile() -> None:
    gate = RequestGate("test link")
    order: list[str] = []
    other = threading.Thread(target=lambda: _enter(gate, "other", order), name="other")
    with gate.turn("a"):
        order.append("a, try 1")
        other.start()
        _wait_until(lambda: gate.waiting == 1)
    with gate.turn("a"):  # the retry, at once: the request waiting goes first
        order.append("a, try 2")
    other.join(2.0)
    assert order == ["a, try 1", "other", "a, try 2"]


def test_a_hung_request_in_flight_is_a_timeout_not_a_hang() -> None:
    gate = RequestGate("test link", busy_timeout=0.01)
    with gate.turn("x"), pytest.raises(CommunicationTimeout, match="y: test link stayed busy"):
        _enter(gate, "y", [])  # same thread: the gate is busy whoever asks
    assert gate.waiting == 0
    with gate.turn("y"):  # and free again afterwards
        pass


def _enter(gate: RequestGate, name: str, order: list[str]) -> None:
    with gate.turn(name):
        order.append(name)


def test_io_board_request_goes_between_another_threads_retries() -> None:
    board: IoBoard

    def silent_first_try(data: bytes) -> bytes:
        pinger.start()  # another thread asks while this try is on the wire
        _wait_until(lambda: board._gate.waiting == 1)
        return b""  # no reply: the first request will retry

    serial = ScriptedSerial([silent_first_try,
                             lambda data: proto.Reply(2, True, {"banner": "CHIPCELL-IO 1"})
                             .encode(),
                             lambda data: proto.Reply(3, True, {"VAC_KPA": "55.0"}).encode()])
    board = IoBoard(serial, retries=2)
    banners: list[str] = []
    pinger = threading.Thread(target=lambda: banners.append(board.ping()), name="pinger")
    assert board.vacuum_kpa() == pytest.approx(55.0)
    pinger.join(2.0)
    assert banners == ["CHIPCELL-IO 1"]
    assert [proto.decode_request(w).command for w in serial.written] == ["GET", "PING", "GET"]


def test_a_stop_waits_for_the_request_in_flight_not_for_its_retries() -> None:
    first_read = threading.Event()

    def answer(frame: bytes) -> bytes | None:
        if frame[7] == 3:
            first_read.set()
            return None  # the drive does not answer reads: the poll retries
        return standard_answer({})(frame)

    with peer(answer) as server:
        link = ModbusLink.tcp("127.0.0.1", server.port, timeout=0.1, retries=3)
        axis = ModbusAxis("x", link, 1, unit="mm", scale=10000, default_velocity=50.0,
                          default_accel=1000.0)
        poll_error: list[Exception] = []

        def poll() -> None:
            try:
                axis.status  # noqa: B018
            except CommunicationTimeout as exc:
                poll_error.append(exc)

        poller = threading.Thread(target=poll, name="poller")
        try:
            poller.start()
            assert first_read.wait(2.0)
            axis.quick_stop()
            poller.join(5.0)
        finally:
            link.close()
    kinds = ["read" if f[7] == 3 else f[2:] for f in server.frames]
    assert kinds[:3] == ["read", STOP_ON, STOP_OFF], kinds
    assert kinds.count("read") == 4 and poll_error, "the poll went on with its retries"


def _wait_until(condition: Callable[[], bool], timeout: float = 2.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.001)


# --- Modbus watchdog and keep-alive ------------------------------------------------------------
def test_connect_writes_the_comm_timeout_and_close_switches_it_off() -> None:
    link = RecordingLink()
    axis = ModbusAxis("x", link, 1, unit="mm", scale=10000, default_velocity=50.0,
                      default_accel=1000.0, watchdog_s=0.5)
    axis.connect()
    assert link.requests[0] == ("write", 1, COMM_TIMEOUT_ADDRESS, (0, 500))
    axis.close()
    assert link.requests[-1] == ("write", 1, COMM_TIMEOUT_ADDRESS, (0, 0))
    off = RecordingLink()
    ModbusAxis("y", off, 2, unit="mm", scale=10000, default_velocity=50.0,
               default_accel=1000.0).connect()
    assert [r for r in off.requests if r[0] == "write"] == []
    with pytest.raises(DriverConfigError, match=r"drivers\.axes\.x\.watchdog_s"):
        ModbusAxis("x", link, 1, unit="mm", scale=1, default_velocity=1, default_accel=1,
                   watchdog_s=70.0)


def test_keep_alive_probes_only_a_drive_idle_for_its_interval() -> None:
    clock = ManualClock()
    with peer(standard_answer({})) as server:
        link = ModbusLink(lambda: ModbusTcpClient("127.0.0.1", port=server.port, timeout=0.5,
                                                  retries=0), "test link", clock=clock.now)
        axis = ModbusAxis("x", link, 1, unit="mm", scale=10000, default_velocity=50.0,
                          default_accel=1000.0)
        keeper = KeepAlive(link, clock=clock.now)
        keeper.add(1, 0.125, axis.keep_alive, "x")
        try:
            assert keeper.run_due() == pytest.approx(0.125)  # never talked to: probed now
            assert len(server.frames) == 1
            clock.sleep(0.1)
            assert keeper.run_due() == pytest.approx(0.025)
            assert len(server.frames) == 1, "not idle long enough: nothing sent"
            axis.enable()  # the controller's own request counts
            clock.sleep(0.1)
            keeper.run_due()
            assert len(server.frames) == 2
            clock.sleep(0.03)
            keeper.run_due()
            assert len(server.frames) == 3 and server.frames[-1][7] == 3
        finally:
            keeper.stop()
            link.close()


def test_keep_alive_of_a_silent_drive_is_one_try_and_is_logged_not_raised() -> None:
    with peer(lambda frame: None) as server:  # a drive that never answers
        link = ModbusLink.tcp("127.0.0.1", server.port, timeout=0.05, retries=2)
        axis = ModbusAxis("x", link, 1, unit="mm", scale=10000, default_velocity=50.0,
                          default_accel=1000.0)
        keeper = KeepAlive(link)
        keeper.add(1, 0.5, axis.keep_alive, "x")
        try:
            assert keeper.run_due() == pytest.approx(0.5, abs=0.1)  # not again at once
            assert len(server.frames) == 1, "one try: the thread is not held in retries"
        finally:
            keeper.stop()
            link.close()


# --- CANopen watchdog settings and texts -----------------------------------------------------
def test_canopen_watchdog_settings_are_checked() -> None:
    with pytest.raises(DriverConfigError, match=r"drivers\.can\.heartbeat_s"):
        CanNetwork("virtual", "x", heartbeat_s=-1.0)
    with pytest.raises(DriverConfigError, match=r"drivers\.can\.master_node_id"):
        CanNetwork("virtual", "x", master_node_id=128)
    net = CanNetwork("virtual", "x", heartbeat_s=0.5)
    with pytest.raises(DriverConfigError, match="heartbeat shorter"):
        CanopenAxis("z", net, 3, unit="mm", scale=1000, default_velocity=1, default_accel=1,
                    watchdog_s=0.5)
    silent = CanNetwork("virtual", "x", heartbeat_s=0.0)
    with pytest.raises(DriverConfigError, match=r"drivers\.axes\.z\.watchdog_s"):
        CanopenAxis("z", silent, 3, unit="mm", scale=1000, default_velocity=1,
                    default_accel=1, watchdog_s=0.5)


def test_heartbeat_loss_is_named_in_the_drive_alarm() -> None:
    text = _emcy_text(0x8130)
    assert "heartbeat lost" in text
    assert "heartbeat lost" in str(DriveAlarm("z", 0x8130, text))


# --- make_safe ---------------------------------------------------------------------------------
class DeadAxis(MemoryAxis):
    def _stop(self) -> None:
        raise CommunicationTimeout("drive y: no valid reply", "y")


def safe_station(z: MemoryAxis, y: MemoryAxis | None = None
                 ) -> tuple[Station, ScriptedSerial, dict[str, MemoryAxis]]:
    limits = {"x": AxisLimits(0.0, 300.0, 400.0, 4000.0),
              "y": AxisLimits(0.0, 200.0, 400.0, 4000.0),
              "z": AxisLimits(-10.0, 0.0, 100.0, 2000.0)}
    guard = MotionGuard(limits, z_safe=-1.0)
    raw = {"x": MemoryAxis("x", position=10.0), "y": y or MemoryAxis("y", position=5.0),
           "z": z}
    guarded = {name: guard.wrap(axis) for name, axis in raw.items()}
    guard.sync()
    serial = ScriptedSerial([])
    clock = ManualClock()
    station = Station(guarded, IoBoard(serial), {}, guard, [], clock=clock.now,
                      sleep=clock.sleep)
    return station, serial, raw


def test_make_safe_stops_everything_raises_z_and_leaves_the_io_alone() -> None:
    station, serial, raw = safe_station(MemoryAxis("z", position=-3.0), DeadAxis("y"))
    lines = station.make_safe(-0.5)
    assert lines[0] == "z: quick stop"
    assert "x: quick stop" in lines
    assert any(line.startswith("y: no answer (CommunicationTimeout: ") for line in lines)
    assert lines[-1] == "z: raised to -0.5 mm"
    assert ("stop", ()) in raw["x"].calls and ("stop", ()) in raw["z"].calls
    assert raw["z"].calls[-1][0] == "move" and raw["z"].calls[-1][1][0] == -500
    assert raw["z"].position == pytest.approx(-0.5)
    assert not [c for c in raw["x"].calls if c[0] == "move"], "no X/Y motion"
    assert serial.written == [], "vacuum and blow-off are not touched"


def test_make_safe_raises_z_only_when_that_is_safe() -> None:
    cases = {"not homed": MemoryAxis("z", position=-3.0, homed=False),
             "at or above": MemoryAxis("z", position=-0.2)}
    for why, z in cases.items():
        station, _, _ = safe_station(z)
        lines = station.make_safe(-0.5)
        assert why in lines[-1] and not [c for c in z.calls if c[0] == "move"]
    alarmed = MemoryAxis("z", position=-3.0)
    station, _, _ = safe_station(alarmed)
    alarmed.alarm = 0x10
    lines = station.make_safe(-0.5)
    assert any("drive alarm 0x0010" in line for line in lines)
    assert not [c for c in alarmed.calls if c[0] == "move"]
    station, _, raw = safe_station(MemoryAxis("z", position=-3.0))
    raw["x"].moving = True  # never comes to rest: reported after the timeout
    lines = station.make_safe(None, timeout=0.1)
    assert "x: still moving 0.1 s after the quick stop" in lines
    assert not [c for c in raw["z"].calls if c[0] == "move"], "z_up_to None: Z stays"


# --- OpenCV camera: no frame exposed before the request ---------------------------------------
class FakeLiveCapture:
    """A live capture: each grab/read takes the next exposure; records what was asked."""

    def __init__(self, accepts_buffer_size: bool) -> None:
        self.accepts = accepts_buffer_size
        self.sets: list[tuple[int, float]] = []
        self.frame = 0
        self.grabs = 0

    def isOpened(self) -> bool:  # noqa: N802 (cv2 API)
        return True

    def get(self, prop: int) -> float:
        return -1.0 if prop == cv2.CAP_PROP_FRAME_COUNT else 0.0

    def set(self, prop: int, value: float) -> bool:
        self.sets.append((prop, value))
        return self.accepts or prop != cv2.CAP_PROP_BUFFERSIZE

    def grab(self) -> bool:
        self.grabs += 1
        self.frame += 1
        return True

    def read(self) -> tuple[bool, np.ndarray]:
        self.frame += 1
        return True, np.full((4, 4), self.frame, np.uint8)

    def release(self) -> None:
        pass


def live_camera(capture: FakeLiveCapture) -> OpenCVCamera:
    class Live(OpenCVCamera):
        @staticmethod
        def _open_capture(source: int | str, open_timeout: float) -> Any:
            return capture

    return Live(0, name="live")


def test_live_opencv_camera_drops_what_the_driver_buffered() -> None:
    capture = FakeLiveCapture(accepts_buffer_size=True)
    cam = live_camera(capture)
    assert (cv2.CAP_PROP_BUFFERSIZE, 1) in capture.sets and cam.buffered_frames == 1
    assert int(cam.grab().image[0, 0]) == 2 and capture.grabs == 1  # frame 1 dropped
    refused = FakeLiveCapture(accepts_buffer_size=False)
    cam = live_camera(refused)
    assert cam.buffered_frames == OpenCVCamera.DEFAULT_DRIVER_BUFFERS
    assert int(cam.grab().image[0, 0]) == OpenCVCamera.DEFAULT_DRIVER_BUFFERS + 1


def test_opencv_camera_discards_buffered_frames_of_a_video_file(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10, (64, 48))
    for level in (20, 60, 100, 140, 180, 220):
        writer.write(np.full((48, 64, 3), level, np.uint8))
    writer.release()
    cam = OpenCVCamera(str(path), name="file", buffered_frames=1)
    try:
        assert not cam.buffer_size_set  # a file has no capture buffer to shrink
        levels = [int(cam.grab().image[10, 10]) for _ in range(3)]
        assert levels == pytest.approx([60, 140, 220], abs=3)
    finally:
        cam.close()
    with pytest.raises(ValueError, match="buffered_frames"):
        OpenCVCamera(str(path), buffered_frames=-1)

