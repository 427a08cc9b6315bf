"""Component pose by whole-image registration against the reference (``method="register"``).

Every pixel takes part, so the body outline, the leads, balls, pads and texture all count,
whichever is brighter; nothing is thresholded and no corner has to be excluded, which is what
makes fine-pitch parts (3-4 px leads) and mid-grey bodies work.

1. Presence: each image needs edges above its noise (``NoComponentError`` otherwise).
2. Centre C of the reference: the translation that registers the reference with its own
   180-degree rotation is ``2 (c0 - C)`` (c0 the image centre), so C is the centre of the
   reference's point symmetry; for a symmetric outline that is the outline's centre, the
   convention of :mod:`vision.component`. A part with no point symmetry (correlation of the
   two below ``MIN_SYMMETRY``) uses the centroid of its gradient energy instead.
3. Start: the rotation from the 4th-harmonic mean of the gradient directions (mod 90 degrees)
   and the shift of the gradient-energy centroids.
4. OpenCV's enhanced correlation coefficient maximisation (``cv2.findTransformECC``,
   ``MOTION_EUCLIDEAN``, its default 5 x 5 Gaussian pre-filter) on a Gaussian pyramid,
   coarse to fine. A correlation below ``MIN_CORRELATION`` means the image does not show
   the reference's component: ``NoComponentError``.

Pose convention as in :mod:`vision.component`: ``p_image = R(angle) (p_ref - C) + C + d``.
"""

from __future__ import annotations

import cv2
import numpy as np

from vision.errors import VisionInputError
from vision.zernike_candidates import edge_pixels, noise_sigma

MIN_EDGE_PIXELS = 40
MIN_CORRELATION = 0.7  # true matches: >= 0.9 at noise 6 with a 30 % light ramp
MIN_SYMMETRY = 0.8
MIN_LEVEL_SIZE = 48  # px: the coarsest pyramid level's smaller side


class NoComponentError(VisionInputError):
    """The image (or the reference) shows no component: no edges above the noise, or nothing
    that registers with the reference's component. Re-exported by :mod:`vision.component`."""


def _has_component(grey: np.ndarray, name: str) -> None:
    px = edge_pixels(grey, margin=3, relative=0.05, noise_factor=8.0)
    if len(px) < MIN_EDGE_PIXELS:
        raise NoComponentError(
            f"no component found in {name}: {len(px)} edge pixels above the noise "
            f"(need {MIN_EDGE_PIXELS})")


def _gradient_stats(grey: np.ndarray) -> tuple[np.ndarray, float]:
    """Gradient-energy centroid (x, y) and the dominant gradient direction mod 90 deg (rad)."""
    g = cv2.GaussianBlur(grey, (0, 0), 1.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    e = (gx.astype(np.float64) ** 2 + gy.astype(np.float64) ** 2)
    floor = (6.0 * 0.35 * noise_sigma(grey)) ** 2  # Sobel of a sigma-1 blur: ~0.35 sigma/px
    e = np.where(e > floor, e, 0.0)
    total = float(e.sum())
    h, w = grey.shape
    if total <= 0:
        return np.array([(w - 1) / 2.0, (h - 1) / 2.0]), 0.0
    ys, xs = np.mgrid[0:h, 0:w]
    centroid = np.array([(e * xs).sum() / total, (e * ys).sum() / total])
    z = (e * np.exp(4j * np.arctan2(gy, gx))).sum()
    return centroid, float(np.angle(z) / 4.0)


def _levels(shape: tuple[int, int]) -> int:
    n = 0
    while min(shape) / 2 ** (n + 1) >= MIN_LEVEL_SIZE and n < 4:
        n += 1
    return n


def _ecc(template: np.ndarray, image: np.ndarray, warp: np.ndarray, motion: int
         ) -> tuple[float, np.ndarray]:
    """Pyramid ECC; ``warp`` (2x3, full-resolution) maps template px to image px."""
    top = _levels(template.shape)
    pt, pi = [template], [image]
    for _ in range(top):
        pt.append(cv2.pyrDown(pt[-1]))
        pi.append(cv2.pyrDown(pi[-1]))
    w = warp.astype(np.float32).copy()
    rho = 0.0
    for lv in range(top, -1, -1):
        s = float(2**lv)
        wl = w.copy()
        wl[:, 2] /= s
        fine = lv == 0
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100 if fine else 40,
                    1e-7 if fine else 1e-4)
        try:
            rho, found = cv2.findTransformECC(pt[lv], pi[lv], wl, motion, criteria, None)
        except cv2.error as exc:
            raise NoComponentError(
                "component registration did not converge: the image does not show the "
                "reference's component") from exc
        w = np.array(found, dtype=np.float32)
        w[:, 2] *= s
    return float(rho), w.astype(np.float64)


def symmetry_centre(ref: np.ndarray) -> np.ndarray:
    """Centre (x, y) px of the reference component (see the module docstring, step 2)."""
    h, w = ref.shape
    c0 = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    turned = np.ascontiguousarray(ref[::-1, ::-1])
    centroid, _ = _gradient_stats(ref)
    start = np.eye(2, 3)
    start[:, 2] = 2.0 * (c0 - centroid)
    try:
        rho, warp = _ecc(ref, turned, start, cv2.MOTION_TRANSLATION)
    except NoComponentError:
        return centroid
    if rho < MIN_SYMMETRY:
        return centroid
    return c0 - 0.5 * warp[:, 2]


def register(image: np.ndarray, reference: np.ndarray) -> tuple[float, np.ndarray, float]:
    """(angle deg, d (2,) px, correlation) of ``image`` against ``reference`` (float32 2-D)."""
    img = np.ascontiguousarray(image, dtype=np.float32)
    ref = np.ascontiguousarray(reference, dtype=np.float32)
    _has_component(ref.astype(np.float64), "reference")
    _has_component(img.astype(np.float64), "image")
    centre = symmetry_centre(ref)
    c_ref, th_ref = _gradient_stats(ref)
    c_img, th_img = _gradient_stats(img)
    # gradient directions turn by -angle in math terms (y down): angle = th_ref - th_img
    a0 = float((th_ref - th_img + np.pi / 4) % (np.pi / 2) - np.pi / 4)
    rot = _rot(a0)
    d0 = c_img - (rot @ (c_ref - centre) + centre)
    start = np.zeros((2, 3))
    start[:, :2] = rot
    start[:, 2] = centre + d0 - rot @ centre
    rho, warp = _ecc(ref, img, start, cv2.MOTION_EUCLIDEAN)
    if rho < MIN_CORRELATION:
        raise NoComponentError(
            f"the image does not show the reference's component (correlation {rho:.2f} < "
            f"{MIN_CORRELATION})")
    a = float(np.arctan2(warp[0, 1], warp[0, 0]))
    d = warp[:, :2] @ centre + warp[:, 2] - centre
    return float(np.degrees(a)), d, rho


def _rot(a: float) -> np.ndarray:
    """Rotation by ``a`` rad counter-clockwise on screen (y down)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, s], [-s, c]])
