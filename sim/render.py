"""Frame rendering shared by both simulated cameras: batched exact coverage and the image chain.

:class:`Coverage` accumulates many polygons at once, each with a weight, and returns
``sum(weight_i * coverage_i)`` per pixel. It is the algorithm of :mod:`sim.raster` (exact area
coverage, pixel (i, j) centred on (i, j)) run over all rings of a frame in one vectorised pass
instead of one polygon at a time; each ring's orientation is normalised, so a ring's interior
counts +weight whichever way it was traced. Rings given to one pass must not overlap each other
unless their weights are meant to add.

:func:`finish` turns a float image of reflectances (grey levels at full light) into what the
camera delivers: light level, optical blur, motion blur along the exposure's displacement, noise,
rounding to uint8.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Iterator, Sequence

import cv2
import numpy as np

Ring = tuple[np.ndarray, np.ndarray | float]  # rings (K, M, 2) px and weight(s) (K,) or scalar


class Coverage:
    """Weighted sums of exact polygon coverages over an image of ``shape`` (h, w), in
    ``channels`` separate channels computed in one pass."""

    def __init__(self, shape: tuple[int, int], channels: int = 1) -> None:
        self.shape = shape
        self.channels = channels
        self._p0: list[np.ndarray] = []
        self._p1: list[np.ndarray] = []
        self._w: list[np.ndarray] = []
        self._c: list[np.ndarray] = []
        self._used = [False] * channels

    def add(self, rings: np.ndarray, weights: np.ndarray | float, channel: int = 0) -> None:
        """Add rings (K, M, 2) (or one ring (M, 2)) in pixels with weight(s) to ``channel``."""
        r = np.asarray(rings, dtype=np.float64)
        if r.ndim == 2:
            r = r[None]
        if r.ndim != 3 or r.shape[2] != 2 or r.shape[1] < 3:
            raise ValueError("rings must be (K, M >= 3, 2) pixel coordinates")
        if not 0 <= channel < self.channels:
            raise ValueError(f"channel must be 0..{self.channels - 1}, got {channel}")
        if len(r) == 0:
            return
        w = np.broadcast_to(np.asarray(weights, dtype=np.float64), (len(r),))
        nxt = np.roll(r, -1, axis=1)
        signed = 0.5 * np.sum(r[..., 0] * nxt[..., 1] - nxt[..., 0] * r[..., 1], axis=1)
        w = -w * np.sign(signed)  # interior counts +weight for either orientation
        self._p0.append(r.reshape(-1, 2))
        self._p1.append(nxt.reshape(-1, 2))
        self._w.append(np.repeat(w, r.shape[1]))
        self._c.append(np.full(r.shape[0] * r.shape[1], channel, dtype=np.int64))
        self._used[channel] = True

    def used(self, channel: int) -> bool:
        """True if anything was added to ``channel``."""
        return self._used[channel]

    def image(self, channel: int = 0) -> np.ndarray:
        """One channel's weighted coverage sum, float64 (h, w) (a fresh array)."""
        return self.images()[channel].copy()

    def images(self) -> np.ndarray:
        """All channels, float64 (channels, h, w); a view of a per-thread work buffer that
        stays valid until this thread's next call."""
        h, w = self.shape
        stride = w + 2  # column 0 gathers everything left of the image
        block = h + 1  # one spare row per channel, where the row differences end
        rows = self.channels * block
        source, integral = _workspace((rows, stride), (rows + 1, stride + 1))
        index, values = self._deltas() if self._p0 else (np.zeros(0, np.int64), np.zeros(0))
        try:
            np.add.at(source.reshape(-1), index, values)
            # cv2.integral sums over rows and columns; the +v / -v pair each piece puts in two
            # consecutive rows cancels across rows, so what is left is a running sum along x:
            # the area of the piece's cell plus the cover of every cell right of it (raster)
            cv2.integral(source, integral, sdepth=cv2.CV_64F)
        finally:
            source.reshape(-1)[index] = 0.0  # the source stays all zero between frames
        stacked = integral[1:, 2 : w + 2].reshape(self.channels, block, w)
        return stacked[:, :h, :]

    def _deltas(self) -> tuple[np.ndarray, np.ndarray]:
        """Flat source indices and values of every edge piece (see :meth:`images`)."""
        h, w = self.shape
        stride = w + 2
        p0 = np.concatenate(self._p0) + 0.5  # pixel i spans [i, i + 1]
        p1 = np.concatenate(self._p1) + 0.5
        weights = np.concatenate(self._w)
        chans = np.concatenate(self._c)
        lo_y = np.minimum(p0[:, 1], p1[:, 1])
        hi_y = np.maximum(p0[:, 1], p1[:, 1])
        keep = ((p0[:, 1] != p1[:, 1]) & (weights != 0.0) & (hi_y > 0.0) & (lo_y < h)
                & (np.minimum(p0[:, 0], p1[:, 0]) < w))
        p0, p1, weights, chans = p0[keep], p1[keep], weights[keep], chans[keep]
        xs0, ys0, xs1, ys1, ids = _split_at_grid(p0, p1)
        dy = (ys1 - ys0) * weights[ids]
        ym = 0.5 * (ys0 + ys1)
        xm = 0.5 * (xs0 + xs1)
        row = np.floor(ym).astype(np.int64)
        inside = (row >= 0) & (row < h) & (dy != 0.0)
        row, xm, dy, ids = row[inside], xm[inside], dy[inside], ids[inside]
        xm = np.clip(xm, -1.0, float(w))
        col = np.floor(xm).astype(np.int64)  # -1 .. w
        frac = xm - col
        base = (chans[ids] * (h + 1) + row) * stride
        # area dy * (1 - frac) in the piece's cell, the rest of dy from the next cell on
        here = base + col + 1
        right = base + np.minimum(col + 2, w + 1)
        index = np.concatenate([here, right, here + stride, right + stride])
        a, b = dy * (1.0 - frac), dy * frac
        values = np.concatenate([a, b, -a, -b])
        return index, values


