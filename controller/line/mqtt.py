"""MQTT fleet data: each unit's record, its faults and the state changes as plain JSON topics.

Topics, under ``[mqtt] topic_prefix`` and the station id (``chipcell/sim-1/...``):

- ``unit``: a unit reached its final result (placed, skipped_bad, missing, ...): the journal's
  unit record (die, wafer cell, pick pose, nozzle correction, site, target, post-place offset,
  result, reason, times);
- ``unit_update``: a finished unit's record changed afterwards (the post-place offsets of a
  unit are measured during the next unit's move);
- ``fault``: a recorded fault (class, message, source, action);
- ``state``: a PackML transition (source, target, cause, mode, reason).

Every payload is a JSON object ``{"id", "kind", "station", "job", "time", "software_version",
<kind>: {...}}``. ``id`` is unique per message and the same every time that message is sent
again (``<station>/<job>/unit/<unit id>`` for a unit), so a subscriber drops duplicates by id.

Delivery is store-and-forward through the journal's outbox table: a unit's and a fault's
message are committed to the outbox in the thread that recorded them, before anything goes on
the wire; state changes are queued in memory (a transition must not wait for a disk write)
and committed by the sender thread. The sender publishes the outbox in order with QoS 1 (or
2) and marks a message sent only on the broker's PUBACK (PUBCOMP). While the broker is away
messages wait in the outbox; paho reconnects (up to ``reconnect_max_s`` apart) and the sender
publishes everything still unacknowledged again, then goes on; at shutdown it keeps sending
(and reconnecting) for up to 3 s. At start every finished unit of the journal's current job
that has no message yet is added (a controller killed between the unit's commit and its
outbox write loses nothing). The result
is at-least-once delivery: after a lost PUBACK, a reconnect or a restart a message can arrive
twice, with the same id; de-duplicated by id, every unit arrives exactly once. Delivered
messages stay in the outbox for a week (:data:`OUTBOX_KEEP_S`), then go at the next start.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import queue
import threading
import time
import uuid
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import paho.mqtt.client as paho

from controller.line.mqtt_config import MqttConfig
from controller.version import software_version

if TYPE_CHECKING:
    from controller.journal import Journal, UnitRecord
    from controller.station.access import StationAccess, StationEvent

__all__ = ["MqttPublisher", "MqttStartError", "start_mqtt", "unit_message_id"]

log = logging.getLogger(__name__)

_BATCH = 50  # messages in flight at most
#: delivered messages are kept this long in the outbox (s), then pruned at the next start
OUTBOX_KEEP_S = 7 * 24 * 3600.0
_RESEND_S = 10.0  # a message unacknowledged this long on one connection is published again


class MqttStartError(RuntimeError):
    """The MQTT publisher cannot start: no journal to keep its outbox in, a password variable
    that is not set, a TLS CA file that cannot be used."""


def unit_message_id(station: str, job: str, unit_id: int) -> str:
    """The id of unit ``unit_id``'s ``unit`` message."""
    return f"{station}/{job}/unit/{unit_id}"


def _dumps(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, default=str, allow_nan=False)


