"""Zernike moment masks for sub-pixel edge detection, derived by integration over pixel areas.

Derivation (the paper's Ref. [25] is not available, so the masks are computed here):

* An N x N window (N = 5 for Ghosal, 7 for the improved method) is centred on a pixel. The unit
  disc of the Zernike polynomials is inscribed in the window, so its radius is R = N / 2 pixels
  and pixel (i, j) of the window (i, j in -(N-1)/2 .. (N-1)/2, x right, y down) covers the
  normalised square [(i - 1/2)/R, (i + 1/2)/R] x [(j - 1/2)/R, (j + 1/2)/R].
* Treating the grey level as constant over each pixel, a moment is
  ``A_nm = sum_ij f_ij * M_nm[j, i]`` with ``M_nm[j, i] = integral of V_nm over
  (pixel ij intersected with the unit disc)``, in normalised area units.
* That integral is done exactly in y (the kernels are polynomials, so each column of the pixel
  is integrated analytically between the pixel's y limits clipped to the disc chord
  +-sqrt(1 - x^2)) and numerically in x with the midpoint rule on ``samples`` sub-columns per
  pixel (default 4000; the result changes by < 1e-7 when doubling it). Sanity checks in the
  tests: sum(M00) = pi and the odd masks sum to zero.

Moments are *unnormalised* (no (n + 1)/pi factor), matching the paper's eqs. (23)-(29). For the
m = 1 moments the real kernels R_n1(rho) cos(theta) and R_n1(rho) sin(theta) are kept separately
("x" and "y" parts), so projecting onto an edge normal needs no complex conjugation convention.

Kernels (x right, y down, rho^2 = x^2 + y^2):

=======  =============================================
M00      1
M11x/y   x, y
M20      2 rho^2 - 1
M22x/y   x^2 - y^2, 2 x y
M31x/y   (3 rho^2 - 2) x, (3 rho^2 - 2) y
M40      6 rho^4 - 6 rho^2 + 1
=======  =============================================
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

# kernel name -> {(p, q): coefficient of x^p y^q}
KERNELS: dict[str, dict[tuple[int, int], float]] = {
    "00": {(0, 0): 1.0},
    "11x": {(1, 0): 1.0},
    "11y": {(0, 1): 1.0},
    "20": {(2, 0): 2.0, (0, 2): 2.0, (0, 0): -1.0},
    "22x": {(2, 0): 1.0, (0, 2): -1.0},
    "22y": {(1, 1): 2.0},
    "31x": {(3, 0): 3.0, (1, 2): 3.0, (1, 0): -2.0},
    "31y": {(0, 3): 3.0, (2, 1): 3.0, (0, 1): -2.0},
    "40": {(4, 0): 6.0, (2, 2): 12.0, (0, 4): 6.0, (2, 0): -6.0, (0, 2): -6.0, (0, 0): 1.0},
}

GHOSAL_KERNELS = ("00", "11x", "11y", "20")
IMPROVED_KERNELS = ("00", "11x", "11y", "20", "22x", "22y", "31x", "31y", "40")


def _column_integrals(
    terms: dict[tuple[int, int], float], x: np.ndarray, y_lo: float, y_hi: float
) -> np.ndarray:
    """Exact integral in y of the kernel over [y_lo, y_hi] clipped to the disc chord, per x."""
    chord = np.sqrt(np.clip(1.0 - x * x, 0.0, None))
    a = np.maximum(y_lo, -chord)
    b = np.minimum(y_hi, chord)
    valid = b > a
    total = np.zeros_like(x)
    for (p, q), c in terms.items():
        total += c * x**p * (b ** (q + 1) - a ** (q + 1)) / (q + 1)
    return np.where(valid, total, 0.0)


@lru_cache(maxsize=8)
def masks(size: int, samples: int = 4000) -> dict[str, np.ndarray]:
    """Zernike masks (size x size, float64, read-only) for every kernel in :data:`KERNELS`.

    ``size`` is the window width in pixels (odd, >= 3); ``samples`` the midpoint sub-columns per
    pixel for the x integration. Array index [row, col] = [j, i], row = y offset.
    """
    if size < 3 or size % 2 == 0:
        raise ValueError(f"mask size must be odd and >= 3, got {size}")
    radius = size / 2.0
    half = (size - 1) // 2
    out: dict[str, np.ndarray] = {}
    # midpoints of the sub-columns of one pixel, normalised
    for name, terms in KERNELS.items():
        m = np.zeros((size, size), dtype=np.float64)
        for i in range(-half, half + 1):
            x0, x1 = (i - 0.5) / radius, (i + 0.5) / radius
            dx = (x1 - x0) / samples
            x = x0 + dx * (np.arange(samples) + 0.5)
            for j in range(-half, half + 1):
                y0, y1 = (j - 0.5) / radius, (j + 0.5) / radius
                m[j + half, i + half] = float(np.sum(_column_integrals(terms, x, y0, y1)) * dx)
        m.setflags(write=False)
        out[name] = m
    return out


class ShiftedMasks:
    """Masks for a unit disc centred at a sub-pixel offset from a pixel centre.

    For re-centring the window on an edge, the disc of radius R = size / 2 is centred at
    ``base + offset`` with ``base`` an integer pixel and ``|offset| <= 0.5`` per axis; it then
    touches a (size + 2) x (size + 2) block of pixels around ``base``.

    Three masks per kernel V: ``T = integral of V`` over each (pixel intersected with the shifted
    disc), and ``Gx``, ``Gy`` = integrals of ``V * (x - x_pixel)``, ``V * (y - y_pixel)`` (x in
    pixels). With them a moment can treat the grey level as linear inside each pixel,
    ``f = f_ij + g_ij . (p - p_ij)`` with ``g`` the central-difference gradient (which keeps the
    pixel mean at f_ij), instead of constant: the constant model leaves a bias of ~0.01 px where
    the edge crosses the pixels cut by the disc boundary.

    They come from fine tables: V, V*u and V*v (u, v normalised coordinates from the disc
    centre) are integrated (exactly in y, midpoint rule in x with 4 sub-columns) over cells of
    1/``resolution`` pixel, turned into summed-area tables, and a pixel's value for an offset on
    the 1/resolution grid is one box sum. Offsets between grid nodes are bilinearly
    interpolated, an error of O(1/resolution^2) in the mask values (< 1e-5 measured).
    """

    def __init__(self, size: int, kernels: tuple[str, ...], resolution: int = 64) -> None:
        if size < 3 or size % 2 == 0 or resolution % 2:
            raise ValueError("size must be odd >= 3 and resolution even")
        self.size = size
        self.kernels = kernels
        self.resolution = resolution
        self.block = size + 2
        self.radius = size / 2.0
        self._half_extent = (size + 2) / 2.0 + 0.5  # pixels covered around the disc centre
        n = round(2 * self._half_extent * resolution)
        edges = (np.arange(n + 1) / resolution - self._half_extent) / self.radius
        sub = 4
        dx = (edges[1] - edges[0]) / sub
        xs = edges[0] + dx * (np.arange(n * sub) + 0.5)
        # exact y-integrals of y^q from the chord bottom up to each cell edge, per sub-column;
        # a cell's integral is the difference of two of them
        chord = np.sqrt(np.clip(1.0 - xs * xs, 0.0, None))[None, :]
        top = np.clip(edges[:, None], -chord, chord)  # (n + 1, n * sub)
        y_int = {q: (top ** (q + 1) - (-chord) ** (q + 1)) / (q + 1) for q in range(7)}
        x_pow = {p: xs[None, :] ** p for p in range(7)}
        tables = []
        for name in kernels:
            for extra in ((0, 0), (1, 0), (0, 1)):
                cum = np.zeros_like(top)
                for (p, q), c in KERNELS[name].items():
                    cum += c * x_pow[p + extra[0]] * y_int[q + extra[1]]
                fine = (cum[1:] - cum[:-1]).reshape(n, n, sub).sum(axis=2) * dx
                sat = np.zeros((n + 1, n + 1), dtype=np.float64)
                sat[1:, 1:] = fine.cumsum(axis=0).cumsum(axis=1)
                tables.append(sat)
        self._sat = np.stack(tables)  # (3K, n + 1, n + 1): V, V*u, V*v per kernel

        # masks at every node of the 1/resolution offset grid; at() blends, snapped() picks
        self.nodes = resolution
        self._node_masks = self._node_table().astype(np.float32)

    def _node_table(self) -> np.ndarray:
        """Masks (Q, Q, K, 3, block, block) for offsets (qx, qy) / resolution, Q = res + 1."""
        s = self.resolution
        sat = self._sat
        # box sums of s x s fine cells starting at every fine index (v, u)
        box = sat[:, s:, s:] - sat[:, :-s, s:] - sat[:, s:, :-s] + sat[:, :-s, :-s]
        half = self.block // 2
        pix = np.arange(-half, half + 1)
        base = np.rint((pix - 0.5 + self._half_extent) * s).astype(np.int64)
        q = np.arange(-(s // 2), s // 2 + 1)
        idx = base[None, :] - q[:, None]  # (Q, block): first fine index of pixel, per offset
        raw = box[:, idx[:, None, :, None], idx[None, :, None, :]]  # (3K, Q, Q, b, b)
        nq, k = len(q), len(self.kernels)
        raw = np.moveaxis(raw, 0, 2).reshape(nq, nq, k, 3, self.block, self.block)
        off = q / s
        # V * (x - x_pixel) = R * V * u - (x_pixel - x_centre) * V, x in pixels
        rel_x = (pix[None, :] - off[:, None])[None, :, None, None, :]  # (1, Q, 1, 1, b)
        rel_y = (pix[None, :] - off[:, None])[:, None, None, :, None]  # (Q, 1, 1, b, 1)
        r = self.radius
        out = np.empty_like(raw)
        out[:, :, :, 0] = raw[:, :, :, 0]
        out[:, :, :, 1] = r * raw[:, :, :, 1] - rel_x * raw[:, :, :, 0]
        out[:, :, :, 2] = r * raw[:, :, :, 2] - rel_y * raw[:, :, :, 0]
        return out

    def snapped(self, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(offsets snapped to the nearest grid node (N, 2), their masks (N, K, 3, b, b)).

        A re-centred estimate only needs the window *near* the edge: measured from the snapped
        centre it is exact, so snapping costs no accuracy and saves the blend of :meth:`at`.
        """
        off = np.clip(np.asarray(offsets, dtype=np.float64), -0.5, 0.5)
        q = np.rint((off + 0.5) * self.nodes).astype(np.int64)
        return q / self.nodes - 0.5, self._node_masks[q[:, 1], q[:, 0]]

    def at(self, offsets: np.ndarray) -> np.ndarray:
        """Masks (N, K, 3, block, block): T, Gx, Gy per kernel for offsets (N, 2) (ox, oy).

        Bilinear blend of the precomputed masks at the four nearest offset-grid nodes.
        """
        off = np.clip(np.asarray(offsets, dtype=np.float64), -0.5, 0.5)
        q = (off + 0.5) * self.nodes
        q0 = np.clip(np.floor(q).astype(np.int64), 0, self.nodes - 1)
        t = q - q0
        m = self._node_masks
        tx, ty = t[:, 0, None, None, None, None], t[:, 1, None, None, None, None]
        return (
            m[q0[:, 1], q0[:, 0]] * (1 - tx) * (1 - ty)
            + m[q0[:, 1], q0[:, 0] + 1] * tx * (1 - ty)
            + m[q0[:, 1] + 1, q0[:, 0]] * (1 - tx) * ty
            + m[q0[:, 1] + 1, q0[:, 0] + 1] * tx * ty
        )


@lru_cache(maxsize=4)
def shifted_masks(size: int, kernels: tuple[str, ...]) -> ShiftedMasks:
    """Cached :class:`ShiftedMasks` for a window size and kernel tuple."""
    return ShiftedMasks(size, kernels)
