"""Wafer maps with the host over stream 12 (SEMI E5), on an equipment-side secsgem handler.

:meth:`HostMapLink.request` downloads a wafer's map: S12F3 (setup request) -> S12F4, then
S12F15 (type 2 data request) -> S12F16, converted by :func:`.secs_maps.die_map_from_s12`; a
map it cannot use is reported to the host with S12F19 (MAPER, DATLC) and raised as
:class:`.secs_maps.S12DataError`. :meth:`HostMapLink.upload` sends a result map: S12F1 ->
S12F2 (SDACK), S12F5 -> S12F6 (GRNT1), S12F9 -> S12F10 (MDACK).

Each call has one deadline (``timeout_s`` for the whole exchange) and raises
:class:`MapTransferError` when the host refuses (an ack other than 0, an S12F0 abort, its
S12F19 map error report, an S9Fx about one of our messages) or :class:`MapTransferTimeoutError`
when a reply does not come in time. One transfer runs at a time. Call it from a thread of
your own, never from a secsgem callback (replies are dispatched by that thread).
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Iterator, Mapping
from typing import Any

import secsgem.secs.functions as s12
from secsgem.gem.communication_state_machine import CommunicationState

from controller.job.maps.model import BinClass, DieMap, MapError
from controller.line.secs_maps import (
    IDTYP_WAFER,
    MAPFT_ARRAY,
    S12DataError,
    check_mid,
    die_map_from_s12,
    map_data_send,
    setup_request,
    setup_send,
)

__all__ = ["HostMapLink", "MapTransferError", "MapTransferTimeoutError"]

log = logging.getLogger(__name__)

GRNT1 = {1: "busy, try again", 2: "no space", 3: "map too large", 4: "duplicate ID",
         5: "material ID not found", 6: "unknown map format"}
MDACK = {1: "format error", 2: "no ID match", 3: "abort/discard map"}
MAPER = {0: "ID not found", 1: "invalid data", 2: "format error"}
S9 = {1: "unrecognized device ID", 3: "unrecognized stream", 5: "unrecognized function",
      7: "illegal data", 9: "transaction timer timeout", 11: "data too long"}
#: S12 primaries the link sends, and the expected reply function of each
_REPLY = {1: 2, 3: 4, 5: 6, 9: 10, 15: 16}


class MapTransferError(MapError):
    """A stream 12 transfer the host refused or broke off: ``step`` is the message sent
    (``"S12F5"``), ``code`` the host's refusal code (SDACK, GRNT1, MDACK, MAPER, the S9
    function) or ``None``."""

    def __init__(self, mid: str, step: str, reason: str, code: int | None = None) -> None:
        self.mid, self.step, self.code = mid, step, code
        super().__init__(f"{step} (MID {mid!r}): {reason}")


class MapTransferTimeoutError(MapTransferError, TimeoutError):
    """No reply to ``step`` before the call's deadline."""


def _plain(value: Any) -> Any:
    value = value.get() if hasattr(value, "get") else value
    return value[0] if isinstance(value, list) and len(value) == 1 else value


