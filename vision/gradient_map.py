"""One 5-tap gradient map of an image region, shared by every die of a frame.

The level-0 score (:mod:`vision.match_score`) needs, per die, the 5-tap gradient, its
magnitude and Canny edges in a window around the posed model. When the windows of several
dies overlap, the gradient, the magnitude and the int16 gradients ``cv2.Canny`` takes are
computed once for a region covering them all, and each die only runs its own Canny (its
thresholds are its own) on a view of the shared int16 gradients; windows that do not
overlap (the cells of a wafer grid barely do) get one map each, which costs no more.

The map of a region is computed on the region widened by 2 px (the 5-tap reach, clipped to
the image), so its values are the full image's gradient there, image borders reflected as
:func:`vision.edges.gradient` does.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from vision import edges

#: ``cv2.Canny`` takes int16 gradients: grey levels/px are scaled by this before rounding
#: (the factor :func:`vision.edges.canny` uses)
CANNY_SCALE = 16.0
#: boxes share one map when the box covering them is at most this many times their summed
#: area (1: only when sharing computes fewer pixels)
SHARED_RATIO = 1.0


@dataclass(frozen=True)
class GradientMap:
    """5-tap gradient of the image box ``x0, y0`` (top left, image px) to ``x0 + w``,
    ``y0 + h``: ``gx``, ``gy``, ``mag`` float32 (h, w) grey levels/px; ``dx``, ``dy`` int16
    (h, w), the gradient times ``CANNY_SCALE``. Built by :meth:`of` for a box, the arrays
    span that box widened by 2 px where the image allows; inside the box the values are the
    full image's gradient."""

    x0: int
    y0: int
    gx: np.ndarray
    gy: np.ndarray
    mag: np.ndarray
    dx: np.ndarray
    dy: np.ndarray

    @classmethod
    def of(cls, image: np.ndarray, box: tuple[int, int, int, int]) -> GradientMap:
        """Map of ``image`` (2-D; uint8 or float32) over ``box`` (x0, y0, x1, y1; exclusive
        ends, inside the image, non-empty)."""
        h, w = image.shape
        x0, y0, x1, y1 = (int(v) for v in box)
        if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
            raise ValueError(f"box {box} is not a non-empty box inside the {w}x{h} image")
        ex0, ey0 = max(x0 - 2, 0), max(y0 - 2, 0)
        ex1, ey1 = min(x1 + 2, w), min(y1 + 2, h)
        gx, gy = edges.gradient(np.ascontiguousarray(image[ey0:ey1, ex0:ex1]))
        return cls(x0=ex0, y0=ey0, gx=gx, gy=gy, mag=edges.magnitude(gx, gy),
                   dx=cv2.multiply(gx, CANNY_SCALE, dtype=cv2.CV_16S),
                   dy=cv2.multiply(gy, CANNY_SCALE, dtype=cv2.CV_16S))

    @property
    def shape(self) -> tuple[int, int]:
        """(h, w) of the map."""
        h, w = self.gx.shape
        return h, w

    def covers(self, box: tuple[int, int, int, int]) -> bool:
        """Whether image box (x0, y0, x1, y1) lies inside the map."""
        h, w = self.shape
        return (self.x0 <= box[0] and self.y0 <= box[1]
                and box[2] <= self.x0 + w and box[3] <= self.y0 + h)

    def window(self, box: tuple[int, int, int, int]) -> tuple[slice, slice]:
        """Row and column slices of image box (x0, y0, x1, y1) in the map's arrays."""
        if not self.covers(box):
            raise ValueError(f"box {box} is not inside the map at ({self.x0}, {self.y0}) "
                             f"of {self.shape[1]}x{self.shape[0]}")
        return (slice(box[1] - self.y0, box[3] - self.y0),
                slice(box[0] - self.x0, box[2] - self.x0))

    def canny(self, box: tuple[int, int, int, int], low: float, high: float) -> np.ndarray:
        """Canny edges (uint8, 255 on edges) of image box (x0, y0, x1, y1) from the shared
        gradients, hysteresis ``low`` / ``high`` grey levels/px on the L2 magnitude (as
        :func:`vision.edges.canny`)."""
        rows, cols = self.window(box)
        lo = max(float(low), 1e-3) * CANNY_SCALE
        hi = max(float(high), float(low), 1e-3) * CANNY_SCALE
        out: np.ndarray = cv2.Canny(self.dx[rows, cols], self.dy[rows, cols], lo, hi,
                                    L2gradient=True)
        return out


def shared_maps(
    image: np.ndarray, boxes: np.ndarray
) -> Iterator[tuple[GradientMap, np.ndarray]]:
    """Gradient maps covering ``boxes`` (D, 4) x0, y0, x1, y1 (clipped to the image,
    non-empty): one map for all when their covering box is at most ``SHARED_RATIO`` times
    their summed area, else one per box; each with the row indices of the boxes it covers.

    A generator: each map is built when the caller asks for it, so a caller that is done
    with one map before taking the next holds one at a time (the maps of a wafer grid's
    eight windows together are ~9 MB, built at once they would leave the cache and the
    allocator's reused memory)."""
    rows = np.arange(len(boxes))
    if len(boxes) == 0:
        return
    b = np.asarray(boxes, dtype=np.int64)
    area = float(np.prod(b[:, 2:] - b[:, :2], axis=1).sum())
    union = (int(b[:, 0].min()), int(b[:, 1].min()), int(b[:, 2].max()), int(b[:, 3].max()))
    if (union[2] - union[0]) * (union[3] - union[1]) <= SHARED_RATIO * area:
        yield GradientMap.of(image, union), rows
        return
    for k, (x0, y0, x1, y1) in enumerate(b):
        yield GradientMap.of(image, (int(x0), int(y0), int(x1), int(y1))), rows[k:k + 1]
