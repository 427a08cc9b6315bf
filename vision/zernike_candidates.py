"""Pixel-level edge points to feed the Zernike refiner.

Gradient magnitude (Sobel on a lightly smoothed copy), non-maximum suppression across the
edge (gradient direction quantised to 4 directions) and a threshold. The threshold defaults to
the larger of a fraction of the strongest gradient and a multiple of the noise, estimated from
the spread of the image's second differences (:func:`noise_sigma`).
"""

from __future__ import annotations

from statistics import NormalDist

import cv2
import numpy as np

from vision.preprocess import as_grey

WHOLE_STEPS = 16  # median deviations (grey levels) up to which rounding is read out
FLAT_BLOCK = 8  # px: side of the blocks :func:`flat_noise_sigma` reads the noise in
# For white Gaussian noise, an 8 x 8 block's mean square of horizontal second differences over
# 6 sigma^2 (simulated, 2000 x 2000 px; the differences correlate, so it is no chi-square):
FLAT_START = (0.1, 0.712)  # ... its 10 % quantile: the first estimate, from the flattest blocks
FLAT_CUT = 1.429  # ... its 95 % quantile: blocks above it are texture or edges
FLAT_KEPT_MEAN = 0.970  # ... its mean below FLAT_CUT
FLAT_ROUNDS = 5
MIN_FLAT_BLOCKS = 10  # fewer blocks: the image is too small to have flat ones; noise_sigma


def noise_sigma(image: np.ndarray) -> float:
    """Robust estimate (grey levels) of white-noise sigma from horizontal second differences.

    The second difference of white noise has variance 6 sigma^2; its spread is read from the
    median absolute deviation, which edges barely move. Texture does: scikit-image's photos
    with no noise added read 1.0-2.5 grey levels (see :func:`flat_noise_sigma`). On an
    integer-valued image (8-bit frames) the differences are integers, so their median
    deviation takes whole values and would put the estimate in steps of 0.6 grey levels
    (sigma 1.5 and 2 both read 1.82).
    There the spread is read instead from the share ``p`` of deviations <= ``m``, the smallest
    whole value with ``p`` >= one half: for a Gaussian, ``m + 0.5 = z((1 + p) / 2) sd``. Past
    ``WHOLE_STEPS`` the whole values no longer matter and the deviation is read directly.
    """
    grey = as_grey(image)
    if grey.shape[1] < 3:
        return 0.0
    d2 = _second_differences(grey)
    centre = float(np.median(d2))
    whole = np.issubdtype(np.asarray(image).dtype, np.integer) or np.array_equal(d2, np.rint(d2))
    if not whole:
        return _from_mad(np.abs(d2 - centre))
    dev = np.abs(d2 - round(centre))
    counts = np.bincount(np.minimum(dev, WHOLE_STEPS + 1).astype(np.int64).ravel())
    share = np.cumsum(counts) / dev.size  # share of deviations <= 0, 1, 2, ...
    m = int(np.searchsorted(share, 0.5))
    if m > WHOLE_STEPS:  # rounding no longer matters
        return _from_mad(dev)
    if share[m] >= 1.0:  # nothing above m: read the whole value below it
        m -= 1
    if m < 0:
        return 0.0
    if share[m] <= 0.0:
        return _from_mad(dev)
    return float((m + 0.5) / NormalDist().inv_cdf(0.5 + 0.5 * float(share[m])) / np.sqrt(6.0))


