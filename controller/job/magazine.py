"""Wafer changes through the IO board's magazine: load the next wafer and wait until it is in.

A job's recipe may hold a magazine of wafers (``[wafer] magazine``, :class:`Job.wafers`). When
the wafer on the chuck has no die left to pick and the job wants more, the runner calls
:func:`exchange`: the IO board's ``WAFER`` output asks for the slot (the machine unloads the
wafer on the chuck first), and ``WAFER_DONE`` says when the exchange is over. Every wait has a
timeout (``[cycle] wafer_exchange_timeout_s``, machine seconds); a refusal of the IO board
(an interlock, a slot the magazine lacks) or a timeout raises :class:`WaferExchangeError`,
which the runner turns into a ``wafer_map`` hold naming the slot.

On a resume (:func:`chuck_wafer`) the wafer on the chuck is read back from the IO board, after
any exchange still running has finished, so ``chipcell run --resume`` goes on with the wafer
that is really there.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from drivers.errors import DriverError


class MagazineIo(Protocol):
    def load_wafer(self, slot: int) -> None: ...

    def wafer_slot(self) -> int: ...

    def wafer_done(self) -> bool: ...


class WaferExchangeError(RuntimeError):
    """A wafer exchange was refused by the IO board, or did not finish in its timeout."""


def wait_done(io: MagazineIo, timeout_s: float, clock: Callable[[], float],
              sleep: Callable[[float], None], poll_s: float = 0.05) -> None:
    """Poll ``WAFER_DONE`` until it is set; WaferExchangeError after ``timeout_s`` wall s."""
    end = clock() + timeout_s
    while True:
        try:
            if io.wafer_done():
                return
        except DriverError as exc:
            raise WaferExchangeError(f"wafer exchange: IO board unreadable: {exc}") from exc
        if clock() >= end:
            raise WaferExchangeError(
                f"wafer exchange not finished after {timeout_s:g} s (WAFER_DONE still off)")
        sleep(poll_s)


def exchange(io: MagazineIo, slot: int, timeout_s: float, clock: Callable[[], float],
             sleep: Callable[[float], None], poll_s: float = 0.05) -> float:
    """Load the wafer of magazine ``slot`` and wait until it is on the chuck; returns the wall
    seconds the exchange took. WaferExchangeError on a refusal or a timeout."""
    t0 = clock()
    wait_done(io, timeout_s, clock, sleep, poll_s)  # an exchange still running ends first
    try:
        io.load_wafer(slot)
    except (DriverError, ValueError) as exc:
        raise WaferExchangeError(f"wafer exchange to slot {slot} refused: {exc}") from exc
    wait_done(io, max(0.0, timeout_s - (clock() - t0)), clock, sleep, poll_s)
    try:
        loaded = io.wafer_slot()
    except DriverError as exc:
        raise WaferExchangeError(f"wafer exchange: IO board unreadable: {exc}") from exc
    if loaded != slot:
        raise WaferExchangeError(f"wafer exchange to slot {slot}: the IO board reports slot "
                                 f"{loaded} on the chuck")
    return clock() - t0


def chuck_wafer(io: MagazineIo, timeout_s: float, clock: Callable[[], float],
                sleep: Callable[[float], None], poll_s: float = 0.05) -> int:
    """The magazine slot whose wafer is on the chuck (0: none), once no exchange is running."""
    wait_done(io, timeout_s, clock, sleep, poll_s)
    try:
        return io.wafer_slot()
    except DriverError as exc:
        raise WaferExchangeError(f"wafer exchange: IO board unreadable: {exc}") from exc