class MqttPublisher:
    """Publishes ``journal``'s units and faults and the station's state changes (module doc).
    Feed it :class:`StationEvent` s through :meth:`handle` (it is a subscriber)."""

    def __init__(self, config: MqttConfig, journal: Journal, station_id: str,
                 client: paho.Client | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.journal = journal
        self.station = station_id
        self.base = f"{config.topic_prefix}/{station_id}"
        self._clock = clock
        self._states: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()
        self._acks: queue.SimpleQueue[int] = queue.SimpleQueue()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._connected_at = 0.0
        self._inflight: dict[int, tuple[int, float]] = {}  # mid -> (outbox seq, published)
        self._fresh = False
        self.published = 0
        self.acknowledged = 0
        self.client = client or self._make_client()
        self._thread: threading.Thread | None = None

    # ---- the client ----------------------------------------------------------------------
    def _make_client(self) -> paho.Client:
        cfg = self.config
        client = paho.Client(paho.CallbackAPIVersion.VERSION2,
                             client_id=cfg.client_id or f"chipcell-{self.station}",
                             clean_session=True, protocol=paho.MQTTv311)
        if cfg.username:
            password = None
            if cfg.password_env:
                password = os.environ.get(cfg.password_env)
                if password is None:
                    raise MqttStartError(f"mqtt.password_env: environment variable "
                                         f"{cfg.password_env} is not set")
            client.username_pw_set(cfg.username, password)
        if cfg.tls:
            try:
                client.tls_set(ca_certs=cfg.ca_file or None)
            except (OSError, ValueError) as exc:
                raise MqttStartError(f"mqtt.ca_file: cannot use {cfg.ca_file!r}: {exc}") from exc
        client.reconnect_delay_set(min_delay=1, max_delay=max(1, round(cfg.reconnect_max_s)))
        client.max_inflight_messages_set(_BATCH)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_publish = self._on_publish
        return client

    def _on_connect(self, client: Any, userdata: Any, flags: Any, reason: Any,
                    properties: Any) -> None:
        if getattr(reason, "is_failure", False):
            log.warning("mqtt: broker refused the connection: %s", reason)
            return
        log.info("mqtt: connected to %s:%s", self.config.host, self.config.port)
        self._connected_at = self._clock()
        self._fresh = True  # the sender publishes what is unacknowledged again
        self._connected.set()
        self._wake.set()

    def _on_disconnect(self, client: Any, userdata: Any, flags: Any, reason: Any,
                       properties: Any) -> None:
        if self._connected.is_set():
            log.warning("mqtt: disconnected from %s:%s (%s); messages wait in the outbox",
                        self.config.host, self.config.port, reason)
        self._connected.clear()

    def _on_publish(self, client: Any, userdata: Any, mid: int, reason: Any,
                    properties: Any) -> None:
        if getattr(reason, "is_failure", False):
            log.warning("mqtt: broker refused message %s: %s", mid, reason)
            return
        self._acks.put(mid)
        self._wake.set()

    # ---- messages ------------------------------------------------------------------------
    def _payload(self, kind: str, msg_id: str, job: str, body: dict[str, Any]) -> str:
        return _dumps({"id": msg_id, "kind": kind, "station": self.station, "job": job,
                       "time": time.time(), "software_version": software_version(),
                       kind.split("_")[0]: body})

    def _unit(self, data: dict[str, Any]) -> None:
        if data.get("result") in (None, "pending"):
            return
        job = str(data.get("job_id", ""))
        msg_id = unit_message_id(self.station, job, int(data["unit_id"]))
        kind = "unit"
        if self.journal.outbox_has(msg_id):
            digest = hashlib.sha256(_dumps(data).encode()).hexdigest()[:16]
            msg_id, kind = f"{msg_id}/update/{digest}", "unit_update"
        self.journal.outbox_add(msg_id, f"{self.base}/{kind}",
                                self._payload(kind, msg_id, job, data))

    def handle(self, event: StationEvent) -> None:
        """A station event: units and faults into the outbox now, states to the sender."""
        try:
            if event.kind == "unit":
                self._unit(dict(event.data))
            elif event.kind == "fault":
                job = str(event.data.get("job_id", ""))
                msg_id = f"{self.station}/{job}/fault/{event.data.get('fault_id')}"
                self.journal.outbox_add(msg_id, f"{self.base}/fault",
                                        self._payload("fault", msg_id, job, dict(event.data)))
            elif event.kind == "state":
                self._states.put({**event.data, "time": event.time})
            else:
                return
        except Exception:  # never fail the writer; the start-up scan adds lost units
            log.exception("mqtt: cannot queue a %s message", event.kind)
        self._wake.set()

    def add_missing_units(self) -> int:
        """Add a ``unit`` message for every finished unit of the journal's current job that
        has none (a restart after a kill); returns how many were added."""
        try:
            units: list[UnitRecord] = self.journal.units()
        except Exception as exc:  # no current job
            log.debug("mqtt: no current job to scan: %s", exc)
            return 0
        added = 0
        for rec in units:
            if rec.result.value == "pending":
                continue
            msg_id = unit_message_id(self.station, rec.job_id, rec.unit_id)
            if not self.journal.outbox_has(msg_id):
                added += self.journal.outbox_add(
                    msg_id, f"{self.base}/unit",
                    self._payload("unit", msg_id, rec.job_id, rec.to_dict()))
        return added

    # ---- the sender ----------------------------------------------------------------------
    def start(self) -> None:
        """Connect (in the background: a broker that is away is retried) and start sending."""
        self.client.connect_async(self.config.host, self.config.port, self.config.keepalive_s)
        self.client.loop_start()
        self._thread = threading.Thread(target=self._run, name="mqtt-sender", daemon=True)
        self._thread.start()

    def _store_states(self) -> None:
        while True:
            try:
                data = self._states.get_nowait()
            except queue.Empty:
                return
            msg_id = f"{self.station}/state/{uuid.uuid4().hex}"
            job = ""
            try:
                job = self.journal.job_id
            except Exception:  # no job yet
                job = ""
            self.journal.outbox_add(msg_id, f"{self.base}/state",
                                    self._payload("state", msg_id, job, data))

    def _settle_acks(self) -> None:
        done: list[int] = []
        while True:
            try:
                mid = self._acks.get_nowait()
            except queue.Empty:
                break
            entry = self._inflight.pop(mid, None)
            if entry is not None:
                done.append(entry[0])
        if done:
            self.journal.outbox_mark_sent(done)
            self.acknowledged += len(done)

    def _send_some(self) -> None:
        if self._fresh:  # a new connection: whatever was unacknowledged goes out again (a
            self._fresh = False  # clean session does not keep it; late PUBACKs of the old
            self._inflight.clear()  # packet ids are ignored)
        now = self._clock()
        for mid, (_seq, at) in list(self._inflight.items()):
            if now - max(at, self._connected_at) > _RESEND_S:
                del self._inflight[mid]  # paho lost it: publish it again (same id)
        room = _BATCH - len(self._inflight)
        if room <= 0:
            return
        busy = {seq for seq, _ in self._inflight.values()}
        for rec in self.journal.outbox_pending(limit=room + len(busy)):
            if rec.seq in busy:
                continue
            if not self._connected.is_set() or len(self._inflight) >= _BATCH:
                return
            info = self.client.publish(rec.topic, rec.payload, qos=self.config.qos)
            if info.rc not in (paho.MQTT_ERR_SUCCESS, paho.MQTT_ERR_NO_CONN):
                log.warning("mqtt: publish of %s failed: %s", rec.msg_id,
                            paho.error_string(info.rc))
                return
            self._inflight[info.mid] = (rec.seq, self._clock())
            self.published += 1

    def _run(self) -> None:
        while True:
            self._wake.wait(0.2)
            self._wake.clear()
            try:
                self._store_states()
                self._settle_acks()
                if self._stop.is_set():
                    return
                if self._connected.is_set():
                    self._send_some()
            except Exception:  # a closed journal at shutdown, a bug: logged, keep going
                log.exception("mqtt: sender step failed")
                if self._stop.is_set():
                    return

    def pending(self) -> int:
        """Messages in the outbox not yet acknowledged by the broker."""
        return self.journal.outbox_counts()["pending"]

    def close(self, flush_s: float = 3.0) -> None:
        """Send what the outbox holds for up to ``flush_s`` s (reconnecting meanwhile if the
        broker is away), then stop; what is left waits in the outbox for the next start."""
        deadline = self._clock() + flush_s
        while self._clock() < deadline:
            try:
                if self.pending() == 0 and self._states.empty():
                    break
            except Exception:  # closed journal
                break
            self._wake.set()
            time.sleep(0.02)
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(5.0)
        self.client.disconnect()
        self.client.loop_stop()
        # the callbacks tie the client to this object: untie them, so the client (and the
        # socket pair paho closes only when it is collected) goes with its last reference
        self.client.on_connect = None
        self.client.on_disconnect = None
        self.client.on_publish = None


def start_mqtt(config: MqttConfig, access: StationAccess, say: Callable[[str], None],
               station_id: str) -> Callable[[], None]:
    """Start the publisher on ``access`` (which must have the journal); returns its closer."""
    journal = access.journal
    if journal is None:
        raise MqttStartError("mqtt: the publisher needs the job journal (its outbox)")
    publisher = MqttPublisher(config, journal, station_id)
    journal.outbox_prune(OUTBOX_KEEP_S)
    added = publisher.add_missing_units()
    unsubscribe = access.subscribe(publisher.handle)
    publisher.start()
    counts = journal.outbox_counts()
    note = f", {added} unit(s) found unsent" if added else ""
    security = "TLS" if config.tls else "no TLS"
    if not config.tls and config.host not in ("127.0.0.1", "localhost", "::1"):
        say(f"warning: MQTT to {config.host} without TLS: unit records and any credentials "
            "cross the network in clear ([mqtt] tls = true)")
    say(f"MQTT to {config.host}:{config.port} ({security}), topics {publisher.base}/# "
        f"(QoS {config.qos}); outbox {counts['pending']} waiting{note}")

    def close() -> None:
        unsubscribe()
        publisher.close()

    return close