def flat_noise_sigma(image: np.ndarray) -> float:
    """White-noise sigma (grey levels) read in the image's flattest regions.

    The image is cut into blocks of ``FLAT_BLOCK`` px and each block's mean square of the
    horizontal second differences (variance 6 sigma^2) is taken. A first sigma comes from the
    flattest 10 % of the blocks (``FLAT_START``); then, ``FLAT_ROUNDS`` times, the blocks a
    white noise of that sigma would leave below ``FLAT_CUT`` are kept and sigma is read from
    their mean (``FLAT_KEPT_MEAN``). Texture and edges raise :func:`noise_sigma`'s median but
    are cut here: scikit-image's camera photo, upsampled, with noise sigma 1 added, reads 1.14
    here against 2.0 there; with texture over 80 % of a frame this still reads its noise.
    Rounding to whole grey levels adds its 1/12 grey levels^2, as it does to the frame. Where
    the image gives fewer than ``MIN_FLAT_BLOCKS`` blocks this is :func:`noise_sigma`; in an
    image with no flat region it reads the texture too.
    """
    d2 = _second_differences(as_grey(image))
    rows, cols = d2.shape[0] // FLAT_BLOCK, d2.shape[1] // FLAT_BLOCK
    if rows * cols < MIN_FLAT_BLOCKS:
        return noise_sigma(image)
    cut = d2[:rows * FLAT_BLOCK, :cols * FLAT_BLOCK] ** 2
    blocks = (cut.reshape(rows, FLAT_BLOCK, cols, FLAT_BLOCK).mean(axis=(1, 3)) / 6.0).ravel()
    share, quantile = FLAT_START
    variance = float(np.quantile(blocks, share)) / quantile
    for _ in range(FLAT_ROUNDS):  # never empty: the flattest share lies below the cut
        variance = float(blocks[blocks <= FLAT_CUT * variance].mean()) / FLAT_KEPT_MEAN
    return float(np.sqrt(variance))


def _second_differences(grey: np.ndarray) -> np.ndarray:
    """Horizontal second differences (H, W - 2) of ``grey``: white noise's have variance
    6 sigma^2 (none for an image narrower than 3 px)."""
    return grey[:, 2:] - 2.0 * grey[:, 1:-1] + grey[:, :-2]


def _from_mad(dev: np.ndarray) -> float:
    """White-noise sigma from the absolute deviations of second differences (var 6 sigma^2)."""
    return float(1.4826 * np.median(dev) / np.sqrt(6.0))


def gradient(image: np.ndarray, smooth: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Sobel gradients (gx, gy) of the image smoothed with a Gaussian of ``smooth`` px."""
    grey = as_grey(image)
    if smooth > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), smooth, borderType=cv2.BORDER_REPLICATE)
    gx = cv2.Sobel(grey, cv2.CV_64F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE) / 8.0
    gy = cv2.Sobel(grey, cv2.CV_64F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE) / 8.0
    return gx, gy


def edge_pixels(
    image: np.ndarray,
    margin: int = 3,
    relative: float = 0.25,
    noise_factor: float = 6.0,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Pixel edge points (N, 2) float64 (x, y): local maxima of |grad| across the edge.

    Kept when |grad| > max(``relative`` * max |grad|, ``noise_factor`` * gradient noise) and at
    least ``margin`` px from the border (3 suits the 7x7 masks); ``mask`` (h, w) restricts them.
    """
    grey = as_grey(image)
    gx, gy = gradient(grey)
    mag = np.hypot(gx, gy)
    # Sobel/8 after a sigma-1 Gaussian: noise on each gradient component ~ 0.12 sigma
    level = max(relative * float(mag.max()), noise_factor * 0.12 * noise_sigma(grey), 1e-9)
    angle = np.mod(np.arctan2(gy, gx), np.pi)
    sector = np.floor((angle + np.pi / 8) / (np.pi / 4)).astype(np.int64) % 4
    steps = np.array([[1, 0], [1, 1], [0, 1], [-1, 1]])  # (dx, dy) per sector
    h, w = grey.shape
    padded = np.pad(mag, 1)
    ys, xs = np.nonzero(mag > level)
    dx, dy = steps[sector[ys, xs], 0], steps[sector[ys, xs], 1]
    centre = mag[ys, xs]
    ahead = padded[ys + 1 + dy, xs + 1 + dx]
    behind = padded[ys + 1 - dy, xs + 1 - dx]
    keep = (centre >= ahead) & (centre > behind)
    keep &= (xs >= margin) & (xs < w - margin) & (ys >= margin) & (ys < h - margin)
    if mask is not None:
        keep &= np.asarray(mask, dtype=bool)[ys, xs]
    return np.stack([xs[keep], ys[keep]], axis=1).astype(np.float64)
