"""Waiting for a warm machine before it is calibrated (``chipcell calibrate --warm-up``).

While a machine warms up, the up-looking camera moves against the reticle and the top camera
against the nozzle. A calibration taken then carries the camera's motion before its grid in
the nozzle offset (1.2-1.4 um on the ``realistic`` simulator in its first minutes), which no
calibration step can see. Waiting helps on a machine whose reticle moves with that camera. The
simulator keeps its reticle where the camera's axis was at power-up, so there a warm
calibration carries the camera's whole warm-up drift instead (11.4-11.6 um, README
*Calibration*). The wait reads the IO board's temperature (``TEMP_C``) every
``poll_s`` machine seconds and ends once it has changed by at most ``rate_k_per_min`` over the
last ``window_s`` machine seconds; after ``timeout_s`` machine seconds it raises
:class:`WarmUpTimeoutError` and the calibration does not start.

Times are machine seconds: with a simulator at time scale K, one wall second is K machine
seconds (``time_scale``), as everywhere else in the controller.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass


class WarmUpError(Exception):
    """The warm-up wait cannot run: a bad plan or no temperature reading."""


class WarmUpTimeoutError(WarmUpError):
    """The temperature still changed faster than allowed when the wait ran out."""


@dataclass(frozen=True)
class WarmUpPlan:
    """The warm-up wait: ``rate_k_per_min`` (K/min) the largest temperature change over the
    last ``window_s`` (machine s) that counts as warm; ``poll_s`` (machine s) between
    readings; ``timeout_s`` (machine s) the longest wait."""

    rate_k_per_min: float
    window_s: float = 300.0
    poll_s: float = 10.0
    timeout_s: float = 7200.0

    def check(self) -> None:
        """Raise :class:`WarmUpError` naming the first value out of range."""
        if not (math.isfinite(self.rate_k_per_min) and self.rate_k_per_min > 0):
            raise WarmUpError(f"warm-up rate must be > 0 K/min, got {self.rate_k_per_min}")
        for name in ("window_s", "poll_s", "timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise WarmUpError(f"warm-up {name} must be > 0 s, got {value}")
        if self.poll_s > self.window_s:
            raise WarmUpError(f"warm-up poll_s ({self.poll_s} s) must not exceed window_s "
                              f"({self.window_s} s)")


def wait_until_warm(
    read_temperature: Callable[[], float],
    plan: WarmUpPlan,
    log: Callable[[str], None],
    time_scale: float = 1.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> float:
    """Wait as the module doc says; returns the last window's rate (K/min).

    ``read_temperature``: deg C (the IO board's ``temperature_c``); its errors pass through.
    ``clock`` / ``sleep``: wall seconds; ``time_scale``: machine s per wall s.
    """
    plan.check()
    if not time_scale > 0:
        raise WarmUpError(f"time_scale must be > 0, got {time_scale}")
    start = clock()
    readings: deque[tuple[float, float]] = deque()
    while True:
        now = (clock() - start) * time_scale
        temperature = float(read_temperature())
        if not math.isfinite(temperature):
            raise WarmUpError(f"the temperature reading is not a number: {temperature}")
        readings.append((now, temperature))
        while len(readings) > 2 and readings[1][0] <= now - plan.window_s:
            readings.popleft()  # keep one reading at or before the window's start
        t0, temp0 = readings[0]
        rate = abs(temperature - temp0) / max(now - t0, 1e-9) * 60.0
        if now - t0 >= plan.window_s:
            log(f"warm-up: {temperature:.2f} C, {rate:.3f} K/min over the last "
                f"{now - t0:.0f} s (warm at <= {plan.rate_k_per_min:g})")
            if rate <= plan.rate_k_per_min:
                return rate
        if now >= plan.timeout_s:
            raise WarmUpTimeoutError(
                f"machine still warming after {now / 60.0:.1f} min: {temperature:.2f} C, "
                f"{rate:.3f} K/min over the last {now - t0:.0f} s (warm at <= "
                f"{plan.rate_k_per_min:g} K/min); wait longer (--warm-up-timeout-min) or "
                "calibrate anyway without --warm-up")
        sleep(plan.poll_s / time_scale)
