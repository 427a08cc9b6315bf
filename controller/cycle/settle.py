"""Camera confirmation of settling: grab until two frames agree (as OpenPnP's settle methods).

The drives' in-position signal (waited for by :class:`controller.cycle.motion.Motion`) says the
motor is inside its window; the camera on a braced frame may still ring a little longer. With
``[compensation] settle_confirm`` on, the locate steps take frames until two in a row differ by
at most ``level`` (mean absolute grey difference, 0..255) and use the last; after
``max_grabs`` frames the last one is used and the step's incident list says so. Every frame is
exposed after its request (the camera drivers flush older frames), so two agreeing frames were
both taken after the move ended. The number of frames taken is kept in :attr:`last_grabs`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.cycle.context import CameraLike, CycleContext, Deadline
from controller.vocabulary import FaultClass


def frame_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute grey difference of two frames of the same shape (0..255)."""
    if a.shape != b.shape:
        raise ValueError(f"frames differ in shape: {a.shape} and {b.shape}")
    return float(np.mean(np.abs(a.astype(np.float32) - b.astype(np.float32))))


@dataclass
class SettleConfirm:
    """Grab until two consecutive frames agree within ``level``; at most ``max_grabs``."""

    level: float = 3.0
    max_grabs: int = 5
    last_grabs: int = 0

    def __post_init__(self) -> None:
        if not self.level > 0:
            raise ValueError(f"settle confirmation level must be > 0, got {self.level}")
        if self.max_grabs < 2:
            raise ValueError(f"settle confirmation needs >= 2 grabs, got {self.max_grabs}")

    def grab(self, cx: CycleContext, camera: CameraLike, deadline: Deadline, step: str,
             what: str) -> np.ndarray:
        """The first frame that agrees with the one before it (or the last of ``max_grabs``)."""
        previous = cx.grab(camera, deadline, step, what)
        for n in range(2, self.max_grabs + 1):
            image = cx.grab(camera, deadline, step, what)
            if frame_difference(previous, image) <= self.level:
                self.last_grabs = n
                return image
            previous = image
        self.last_grabs = self.max_grabs
        cx.incidents.append((FaultClass.CAMERA_FRAME,
                             f"{what} camera: no two of {self.max_grabs} frames agreed within "
                             f"{self.level:g} grey levels (still settling); the last is used",
                             {"camera": what, "step": step}))
        return image


def grab_settled(cx: CycleContext, confirm: SettleConfirm | None, camera: CameraLike,
                 deadline: Deadline, step: str, what: str) -> np.ndarray:
    """One frame for ``step``: confirmed by :class:`SettleConfirm` when given, else one grab."""
    if confirm is None:
        return cx.grab(camera, deadline, step, what)
    return confirm.grab(cx, camera, deadline, step, what)