_local = threading.local()
_pool: list[dict[object, np.ndarray]] = []
_pool_lock = threading.Lock()


@contextlib.contextmanager
def buffers() -> Iterator[None]:
    """Lend this thread a set of reusable frame buffers for the duration of one frame.

    Sets are pooled across threads, so a camera client on a fresh connection (a fresh
    thread) does not allocate and page in ~40 MB per frame. Outside this context each thread
    keeps its own set.
    """
    with _pool_lock:
        lent = _pool.pop() if _pool else {}
    previous = getattr(_local, "buffers", None)
    _local.buffers = lent
    try:
        yield
    finally:
        _local.buffers = previous
        with _pool_lock:
            _pool.append(lent)


def _buffer(key: tuple[object, ...], shape: tuple[int, int], dtype: type,
            zeroed: bool = False) -> np.ndarray:
    store: dict[object, np.ndarray] | None = getattr(_local, "buffers", None)
    if store is None:
        store = {}
        _local.buffers = store
    buf = store.get(key)
    if buf is None:
        buf = np.zeros(shape, dtype=dtype) if zeroed else np.empty(shape, dtype=dtype)
        store[key] = buf
    return buf


def _workspace(source_shape: tuple[int, int],
               integral_shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Reused buffers: a zeroed coverage source (left zeroed after use) and an integral."""
    return (_buffer(("source", source_shape), source_shape, np.float64, zeroed=True),
            _buffer(("integral", integral_shape), integral_shape, np.float64))


def _frame_buffer(shape: tuple[int, int], slot: str) -> np.ndarray:
    """A reused float32 frame buffer named ``slot``."""
    return _buffer(("frame", slot, shape), shape, np.float32)


def _split_at_grid(
    p0: np.ndarray, p1: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split segments at every integer x and y crossing; returns pieces and their segment ids."""
    x0, y0 = p0[:, 0], p0[:, 1]
    x1, y1 = p1[:, 0], p1[:, 1]
    n = len(x0)
    ts: list[np.ndarray] = [np.zeros(n), np.ones(n)]
    idl: list[np.ndarray] = [np.arange(n), np.arange(n)]
    for a0, a1 in ((x0, x1), (y0, y1)):
        lo = np.minimum(a0, a1)
        hi = np.maximum(a0, a1)
        first = np.floor(lo) + 1.0
        counts = np.maximum(np.ceil(hi) - first, 0).astype(np.int64)
        ids = np.repeat(np.arange(n), counts)
        if len(ids):
            offsets = np.arange(len(ids)) - np.repeat(np.cumsum(counts) - counts, counts)
            values = first[ids] + offsets
            ts.append((values - a0[ids]) / (a1 - a0)[ids])
            idl.append(ids)
    all_ids = np.concatenate(idl)
    all_t = np.concatenate(ts)
    order = np.argsort(all_ids + all_t * 0.5, kind="stable")  # t in [0, 1]: ids stay apart
    all_ids, all_t = all_ids[order], all_t[order]
    same = all_ids[:-1] == all_ids[1:]
    ids = all_ids[:-1][same]
    ta, tb = all_t[:-1][same], all_t[1:][same]
    dx, dyv = (x1 - x0)[ids], (y1 - y0)[ids]
    return x0[ids] + ta * dx, y0[ids] + ta * dyv, x0[ids] + tb * dx, y0[ids] + tb * dyv, ids


def compose(
    shape: tuple[int, int],
    background: float,
    base: Sequence[Ring],
    opaque_masks: Sequence[Ring] = (),
    opaque_content: Sequence[Ring] = (),
    supersample: int = 1,
) -> np.ndarray:
    """Reflectance image, float32: ``background`` plus the additive ``base`` rings (weights =
    level differences), then opaque objects on top: ``masks`` (weight 1 per object outline)
    hide what lies below and ``content`` (absolute levels inside) paints them. Rings are in
    pixels of ``shape``; ``supersample`` > 1: the image is ``supersample`` times finer in each
    direction (fine pixel k of coarse pixel i: ``k = supersample * i + j``), for
    :func:`finish` to blur before it samples.

    The result is a per-thread buffer, valid until this thread's next call."""
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    if supersample > 1:
        shape = (shape[0] * supersample, shape[1] * supersample)
    layer = Coverage(shape, channels=3 if opaque_masks else 1)
    for channel, ring_list in enumerate((base, opaque_masks, opaque_content)):
        for rings, weights in ring_list:
            if supersample > 1:  # the coarse pixel's centre is the middle of its fine block
                rings = np.asarray(rings) * supersample + (supersample - 1) / 2.0
            layer.add(rings, weights, channel=channel)
    images = layer.images()
    image = _frame_buffer(shape, "reflectance")
    np.add(images[0], background, out=image, casting="unsafe")
    if opaque_masks and layer.used(1):
        visible = _frame_buffer(shape, "visible")
        np.subtract(1.0, images[1], out=visible, casting="unsafe")
        image *= visible
        np.add(image, images[2], out=image, casting="unsafe")
    return image


class NoiseBank:
    """Pre-drawn Gaussian noise of ``sigma`` grey levels; each frame takes a window of it at
    a seeded random offset."""

    SLACK = 96  # px of extra rows and columns: SLACK**2 different windows

    def __init__(self, shape: tuple[int, int], sigma: float, rng: np.random.Generator) -> None:
        h, w = shape
        self._rng = rng
        self._shape = shape
        self._bank = rng.standard_normal((h + self.SLACK, w + self.SLACK), dtype=np.float32)
        self._bank *= np.float32(sigma)

    def take(self) -> np.ndarray:
        """A (h, w) view of noise of the bank's sigma (grey levels)."""
        h, w = self._shape
        r, c = (int(v) for v in self._rng.integers(0, self.SLACK, 2))
        return self._bank[r : r + h, c : c + w]


def motion_kernel(dx: float, dy: float) -> np.ndarray | None:
    """Normalised line kernel for a displacement of (dx, dy) px during the exposure."""
    length = math.hypot(dx, dy)
    if length < 0.05:
        return None
    half_x = math.ceil(abs(dx) / 2.0) + 1
    half_y = math.ceil(abs(dy) / 2.0) + 1
    kernel = np.zeros((2 * half_y + 1, 2 * half_x + 1), dtype=np.float32)
    n = max(math.ceil(length * 4), 2)
    t = (np.arange(n) + 0.5) / n - 0.5
    xs, ys = half_x + t * dx, half_y + t * dy
    x0, y0 = np.floor(xs).astype(np.int64), np.floor(ys).astype(np.int64)
    fx, fy = (xs - x0).astype(np.float32), (ys - y0).astype(np.float32)
    np.add.at(kernel, (y0, x0), (1 - fx) * (1 - fy))
    np.add.at(kernel, (y0, x0 + 1), fx * (1 - fy))
    np.add.at(kernel, (y0 + 1, x0), (1 - fx) * fy)
    np.add.at(kernel, (y0 + 1, x0 + 1), fx * fy)
    kernel /= kernel.sum()
    # drop empty border rows / columns in pairs, so the kernel stays centred on the path's middle
    while kernel.shape[0] > 1 and not kernel[0].any() and not kernel[-1].any():
        kernel = kernel[1:-1]
    while kernel.shape[1] > 1 and not kernel[:, 0].any() and not kernel[:, -1].any():
        kernel = kernel[:, 1:-1]
    return np.ascontiguousarray(kernel)


def finish(
    reflectance: np.ndarray,
    light: float,
    gain: float,
    blur_sigma: float,
    motion_px: tuple[float, float],
    noise: np.ndarray | None,
    light_map: np.ndarray | None = None,
    supersample: int = 1,
) -> np.ndarray:
    """Camera output (uint8, a new array) of a reflectance image (float32, changed in place)
    lit at ``light`` (0..1 of full) times ``light_map`` (float32 (h, w) illumination fall-off,
    if given), with ``noise`` (grey levels) added.

    ``supersample`` > 1: ``reflectance`` is that many times finer than the output
    (:func:`compose`); the optical blur (``blur_sigma`` output px) is applied there, and the
    pixels integrate it (area-downsampling), as a sensor integrates the optical image. Blurring
    the sampled image instead (``supersample`` 1) is not the same: the coverage of a pixel is
    not band-limited, and the difference depends on an edge's sub-pixel phase (a near-axis
    cross mark read up to 10 mdeg turned, against 0.03 mdeg so formed)."""
    image: np.ndarray = reflectance.astype(np.float32, copy=False)
    image *= np.float32(light * gain)
    if supersample > 1:
        h, w = image.shape
        if h % supersample or w % supersample:
            raise ValueError(f"a {w}x{h} reflectance is not {supersample} times an image")
        # the fine pixels' own box adds (1 / supersample)^2 / 12 px^2 of blur: taken off
        sigma = math.sqrt(max(blur_sigma**2 - 1.0 / (12.0 * supersample**2), 0.0))
        if sigma > 0:
            fine = _frame_buffer(image.shape, "finish-fine")
            cv2.GaussianBlur(image, (0, 0), dst=fine, sigmaX=sigma * supersample,
                             sigmaY=sigma * supersample, borderType=cv2.BORDER_REPLICATE)
            image = fine
        out_shape = (h // supersample, w // supersample)
        coarse = _frame_buffer(out_shape, "finish-coarse")
        cv2.resize(image, (out_shape[1], out_shape[0]), dst=coarse,
                   interpolation=cv2.INTER_AREA)
        image, blur_sigma = coarse, 0.0
    if light_map is not None:
        image *= light_map
    spare = _frame_buffer(image.shape, "finish")
    if blur_sigma > 0:
        cv2.GaussianBlur(image, (0, 0), dst=spare, sigmaX=blur_sigma, sigmaY=blur_sigma,
                         borderType=cv2.BORDER_REPLICATE)
        image, spare = spare, image
    kernel = motion_kernel(*motion_px)
    if kernel is not None:
        cv2.filter2D(image, -1, kernel, dst=spare, borderType=cv2.BORDER_REPLICATE)
        image, spare = spare, image
    if noise is not None:
        image += noise
    cv2.max(image, 0.0, dst=image)  # clamp below at 0, then a saturating round to uint8
    out: np.ndarray = cv2.convertScaleAbs(image)
    return out


def posed(template: np.ndarray, xy: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
    """Copies (N, M, 2) of ``template`` (M, 2) turned by ``angle_deg`` (N,) CCW and moved to
    ``xy`` (N, 2); machine frame, mm."""
    a = np.radians(np.asarray(angle_deg, dtype=np.float64))
    c, s = np.cos(a)[:, None], np.sin(a)[:, None]
    tx, ty = template[:, 0][None, :], template[:, 1][None, :]
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([c * tx - s * ty + xy[:, 0:1], s * tx + c * ty + xy[:, 1:2]], axis=2)


def clip_to_box(polygon: np.ndarray, lo: tuple[float, float],
                hi: tuple[float, float]) -> np.ndarray | None:
    """Sutherland-Hodgman clip of a polygon (N, 2) to the box [lo, hi]; None if nothing is left.

    Exact for convex polygons; a concave one may get zero-area seams on the box edge, which
    add no coverage.
    """
    pts = np.asarray(polygon, dtype=np.float64)
    for axis, bound, keep_below in ((0, lo[0], False), (0, hi[0], True), (1, lo[1], False),
                                    (1, hi[1], True)):
        if len(pts) == 0:
            return None
        nxt = np.roll(pts, -1, axis=0)
        a_in = pts[:, axis] <= bound if keep_below else pts[:, axis] >= bound
        b_in = nxt[:, axis] <= bound if keep_below else nxt[:, axis] >= bound
        out: list[np.ndarray] = []
        for p, q, pin, qin in zip(pts, nxt, a_in, b_in, strict=True):
            if pin:
                out.append(p)
            if pin != qin:
                t = (bound - p[axis]) / (q[axis] - p[axis])
                out.append(p + t * (q - p))
        pts = np.array(out) if out else np.zeros((0, 2))
    return pts if len(pts) >= 3 else None
