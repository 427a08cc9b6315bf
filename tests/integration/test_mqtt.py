"""MQTT fleet data against a real broker: Debian's ``mosquitto``, started here on a free
loopback port as a subprocess, and an independent paho subscriber.

"Exactly once" is checked after de-duplication by message id (the publisher delivers at
least once: a message whose PUBACK was lost, or that was in flight at a restart, comes again
with the same id). Every finished unit must arrive, each exactly once after de-duplication,
also when the broker is killed (SIGKILL) and restarted while units are being recorded, when
the publisher starts while the broker is away, and when the controller dies between a unit's
journal commit and its outbox write. The whole file takes 24-40 s here (load 11-14), most
of it the chipcell job against the sim (seed 1's calibration is shared with other tests).
"""

from __future__ import annotations

import contextlib
import dataclasses
import getpass
import json
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import paho.mqtt.client as paho
import pytest

from controller.config import StationConfig
from controller.demo.ready import sim_mapping
from controller.job.run import run_job
from controller.journal import Journal
from controller.line.mqtt import MqttPublisher, start_mqtt
from controller.line.mqtt_config import MqttConfig
from controller.station.access import StationAccess
from controller.station.states import StateMachine
from drivers.config import DriversConfig
from tests.integration.job_support import (
    TIME_SCALE,
    calibration_for,
    job_with,
    journal_rows,
    journal_units,
    station_config,
)
from tests.support.simproc import SimProcess
from tests.support.waits import free_port

MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto"
                                          if os.path.exists("/usr/sbin/mosquitto") else None)
pytestmark = pytest.mark.skipif(MOSQUITTO is None,
                                reason="mosquitto not installed (Debian package mosquitto)")
PREFIX = "fleet-test"


class Broker:
    """mosquitto on 127.0.0.1:``port`` with a persistent store saved every second (so the
    test subscriber's session, subscribed more than a second before a kill, survives it and
    the broker queues what arrives before the subscriber is back)."""

    def __init__(self, folder: Path, port: int) -> None:
        self.folder, self.port = folder, port
        folder.mkdir(parents=True, exist_ok=True)
        self.conf = folder / "mosquitto.conf"
        # run as this user (as root mosquitto would drop to user "mosquitto", which cannot
        # write its store or log in the test's private folder: no persistence at all)
        self.conf.write_text(
            f"user {getpass.getuser()}\n"
            f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence true\n"
            f"persistence_location {folder}/\nautosave_interval 1\n"
            f"log_dest file {folder}/mosquitto.log\n")
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout: float = 10.0) -> None:
        assert MOSQUITTO is not None
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited {self.proc.returncode}: "
                                   f"{self.log_tail()}")
            with contextlib.suppress(OSError), socket.create_connection(
                    ("127.0.0.1", self.port), 0.2):
                return
            time.sleep(0.05)
        raise RuntimeError(f"mosquitto not listening on {self.port}: {self.log_tail()}")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.kill()

    def log_tail(self) -> str:
        log = self.folder / "mosquitto.log"
        return log.read_text()[-800:] if log.exists() else ""


