"""Live one-line progress display: state, units done of total, UPH, last fault.

On a TTY the line is rewritten in place (``\\r``, padded over the old one), at most every
``min_interval_s``; otherwise a plain line is written whenever the state, the done count or the
last fault changes (UPH alone does not print a new plain line). Time from an injected clock.

    Execute | 12/24 units | 350 UPH | placed 11, skipped 1, failed 0 | last fault: no_vacuum
    W1-R02C03 (retry 1/2)            (one line; wrapped here)
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TextIO

if TYPE_CHECKING:
    from controller.journal import Journal
    from controller.station.states import StateMachine

log = logging.getLogger(__name__)

__all__ = ["Progress", "ProgressSnapshot", "format_line", "snapshot_from_status"]


@dataclass(frozen=True)
class ProgressSnapshot:
    """What the line shows. ``done``: units with a final result; ``total``: planned units."""

    state: str
    done: int
    total: int
    uph: float = 0.0
    placed: int | None = None
    skipped: int | None = None
    failed: int | None = None
    last_fault: str = ""
    unit: str = ""


def format_line(snap: ProgressSnapshot, width: int = 0) -> str:
    """The progress line for ``snap``; cut to ``width`` characters if ``width`` > 0."""
    parts = [snap.state, f"{snap.done}/{snap.total} units", f"{snap.uph:.0f} UPH"]
    if snap.placed is not None:
        parts.append(
            f"placed {snap.placed}, skipped {snap.skipped or 0}, failed {snap.failed or 0}"
        )
    if snap.unit:
        parts.append(f"at {snap.unit}")
    if snap.last_fault:
        parts.append(f"last fault: {snap.last_fault}")
    line = " | ".join(parts)
    if width > 0 and len(line) > width:
        line = line[: max(width - 1, 0)] + "…"
    return line


def _fault_text(fault: Mapping[str, Any]) -> str:
    source = " ".join(str(fault[k]) for k in ("axis", "die_id", "site_id") if fault.get(k))
    text = str(fault.get("fault_class", "fault"))
    if source:
        text += f" {source}"
    if fault.get("action"):
        text += f" ({fault['action']})"
    return text


def snapshot_from_status(status: Mapping[str, Any]) -> ProgressSnapshot:
    """A snapshot from a control API ``/status`` document (see :mod:`controller.api`)."""
    counters = status.get("counters") or {}
    faults = status.get("last_faults") or []
    unit = status.get("current_unit") or {}
    total = int(counters.get("planned", 0) or 0)
    return ProgressSnapshot(
        state=str(status.get("state", "?")),
        done=int(counters.get("finished", 0) or 0),
        total=total,
        uph=float(status.get("uph") or 0.0),
        placed=counters.get("placed"),
        skipped=counters.get("skipped_total"),
        failed=counters.get("failed_total"),
        last_fault=_fault_text(faults[-1]) if faults else "",
        unit=str(unit.get("die_id", "")) if unit else "",
    )


class Progress:
    """Writes progress lines to ``stream`` (default stderr).

    ``tty`` defaults to ``stream.isatty()``. ``width`` cuts TTY lines (0: no cut).
    """

    def __init__(
        self,
        stream: TextIO | None = None,
        *,
        tty: bool | None = None,
        min_interval_s: float = 0.2,
        width: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._stream = stream if stream is not None else sys.stderr
        if tty is None:
            isatty = getattr(self._stream, "isatty", None)
            tty = bool(isatty()) if callable(isatty) else False
        self._tty = tty
        self._min_interval = float(min_interval_s)
        self._width = width
        self._clock = clock
        self._last_time: float | None = None
        self._last_line = ""
        self._last_key: tuple[Any, ...] | None = None
        self._pending: ProgressSnapshot | None = None
        self._open = False

    @property
    def tty(self) -> bool:
        """Whether lines are rewritten in place."""
        return self._tty

    def update(self, snap: ProgressSnapshot, force: bool = False) -> bool:
        """Show ``snap`` (rate-limited on a TTY); return whether something was written."""
        if self._tty:
            now = self._clock()
            recent = self._last_time is not None and now - self._last_time < self._min_interval
            if recent and not force and snap.state == self._state_shown():
                self._pending = snap
                return False
            line = format_line(snap, self._width)
            pad = " " * max(len(self._last_line) - len(line), 0)
            self._stream.write("\r" + line + pad)
            self._stream.flush()
            self._last_line, self._last_time, self._pending, self._open = line, now, None, True
            return True
        key = (snap.state, snap.done, snap.total, snap.last_fault)
        if key == self._last_key and not force:
            return False
        self._last_key = key
        self._stream.write(format_line(snap) + "\n")
        self._stream.flush()
        return True

    def _state_shown(self) -> str:
        return self._last_line.split(" | ", 1)[0] if self._last_line else ""

    def message(self, text: str) -> None:
        """Write a whole line of text (e.g. a fault), keeping the progress line below it."""
        if self._tty and self._open:
            self._stream.write("\r" + " " * len(self._last_line) + "\r")
        self._stream.write(text + "\n")
        if self._tty and self._open:
            self._stream.write(self._last_line)
        self._stream.flush()

    def close(self) -> None:
        """Flush a rate-limited update and end the TTY line (idempotent)."""
        if self._pending is not None:
            self.update(self._pending, force=True)
        if self._tty and self._open:
            self._stream.write("\n")
            self._stream.flush()
            self._open = False


def start_progress_thread(sm: StateMachine, journal: Journal) -> Callable[[], None]:
    """A thread refreshing the progress line from the journal; returns its closer."""
    display = Progress()
    stop = threading.Event()

    def run() -> None:
        while not stop.wait(0.25):
            try:
                c = journal.counters()
                faults = journal.faults(limit=1)
                unit = journal.current_unit()
                # done / total: good dies placed of the job's die count (skipped dies are
                # counted in "skipped", they do not count towards the job)
                display.update(ProgressSnapshot(
                    state=sm.state.value, done=c.placed, total=c.planned, uph=journal.uph(),
                    placed=c.placed, skipped=c.skipped_total, failed=c.failed_total,
                    last_fault=(f"{faults[-1].fault_class} {faults[-1].die_id or ''}"
                                if faults else ""),
                    unit=unit.die_id if unit else ""))
            except Exception as exc:  # the display must never stop the job
                log.debug("progress: %s", exc)

    thread = threading.Thread(target=run, name="chipcell-progress", daemon=True)
    thread.start()

    def close() -> None:
        stop.set()
        thread.join(2.0)
        display.close()

    return close
