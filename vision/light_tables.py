"""LI-GHT tables: pair points, the beta-indexed R-table and the phi-indexed A-table.

Readings of the paper (§II.B) chosen here, where it is vague or has typos:

* A2, the pair point: among the edge pixels on the digital circle of radius lambda around
  P_i (integer offsets with | |d| - lambda | <= 0.5), P_j is the one reached first when
  turning anticlockwise **on screen** from the gradient direction of P_i. On a y-down image
  that is a decreasing ``atan2`` angle. (Either sense is rotation invariant; we fix one.)
* Eq. (2) uses ``arccos``, which folds beta into [0, 180] and maps mirror-image pairs to the
  same bin. We use the **signed** angle ``beta = arg(G_j / G_i)`` in (-180, 180], equally
  rotation invariant and twice as selective.
* Eq. (3) likewise gives an unsigned phi, but eq. (5) rotates G_i by phi, which needs the sign
  (otherwise every vote has a mirror twin). We use ``phi = arg((P_r - P_i) / G_i)``. The
  vote of eqs. (5)-(7) is then ``P_i + d * exp(i phi) * G_i / |G_i|`` in complex image
  coordinates; eq. (5)'s matrix has its sine signs flipped for a y-down image.
* Eq. (4) ``arctan(Gy / Gx)`` loses the quadrant; we use ``atan2``.
* The +-Delta tolerance on beta is applied at training time: each model point is entered in
  every beta bin within +-Delta of its beta, so a look-up is a single bin.
* A-table (A5/B5): indexed by phi (with the same +-tolerance); each entry also keeps d, and a
  rotation vote is cast only when the image point's distance to the found position matches
  the entry's d within ``d_tol`` px. The paper votes on phi alone, which lets every edge point
  at the same phi (a whole straight edge) vote; the d check removes those wrong votes.
* P_r is the centroid of the model edge points (paper A4); the user's origin is recovered
  from P_r and the rotation afterwards.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from vision import edges


@functools.lru_cache(maxsize=8)
def ring_offsets(radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integer offsets (dx, dy) on the digital circle of ``radius`` px and their atan2 angles,
    sorted by angle (cached; do not modify the arrays)."""
    r = int(np.ceil(radius + 1))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    keep = np.abs(np.hypot(dx, dy) - radius) <= 0.5
    dx, dy = dx[keep], dy[keep]
    t = np.arctan2(dy, dx)
    order = np.argsort(t)
    return dx[order], dy[order], t[order]


