"""The work of the acting states other than Execute (PackML Resetting, Stopping, Aborting, ...).

- Resetting: reset a drive's communication-watchdog alarm (heartbeat lost, communication
  timeout: the alarm a controller that died or stalled leaves behind; any other drive alarm
  stays for the operator's Clear), enable every drive, home (Z first; axes already homed are
  only enabled; homing is cancelled at once by a Stop or Abort), Z to travel height, ring
  lights to ``[cycle] light_top`` / ``light_bottom``, blow off.
- Stopping: the stop listener already quick-stopped every drive; Z goes up to travel height
  (straight up, when it is homed and not in alarm) so the machine stops in a known state.
- Aborting: the stop listener quick-stopped every drive; nothing else moves (the vacuum stays as
  it is: a carried die is not dropped).
- Clearing: drive alarms reset (the cause must be gone).
- Completing: deferred vision work finished, the job closed in the journal.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from controller.config import CycleConfig
from controller.cycle.faults import WATCHDOG_ALARM_CODES
from controller.cycle.motion import Motion
from drivers.errors import DriverError

log = logging.getLogger(__name__)


class ActingRoutines:
    """The acting-state routines of a connected ``station`` (Z travel height ``z_travel`` mm,
    ring lights from ``cycle``). ``finish_cycle()`` runs a job's deferred work and
    ``finish_job()`` closes it in the journal (both nothing when no job is loaded: Stopping,
    Aborting and Clearing need no job)."""

    def __init__(self, station: Any, motion: Motion, cycle: CycleConfig, z_travel: float,
                 say: Callable[[str], None], finish_cycle: Callable[[], None] = lambda: None,
                 finish_job: Callable[[], None] = lambda: None) -> None:
        self.station = station
        self.motion = motion
        self.cycle = cycle
        self.z_travel = z_travel
        self.say = say
        self._finish_cycle = finish_cycle
        self._finish_job = finish_job

    def reset(self) -> None:
        axes, cancel = self.station.axes, self.motion.cancel
        for name in ("z", "theta", "x", "y"):
            status = axes[name].status
            if status.alarm_code in WATCHDOG_ALARM_CODES:
                self.say(f"{name}: {status.alarm_text or hex(status.alarm_code)} left by an "
                         "earlier session: alarm reset")
                axes[name].reset_alarm()
            axes[name].enable()
        if not axes["z"].status.homed:
            axes["z"].home(cancel=cancel)
        else:
            self.motion.move({"z": self.z_travel}, "reset", 10.0)
        for name in ("theta", "x", "y"):
            if not axes[name].status.homed:
                axes[name].home(cancel=cancel)
        io, cyc = self.station.io, self.cycle
        io.set_light("top", cyc.light_top)
        io.set_light("bottom", cyc.light_bottom)
        io.set_blow(False)

    def complete(self) -> None:
        self._finish_cycle()
        self._finish_job()

    def stop(self) -> None:
        for line in self._each_axis("stop"):
            self.say(line)
        z = self.station.axes["z"]
        try:
            status = z.status
            if status.homed and not status.alarm_code and \
                    status.position < self.z_travel - 0.05:
                z.move_to(self.z_travel)
                z.wait_in_position(10.0)
        except DriverError as exc:
            self.say(f"stopping: Z not raised ({type(exc).__name__}: {exc})")

    def abort(self) -> None:
        for line in self._each_axis("quick_stop"):
            self.say(line)

    def clear(self) -> None:
        for line in self._each_axis("reset_alarm"):
            self.say(line)

    def _each_axis(self, what: str) -> list[str]:
        """Call ``what`` on every axis, each one whatever the others do; the failures."""
        failed = []
        for axis in self.station.axes.values():
            try:
                getattr(axis, what)()
            except DriverError as exc:
                failed.append(f"{what} {axis.name}: {type(exc).__name__}: {exc}")
        return failed