class Subscriber:
    """An independent paho client with a persistent session on ``PREFIX/#`` (QoS 1)."""

    def __init__(self, port: int) -> None:
        self.messages: list[dict[str, Any]] = []
        self.lock = threading.Lock()
        self.client = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id="test-fleet-sub",
                                  clean_session=False, protocol=paho.MQTTv311)
        self.client.on_connect = self._on_connect
        self.client.on_message = self._on_message
        self.client.reconnect_delay_set(1, 1)
        self.subscribed = threading.Event()
        self.subscribed_at = 0.0
        self.client.connect_async("127.0.0.1", port, 30)
        self.client.loop_start()

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason: Any,
                    properties: Any) -> None:
        client.subscribe(f"{PREFIX}/#", qos=1)
        if not self.subscribed.is_set():
            self.subscribed_at = time.monotonic()
        self.subscribed.set()

    def persisted(self) -> None:
        """Wait until the broker has saved this session (it saves every second)."""
        time.sleep(max(0.0, self.subscribed_at + 2.0 - time.monotonic()))

    def _on_message(self, client: Any, userdata: Any, msg: Any) -> None:
        with self.lock:
            self.messages.append({"topic": msg.topic, **json.loads(msg.payload)})

    def of_kind(self, kind: str) -> list[dict[str, Any]]:
        with self.lock:
            return [m for m in self.messages if m["kind"] == kind]

    def wait(self, check: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not check():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for {what}")
            time.sleep(0.05)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()
        self.client.on_connect = None
        self.client.on_message = None
        # paho closes its socket pair only when the client is collected: drop it here, so a
        # failed test's traceback (which keeps this object) does not keep the sockets open
        del self.client


def sim_config(folder: Path, ready: dict[str, Any]) -> StationConfig:
    """The station config for a running sim with the drives' communication watchdogs at 2 s
    (not 0.5 s): these tests are about maps and messages, and a loaded 2-core machine stalls
    the sim's replies long enough to trip the shorter watchdog now and then."""
    data = sim_mapping(ready)
    for axis in data["axes"].values():
        axis["watchdog_s"] = 2.0
    return dataclasses.replace(station_config(folder, ready),
                               drivers=DriversConfig.from_mapping(data))


def unit_ids(messages: list[dict[str, Any]]) -> list[int]:
    """unit ids of the ``unit`` messages, one per distinct message id."""
    unique = {m["id"]: m for m in messages}
    return sorted(m["unit"]["unit_id"] for m in unique.values())


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    b = Broker(tmp_path / "broker", free_port())
    try:
        yield b
    finally:
        b.stop()


def mqtt_config(port: int) -> MqttConfig:
    return MqttConfig(enabled=True, port=port, topic_prefix=PREFIX, reconnect_max_s=1.0)


def open_journal(path: Path) -> Journal:
    journal = Journal.open(path)
    journal.start_job("J1", "digest", station_id="st1", die_count=100)
    return journal


def place(journal: Journal, n: int, start: int = 0) -> list[int]:
    out = []
    for i in range(start, start + n):
        uid = journal.record_unit(f"W1-R00C{i:02d}", wafer_id="W1", wafer_row=0, wafer_col=i,
                                  result="pending")
        journal.update_unit(uid, site_id=f"S1-{i:02d}", result="placed")
        out.append(uid)
    return out


def test_units_wait_in_the_outbox_while_the_broker_is_away_and_after_a_restart(
        tmp_path: Path, broker: Broker) -> None:
    journal = open_journal(tmp_path / "journal.sqlite")
    access = StationAccess(StateMachine(), journal)
    first = MqttPublisher(mqtt_config(broker.port), journal, "st1")
    remove = access.subscribe(first.handle)
    first.start()
    placed = place(journal, 5)
    time.sleep(0.5)
    assert journal.outbox_counts() == {"pending": 5, "sent": 0}
    remove()
    first.close(flush_s=0.0)  # the controller goes away with 5 messages unsent
    placed += place(journal, 2, start=5)  # killed between commit and outbox write: no message
    assert journal.outbox_counts()["pending"] == 5
    access.close()
    journal.close()

    broker.start()
    sub = Subscriber(broker.port)
    try:
        assert sub.subscribed.wait(10)
        journal = Journal.open(tmp_path / "journal.sqlite")
        journal.resume_job("J1")
        access = StationAccess(StateMachine(), journal)
        lines: list[str] = []
        close = start_mqtt(mqtt_config(broker.port), access, lines.append, "st1")
        try:
            assert "2 unit(s) found unsent" in lines[0], lines
            placed += place(journal, 3, start=7)
            sub.wait(lambda: len(set(unit_ids(sub.of_kind("unit")))) >= 10, 20,
                     "10 units")
        finally:
            close()
        assert unit_ids(sub.of_kind("unit")) == sorted(placed)
        assert journal.outbox_counts() == {"pending": 0, "sent": 10}
        assert journal.outbox_prune(3600.0) == 0  # delivered just now: kept
        journal.outbox_add("st1/J1/unit/999", f"{PREFIX}/st1/unit", "{}")  # never delivered
        assert journal.outbox_prune(0.0) == 10
        assert journal.outbox_counts() == {"pending": 1, "sent": 0}
        m = sub.of_kind("unit")[0]
        assert m["topic"] == f"{PREFIX}/st1/unit" and m["station"] == "st1" and m["job"] == "J1"
        assert m["id"] == f"st1/J1/unit/{m['unit']['unit_id']}"
        assert m["unit"]["result"] == "placed" and m["unit"]["site_id"].startswith("S1-")
    finally:
        sub.close()
        journal.close()


def test_every_unit_arrives_once_when_the_broker_is_killed_and_restarted(
        tmp_path: Path, broker: Broker) -> None:
    broker.start()
    sub = Subscriber(broker.port)
    journal = open_journal(tmp_path / "journal.sqlite")
    machine = StateMachine()
    access = StationAccess(machine, journal)
    close = start_mqtt(mqtt_config(broker.port), access, lambda line: None, "st1")
    placed: list[int] = []
    try:
        assert sub.subscribed.wait(10)
        for i in range(60):
            placed += place(journal, 1, start=i)
            if i == 20:
                sub.wait(lambda: len(sub.of_kind("unit")) >= 10, 10, "units before the kill")
                sub.persisted()
                broker.kill()
            if i == 35:
                broker.start()
            time.sleep(0.02)
        machine.command("Reset", reason="test")
        sub.wait(lambda: len(set(unit_ids(sub.of_kind("unit")))) >= 60, 30, "60 units")
        sub.wait(lambda: bool(sub.of_kind("state")), 10, "the state change")
    finally:
        close()
        sub.close()
        access.close()
    received = sub.of_kind("unit")
    assert unit_ids(received) == sorted(placed)  # each once, after de-duplication by id
    print(f"broker kill: 60 units, {len(received)} unit messages received "
          f"({len(received) - 60} duplicates dropped by id)")
    assert len(received) >= 60
    state = sub.of_kind("state")[0]
    assert state["state"]["target"] == "Resetting" and state["topic"] == f"{PREFIX}/st1/state"
    assert journal.outbox_counts()["pending"] == 0
    journal.close()


def test_a_job_publishes_every_unit_once_across_a_broker_kill_mid_job(
        tmp_path: Path, broker: Broker) -> None:
    """``chipcell run``'s job (8 dies) with ``[mqtt]`` on: the broker is killed after the
    second unit and restarted once two more units have finished (seed 1's calibration, 10x)."""
    calibration_for(1, tmp_path)
    broker.start()
    sub = Subscriber(broker.port)
    outage: dict[str, float] = {}
    journal_path = tmp_path / "unset"

    def kill_and_restart() -> None:
        sub.wait(lambda: len(sub.of_kind("unit")) >= 2, 120, "2 units before the kill")
        sub.persisted()
        outage["killed"] = time.time()
        broker.kill()
        time.sleep(0.5)
        deadline = time.monotonic() + 20.0  # away until two more units have finished
        while time.monotonic() < deadline and len(journal_rows(
                journal_path, "SELECT unit_id FROM units WHERE finished > ?",
                (outage["killed"],))) < 2:
            time.sleep(0.1)
        broker.start()
        outage["restarted"] = time.time()

    killer = threading.Thread(target=kill_and_restart, name="broker-killer")
    try:
        assert sub.subscribed.wait(10)
        with SimProcess("--seed", "1", "--time-scale", TIME_SCALE) as sim:
            config = sim_config(tmp_path, sim.ready)
            config = dataclasses.replace(config, mqtt=mqtt_config(broker.port))
            journal_path = config.journal_path
            killer.start()
            result = run_job(config, job_with(8), time_scale=float(TIME_SCALE),
                             say=lambda line: None, operator_timeout_s=5.0, api=False,
                             progress=False)
        killer.join(30)
        assert result.status == "complete", result.message
        units = journal_units(config.journal_path)
        final = sorted(u["unit_id"] for u in units if u["result"] != "pending")
        during = [u for u in units if u["finished"]
                  and outage["killed"] < u["finished"] < outage["restarted"]]
        assert len(during) >= 2, "units must finish while the broker is away"
        sub.wait(lambda: len(set(unit_ids(sub.of_kind("unit")))) >= len(final), 30,
                 f"{len(final)} units")
        received = sub.of_kind("unit")
        assert unit_ids(received) == final  # every finished unit, once after de-duplication
        print(f"job with a broker kill: {len(final)} units ({len(during)} finished while the "
              f"broker was away), {len(received)} unit messages received "
              f"({len(received) - len(final)} duplicates dropped by id)")
        placed = {u["unit_id"] for u in units if u["result"] == "placed"}
        assert len(placed) == 8
        assert placed <= {m["unit"]["unit_id"] for m in received
                          if m["unit"]["result"] == "placed"}
        targets = [m["state"]["target"] for m in sub.of_kind("state")]
        assert "Execute" in targets and "Complete" in targets, targets
    finally:
        if killer.is_alive():
            killer.join(30)
        sub.close()


@pytest.mark.parametrize(
    ("table", "needle"),
    [
        ({"topic_prefix": "a/#"}, "mqtt.topic_prefix: must be a non-empty topic"),
        ({"topic_prefix": "/a"}, "mqtt.topic_prefix"),
        ({"qos": 0}, "mqtt.qos"),
        ({"password_env": "X"}, "mqtt.username: password_env needs a username"),
        ({"ca_file": "ca.pem"}, "mqtt.ca_file: a CA file needs tls = true"),
        ({"colour": 1}, "mqtt.colour"),
    ],
)
def test_bad_mqtt_settings_are_refused_naming_the_key(table: dict[str, Any],
                                                      needle: str) -> None:
    from controller.config import ConfigError, parse_station_config

    with pytest.raises(ConfigError) as info:
        parse_station_config({"station": {"id": "st1"}, "mqtt": table}, Path("."))
    assert needle in str(info.value), info.value


def test_a_password_variable_that_is_not_set_is_refused(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    from controller.line.mqtt import MqttStartError

    monkeypatch.delenv("CHIPCELL_TEST_MQTT_PW", raising=False)
    config = MqttConfig(enabled=True, username="u", password_env="CHIPCELL_TEST_MQTT_PW")
    with Journal.open(tmp_path / "j.sqlite") as journal, \
            pytest.raises(MqttStartError, match="CHIPCELL_TEST_MQTT_PW is not set"):
        MqttPublisher(config, journal, "st1")
