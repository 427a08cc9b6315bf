"""What the steps act on: the station's parts as the cycle sees them, and the step deadline.

:class:`CycleContext` holds the motion, IO board, cameras, calibration, die model and settings.
Vision work that can run while the axes move is *deferred* (:meth:`CycleContext.defer`) and run
by :meth:`CycleContext.flush_pending` during the next move; a deferred job that fails never
raises in the middle of that move: its fault is kept (:attr:`CycleContext.deferred_faults`)
for the cycle to report once the move is over.

With :attr:`CycleContext.background` set (the cycle runner sets it) the flushed jobs run on a
worker thread while the step waits for its move, so the step takes the longer of the two
instead of their sum; :meth:`CycleContext.join_pending` (the runner calls it when each step
ends, with the step's remaining time) waits for them, so every result is in before the next
step reads it. Without it (steps run on their own, as in unit tests) they run inline.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from controller.cycle.model import (
    CycleError,
    CycleSettings,
    NozzleReference,
    StepTimeoutError,
    UnitState,
)
from controller.cycle.motion import Motion
from controller.die_vision import DieModel
from controller.vocabulary import FaultClass
from drivers.errors import CameraError, CommunicationTimeout

log = logging.getLogger(__name__)

class IoLike(Protocol):
    def set_vacuum(self, on: bool) -> None: ...

    def set_blow(self, on: bool) -> None: ...

    def vacuum_kpa(self) -> float: ...


class FrameLike(Protocol):
    image: np.ndarray


class CameraLike(Protocol):
    def grab(self, timeout: float = 2.0) -> Any: ...


class CalibrationLike(Protocol):
    def top_point(
        self, u: float, v: float, head_x: float, head_y: float
    ) -> tuple[float, float]: ...
    def top_angle(self, image_angle: float) -> float: ...
    def bottom_point(self, u: float, v: float) -> tuple[float, float]: ...
    def bottom_angle(self, image_angle: float) -> float: ...
    def head_for_camera_at(self, x: float, y: float) -> tuple[float, float]: ...
    def head_for_tip_at(self, x: float, y: float, theta: float) -> tuple[float, float]: ...
    def tip_position(self, head_x: float, head_y: float, theta: float) -> tuple[float, float]: ...


class CycleObserver(Protocol):
    """Hooks for the journal and the live display; ``step_started`` runs before the step acts;
    ``frame`` hears every usable frame :meth:`CycleContext.grab` returns (``camera`` "top" or
    "bottom"; keep it quick and do not modify ``image``); an observer without ``frame`` is
    not told of frames."""

    def step_started(self, unit: UnitState, step: str) -> None: ...

    def frame(self, camera: str, step: str, image: np.ndarray) -> None: ...

    def step_done(self, unit: UnitState, step: str, seconds: float) -> None: ...

    def unit_verified(self, unit: UnitState) -> None: ...


class NullObserver:
    def step_started(self, unit: UnitState, step: str) -> None:
        pass

    def frame(self, camera: str, step: str, image: np.ndarray) -> None:
        pass

    def step_done(self, unit: UnitState, step: str, seconds: float) -> None:
        pass

    def unit_verified(self, unit: UnitState) -> None:
        pass


class Deadline:
    """Remaining time of one step; ``remaining()`` raises StepTimeoutError once it is used up."""

    def __init__(self, clock: Callable[[], float], seconds: float, step: str) -> None:
        self._clock = clock
        self._end = clock() + seconds
        self._step = step
        self._seconds = seconds

    def left(self) -> float:
        """Seconds left (0 once used up; never raises)."""
        return max(0.0, self._end - self._clock())

    def remaining(self) -> float:
        left = self._end - self._clock()
        if left <= 0:
            raise StepTimeoutError(
                f"step {self._step} took longer than its {self._seconds:g} s timeout"
            )
        return left


@contextmanager
def vision_errors(step: str, what: str, source: dict[str, Any] | None = None) -> Iterator[None]:
    """Turn an exception of a vision function into a ``vision`` fault of ``step``."""
    try:
        yield
    except CycleError:
        raise
    except Exception as exc:
        raise CycleError(FaultClass.VISION, f"{what}: {type(exc).__name__}: {exc}", step,
                         source) from exc


@dataclass
class DeferredFault:
    """A deferred job of ``unit`` (its step ``error.step``) failed with ``error``."""

    unit: UnitState
    error: CycleError


@dataclass
class CycleContext:
    """Everything the steps act on."""

    motion: Motion
    io: IoLike
    top: CameraLike
    calibration: CalibrationLike
    die_model: DieModel
    settings: CycleSettings
    locate_cross: Callable[[np.ndarray], Any]
    clock: Callable[[], float]
    sleep: Callable[[float], None]
    bottom: CameraLike | None = None
    bottom_axis: tuple[float, float] | None = None  # machine xy of the up-looking camera
    nozzle_reference: NozzleReference | None = None
    measure_component: Callable[[np.ndarray, np.ndarray], Any] | None = None
    observer: CycleObserver = field(default_factory=lambda: NullObserver())
    pending: list[tuple[UnitState, str, Callable[[], None]]] = field(default_factory=list)
    deferred_faults: list[DeferredFault] = field(default_factory=list)
    #: faults the steps absorbed themselves (e.g. a lost frame grabbed again):
    #: (fault class, message, source); the job runner journals and clears them
    incidents: list[tuple[FaultClass, str, dict[str, Any]]] = field(default_factory=list)
    #: run flushed deferred work on a worker thread (module doc); False: inline
    background: bool = False
    _worker: threading.Thread | None = field(default=None, repr=False)

    def defer(self, unit: UnitState, step: str, job: Callable[[], None]) -> None:
        """Run ``job`` (vision work of ``unit``'s ``step``) during the next move."""
        self.pending.append((unit, step, job))

    def flush_pending(self) -> None:
        """Run deferred vision work (called while the axes move): inline, or started on a
        worker thread with :attr:`background`; failures are kept, not raised, in
        :attr:`deferred_faults`. Work still running from an earlier flush is waited for
        first."""
        self.join_pending(None)
        work, self.pending = self.pending, []
        if not work:
            return
        if not self.background:
            self._run_deferred(work)
            return
        self._worker = threading.Thread(target=self._run_deferred, args=(work,), daemon=True,
                                        name="cycle-deferred-vision")
        self._worker.start()

    def join_pending(self, timeout: float | None, step: str = "") -> None:
        """Wait up to ``timeout`` s (None: as long as it takes) for deferred work started by
        :meth:`flush_pending`; StepTimeoutError naming ``step`` if it is still running."""
        worker = self._worker
        if worker is None:
            return
        worker.join(timeout)
        if worker.is_alive():
            raise StepTimeoutError(f"step {step}: the deferred vision work started during its "
                                   f"move still runs after {timeout:g} s")
        self._worker = None

    def _run_deferred(self, work: list[tuple[UnitState, str, Callable[[], None]]]) -> None:
        for unit, step, job in work:
            try:
                with vision_errors(step, f"deferred {step} of {unit.die.die_id}",
                                   {"die": unit.die.die_id, "site": unit.site.site_id}):
                    job()
            except CycleError as err:
                log.warning("deferred %s of %s failed: %s", step, unit.die.die_id, err)
                self.deferred_faults.append(DeferredFault(unit, err))

    def head(self) -> tuple[float, float]:
        return self.motion.position("x"), self.motion.position("y")

    def grab(self, camera: CameraLike, deadline: Deadline, step: str, what: str) -> np.ndarray:
        """One usable frame, retrying lost or black frames ``camera_retries`` times."""
        last: Exception | None = None
        for _ in range(self.settings.camera_retries + 1):
            timeout = min(self.settings.grab_timeout, deadline.remaining())
            try:
                image = np.asarray(camera.grab(timeout=timeout).image)
            except (CameraError, CommunicationTimeout) as exc:
                last = exc
                self.incidents.append((FaultClass.CAMERA_FRAME,
                                       f"{what} camera: {exc}; grabbing again",
                                       {"camera": what, "step": step}))
                continue
            if image.size and float(image.max()) > 8.0:
                frame_hook = getattr(self.observer, "frame", None)  # optional for observers
                if frame_hook is not None:
                    frame_hook(what, step, image)
                return image
            last = ValueError("black frame")
            self.incidents.append((FaultClass.CAMERA_FRAME,
                                   f"{what} camera: black frame; grabbing again",
                                   {"camera": what, "step": step}))
        raise CycleError(
            FaultClass.CAMERA_FRAME, f"{what}: no usable frame after "
            f"{self.settings.camera_retries + 1} grabs ({last})", step, {"camera": what},
        ) from last

    def wait_vacuum(self, sealed: bool, deadline: Deadline) -> float:
        """Poll the vacuum sensor until it reads sealed (or not); returns the last kPa."""
        end = self.clock() + min(self.settings.vacuum_timeout, deadline.remaining())
        while True:
            kpa = float(self.io.vacuum_kpa())
            if (kpa >= self.settings.vacuum_sealed_kpa) == sealed or self.clock() >= end:
                return kpa
            self.sleep(self.settings.poll_s)