def pair_points(
    pts: edges.EdgePoints, gx: np.ndarray, gy: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """Pair-point index feature for every edge point: (has_pair (N,) bool, beta (N,) rad).

    The candidates for P_j are the points themselves (they are the Canny edge pixels);
    ``gx``, ``gy`` are the gradient images they came from (their shape is the image's).
    """
    n = len(pts)
    if n == 0:
        return np.zeros(0, bool), np.zeros(0)
    h, w = gx.shape
    pad, search = _ring_search_offsets(radius, w)
    wp = w + 2 * pad
    # edge mask with a zero border of ``pad`` px, so ring offsets never leave the array
    mask = np.zeros((h + 2 * pad) * wp, dtype=np.uint8)
    base = (pts.y.astype(np.int64) + pad) * wp + (pts.x.astype(np.int64) + pad)
    mask[base] = 1
    # turning anticlockwise on screen = decreasing atan2 angle: the first ring offset reached
    # is the one with the largest angle <= theta (cyclically); row s of ``search`` lists the
    # ring's flat offsets in that turning order for searchsorted position s
    start = np.searchsorted(ring_offsets(radius)[2], pts.theta, side="right")
    cand = base[:, None] + search[start]  # (N, k) flat indices, in search order
    hit = mask[cand]
    j = np.argmax(hit, axis=1)
    rows = np.arange(n)
    has = hit[rows, j] > 0
    found = np.where(has, cand[rows, j], base)
    py = found // wp - pad
    px = found % wp - pad
    gj = gx[py, px].astype(np.float64) + 1j * gy[py, px].astype(np.float64)
    gi = pts.gx + 1j * pts.gy
    beta = np.angle(gj * np.conj(gi))
    return has, beta


@functools.lru_cache(maxsize=16)
def _ring_search_offsets(radius: float, width: int) -> tuple[int, np.ndarray]:
    """(pad, search) for an image ``width`` px wide padded by ``pad`` px on every side:
    ``pad`` is the ring's reach (px) and row s of ``search`` (k + 1, k) holds the flat
    offsets of ring points ``(s - 1 - r) % k`` for r = 0..k-1 (cached; do not modify)."""
    ox, oy, t = ring_offsets(radius)
    k = len(t)
    pad = int(np.ceil(radius + 1))
    flat = oy * (width + 2 * pad) + ox  # (k,) flat offsets of the ring, sorted by angle
    order = (np.arange(k + 1)[:, None] - 1 - np.arange(k)[None, :]) % k
    search = flat[order]
    search.flags.writeable = False
    return pad, search


def angle_bins(angle: np.ndarray, n_bins: int) -> np.ndarray:
    """Bin index in [0, n_bins) of angles (rad, any range) on the full circle."""
    b = np.floor(np.mod(angle, 2.0 * np.pi) / (2.0 * np.pi) * n_bins).astype(np.int64)
    return np.minimum(b, n_bins - 1)


@dataclass(frozen=True)
class BinnedTable:
    """Entries grouped by a cyclic angle bin (CSR layout).

    ``order`` lists entry ids sorted by bin; entries of bin b are
    ``order[start[b]:start[b + 1]]``. Entries appear once per bin within the tolerance.
    """

    n_bins: int
    start: np.ndarray
    order: np.ndarray

    @classmethod
    def build(cls, key: np.ndarray, n_bins: int, tolerance: float) -> BinnedTable:
        """Table over ``key`` (rad) with +-``tolerance`` rad replicated into neighbour bins."""
        width = 2.0 * np.pi / n_bins
        # (a tolerance of exactly one bin, 3 deg in 2 pi / 120, divides to 1.0000000000000002:
        # without the margin it spread over two neighbours a side, +-6 deg instead of +-3)
        spread = int(np.ceil(tolerance / width - 1e-9))
        ids = []
        bins = []
        for k in range(-spread, spread + 1):
            b = angle_bins(key + k * width, n_bins)
            ids.append(np.arange(len(key)))
            bins.append(b)
        all_ids = np.concatenate(ids)
        all_bins = np.concatenate(bins)
        # drop duplicates (same entry twice in one bin)
        pair = np.unique(all_bins * (len(key) + 1) + all_ids)
        all_bins = pair // (len(key) + 1)
        all_ids = pair % (len(key) + 1)
        order = all_ids[np.argsort(all_bins, kind="stable")]
        counts = np.bincount(all_bins, minlength=n_bins)
        start = np.concatenate([[0], np.cumsum(counts)])
        return cls(n_bins=n_bins, start=start, order=order)

    def expand(self, bins: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(query index, entry id) for every entry in each queried bin; shapes (M,)."""
        q, slot = self.expand_slots(bins)
        return q, self.order[slot]

    def expand_slots(self, bins: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(query index, slot) for every entry in each queried bin; slot indexes ``order``
        (and any per-entry array laid out like it, see :meth:`by_slot`); shapes (M,)."""
        lo = self.start[bins]
        cnt = self.start[bins + 1] - lo
        total = int(cnt.sum())
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        q = np.repeat(np.arange(len(bins)), cnt)
        # slot = lo[q] + rank of the entry within its query's run
        slot = np.arange(total) + np.repeat(lo - (np.cumsum(cnt) - cnt), cnt)
        return q, slot

    def by_slot(self, values: np.ndarray) -> np.ndarray:
        """Per-entry ``values`` rearranged so that ``by_slot(v)[slot] == v[order[slot]]``."""
        out: np.ndarray = np.ascontiguousarray(values[self.order])
        return out

    def sizes(self, bins: np.ndarray) -> np.ndarray:
        """Number of entries in each queried bin."""
        return self.start[bins + 1] - self.start[bins]