class HostMapLink:
    """Stream 12 map transfers on ``handler`` (a ``secsgem.gem.GemEquipmentHandler``); maps
    from the host are classed by ``bin_table`` (codes upper-cased -> good / bad / skip), or
    by the table given to :meth:`request` (``None`` here: every request names one).
    Takes the handler's S12F19 and S9F1-S9F11 callbacks; :meth:`close` gives them back."""

    _CALLBACKS = ((12, 19), (9, 1), (9, 3), (9, 5), (9, 7), (9, 9), (9, 11))

    def __init__(self, handler: Any, bin_table: Mapping[str, BinClass] | None) -> None:
        bins = None if bin_table is None else _table(bin_table)
        for stream, function in self._CALLBACKS:
            if f"s{stream:02d}f{function:02d}" in handler.callbacks:
                raise ValueError(f"S{stream}F{function} already has a callback on {handler!r}")
        self._handler = handler
        self._bins = bins
        self._busy = threading.Lock()
        self._lock = threading.Lock()
        self._pending: dict[int, tuple[str, str, queue.Queue[Any]]] = {}  # system -> step
        handler.register_stream_function(12, 19, self._on_s12f19)
        for _stream, function in self._CALLBACKS[1:]:
            handler.register_stream_function(9, function, self._on_s9)

    def close(self) -> None:
        """Give the handler's callbacks back (idempotent)."""
        for stream, function in self._CALLBACKS:
            self._handler.unregister_stream_function(stream, function)

    def abort(self, reason: str) -> bool:
        """End the running transfer's wait now with :class:`MapTransferError` (``reason``,
        code None), e.g. when the equipment closes; whether one was waiting."""
        with self._lock:
            waiting = list(self._pending.values())
        for mid, step, replies in waiting:
            replies.put_nowait(MapTransferError(mid, step, reason))
        return bool(waiting)

    # ---- transfers -----------------------------------------------------------------------
    def request(self, mid: str, timeout_s: float,
                bin_table: Mapping[str, BinClass] | None = None) -> DieMap:
        """The host's map of wafer ``mid`` (S12F3/F4, S12F15/F16) within ``timeout_s`` s,
        classed by ``bin_table`` (default: the link's)."""
        check_mid(mid)
        bins = self._bins if bin_table is None else _table(bin_table)
        if bins is None:
            raise MapError("bin_table: this link has none: give request() one")
        deadline = self._deadline(timeout_s)
        with self._transfer(mid, "S12F3", deadline):
            setup = self._ask(mid, 3, setup_request(mid, bins), deadline)
            data = self._ask(mid, 15, {"MID": mid, "IDTYP": IDTYP_WAFER}, deadline)
            try:
                return die_map_from_s12(mid, setup, data, bins, praxi=0)
            except S12DataError as exc:
                self._report(exc)
                raise

    def upload(self, mid: str, die_map: DieMap, timeout_s: float) -> None:
        """Send ``die_map`` as wafer ``mid``'s map (S12F1/F2, S12F5/F6, S12F9/F10) within
        ``timeout_s`` s; returns once the host acknowledged the data (MDACK 0)."""
        check_mid(mid)
        setup, data = setup_send(die_map, mid), map_data_send(die_map, mid)
        mlcl = len(s12.SecsS12F09(data).encode())
        deadline = self._deadline(timeout_s)
        with self._transfer(mid, "S12F1", deadline):
            sdack = _plain(self._ask(mid, 1, setup, deadline))
            if sdack != 0:
                raise MapTransferError(mid, "S12F1", f"the host refused the map setup: SDACK "
                                       f"{sdack}", sdack)
            inquiry = {"MID": mid, "IDTYP": IDTYP_WAFER, "MAPFT": MAPFT_ARRAY, "MLCL": mlcl}
            grnt1 = _plain(self._ask(mid, 5, inquiry, deadline))
            if grnt1 != 0:
                raise MapTransferError(mid, "S12F5", f"the host refused the map transfer: GRNT1 "
                                       f"{grnt1} ({GRNT1.get(grnt1, 'reserved')})", grnt1)
            mdack = _plain(self._ask(mid, 9, data, deadline))
            if mdack != 0:
                raise MapTransferError(mid, "S12F9", f"the host refused the map data: MDACK "
                                       f"{mdack} ({MDACK.get(mdack, 'reserved')})", mdack)

    # ---- one exchange --------------------------------------------------------------------
    @staticmethod
    def _deadline(timeout_s: float) -> float:
        if isinstance(timeout_s, bool) or not isinstance(timeout_s, int | float) or not (
                0 < timeout_s <= 3600):
            raise ValueError(f"timeout_s: must be a number of seconds in (0, 3600], got "
                             f"{timeout_s!r}")
        return time.monotonic() + float(timeout_s)

    @contextlib.contextmanager
    def _transfer(self, mid: str, step: str, deadline: float) -> Iterator[None]:
        """One transfer at a time: wait for a running one until ``deadline``."""
        if not self._busy.acquire(timeout=max(0.0, deadline - time.monotonic())):
            raise MapTransferTimeoutError(mid, step, "another map transfer is still running")
        try:
            yield
        finally:
            self._busy.release()

    def _ask(self, mid: str, function: int, items: Mapping[str, Any], deadline: float) -> Any:
        """Send S12F<function> and wait for its reply until ``deadline``; the reply's data.

        secsgem's ``send_and_waitfor_response`` waits T3, not a deadline of the caller: this
        does the same through the protocol's reply queue for our system bytes (secsgem 0.3.0
        has no public per-call timeout), which also lets an S12F19 or S9Fx end the wait."""
        step = f"S12F{function}"
        handler = self._handler
        state = handler.communication_state.current
        if state != CommunicationState.COMMUNICATING:
            raise MapTransferError(mid, step, f"not sent: the host is not communicating "
                                   f"({getattr(state, 'name', state)})")
        outgoing = handler.stream_function(12, function)(dict(items))
        protocol = handler.protocol
        system = protocol.get_next_system_counter()
        replies: queue.Queue[Any] = protocol._get_queue_for_system(system)
        with self._lock:
            self._pending[system] = (mid, step, replies)
        try:
            if not protocol.send_message(protocol._create_message_for_function(outgoing, system)):
                raise MapTransferError(mid, step, "sending failed (the connection is closing)")
            try:
                reply = replies.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise MapTransferTimeoutError(mid, step, "no reply before the deadline") from None
        finally:
            with self._lock:
                self._pending.pop(system, None)
            protocol._remove_queue(system)
        if isinstance(reply, MapTransferError):
            raise reply
        header = reply.header
        if header.stream == 9:  # secsgem answers an unknown message with S9Fx in reply
            _system, reason = _s9_reason(handler, reply)
            raise MapTransferError(mid, step, reason, int(header.function))
        if header.stream == 12 and header.function == 0:
            raise MapTransferError(mid, step, "the host aborted the transaction (S12F0)")
        if (header.stream, header.function) != (12, _REPLY[function]):
            raise MapTransferError(mid, step, f"unexpected reply S{header.stream}F"
                                   f"{header.function}")
        return handler.settings.streams_functions.decode(reply).get()

    def _report(self, exc: S12DataError) -> None:
        """Tell the host its map is unusable (S12F19, no reply)."""
        state = self._handler.communication_state.current
        if state == CommunicationState.COMMUNICATING:
            self._handler.send_stream_function(self._handler.stream_function(12, 19)(
                {"MAPER": exc.maper, "DATLC": exc.datlc}))

    # ---- the host's error reports --------------------------------------------------------
    def _fail_pending(self, system: int | None, reason: str, code: int) -> bool:
        with self._lock:
            waiting = [(s, v) for s, v in self._pending.items() if system in (None, s)]
        for _system, (mid, step, replies) in waiting:
            replies.put_nowait(MapTransferError(mid, step, reason, code))
        return bool(waiting)

    def _on_s12f19(self, handler: Any, message: Any) -> None:
        items = handler.settings.streams_functions.decode(message).get()
        maper, datlc = _plain(items.get("MAPER")), _plain(items.get("DATLC"))
        reason = (f"the host reported a map error (S12F19): MAPER {maper} "
                  f"({MAPER.get(maper, 'reserved')}), DATLC {datlc}")
        if not self._fail_pending(None, reason, int(maper) if isinstance(maper, int) else -1):
            log.warning("secs: %s, with no map transfer running", reason)

    def _on_s9(self, handler: Any, message: Any) -> None:
        system, reason = _s9_reason(handler, message)
        if system is None or not self._fail_pending(system, reason,
                                                    int(message.header.function)):
            log.warning("secs: %s (not a map transfer of this link)", reason)


def _table(bin_table: Any) -> dict[str, BinClass]:
    """``bin_table`` with its codes upper-cased; MapError unless a non-empty code -> BinClass
    mapping."""
    if not isinstance(bin_table, Mapping) or not bin_table or not all(
            isinstance(k, str) and isinstance(v, BinClass) for k, v in bin_table.items()):
        raise MapError(f"bin_table: must be a non-empty mapping of bin code -> BinClass, "
                       f"got {bin_table!r}")
    return {k.upper(): v for k, v in bin_table.items()}


def _s9_reason(handler: Any, message: Any) -> tuple[int | None, str]:
    """(system bytes of the message an S9Fx is about, the reason) from its MHEAD."""
    function = int(message.header.function)
    head = _plain(handler.settings.streams_functions.decode(message))
    if not isinstance(head, bytes | bytearray) or len(head) != 10:
        return None, f"the host sent S9F{function} ({S9.get(function, 'error')})"
    stream, sent = head[2] & 0x7F, head[3]
    return (int.from_bytes(head[6:10], "big"),
            f"the host answered S9F{function} ({S9.get(function, 'error')}) to S{stream}F{sent}")
