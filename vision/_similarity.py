"""Gradient-direction similarity between a posed model and an image, and pose helpers.

A pose is ``(x, y, angle)``: the template origin at image point (x, y) (pixels of the level
the pose is expressed in) and a rotation ``angle`` in degrees, counter-clockwise on screen.
In image coordinates (y down), such a rotation multiplies the complex vector ``dx + i dy`` by
``exp(-i angle)``; this is exactly ``cv2.getRotationMatrix2D``'s matrix.

Similarity (Steger's normalised measure; it drives the eq. (9) fit, the coarse cuts and the
choice between rotation peaks, while the match score is the matched fraction of
:mod:`vision.match_score`): for model edge points with unit gradient ``m_k`` at offsets
``r_k`` from the origin,

    s = (1 / N) * sum_k  cos(angle between m_k rotated by the pose and the image gradient at
                              the posed point),

where image gradients weaker than a threshold count as 0. ``s`` is clipped to [0, 1]. With
``ignore_polarity`` the absolute value of the sum is used instead, so a globally
contrast-inverted object scores like the original; random clutter scores near 0 either way.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vision import edges


def rotor(angle_deg: np.ndarray | float) -> np.ndarray:
    """Complex factor ``exp(-i angle)`` rotating image vectors CCW on screen by ``angle_deg``."""
    return np.exp(-1j * np.deg2rad(angle_deg))


def wrap_deg(angle: np.ndarray | float) -> np.ndarray:
    """Angles wrapped into (-180, 180] degrees."""
    a = np.asarray(angle, dtype=np.float64)
    w = np.mod(a + 180.0, 360.0) - 180.0
    return np.where(w == -180.0, 180.0, w)


@dataclass(frozen=True)
class DirectionField:
    """Unit image gradient (nx, ny), zero where the gradient is weak; float32 (h, w).

    ``x0``, ``y0``: position of the field's pixel (0, 0) in the coordinates of the level.
    """

    nx: np.ndarray
    ny: np.ndarray
    x0: float = 0.0
    y0: float = 0.0

    @classmethod
    def from_gradient(
        cls,
        gx: np.ndarray,
        gy: np.ndarray,
        threshold: float,
        x0: float = 0.0,
        y0: float = 0.0,
        magnitude: np.ndarray | None = None,
    ) -> DirectionField:
        """Normalise gradients; magnitudes below ``threshold`` (grey levels/px) become 0.

        ``magnitude``: ``edges.magnitude(gx, gy)`` if the caller has it already.
        """
        mag = edges.magnitude(gx, gy) if magnitude is None else magnitude
        inv = np.zeros(mag.shape, np.float32)
        np.divide(np.float32(1.0), mag, out=inv, where=mag >= max(threshold, 1e-6))
        return cls(nx=cv2.multiply(gx, inv), ny=cv2.multiply(gy, inv), x0=x0, y0=y0)


def posed_points(rel: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Image points (P, N) complex of model offsets ``rel`` (N,) complex under ``poses`` (P, 3)."""
    c = poses[:, 0] + 1j * poses[:, 1]
    return c[:, None] + rel[None, :] * rotor(poses[:, 2])[:, None]


def _sampling_maps(
    field: DirectionField, rel: np.ndarray, poses: np.ndarray, c: np.ndarray, s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Field-pixel maps x, y (P, N) float32 of the posed points ``pose centre + rel * exp(-i a)``
    (``c``, ``s``: cos, sin of the poses' angles): x = c rx + s ry, y = -s rx + c ry.

    Written as outer products: a (2P, 2) @ (2, N) matrix product costs 4-7x as much in BLAS
    (inner dimension 2) on the machines measured.
    """
    rx, ry = rel.real.astype(np.float32), rel.imag.astype(np.float32)
    c32, s32 = c.astype(np.float32), s.astype(np.float32)
    mx = np.multiply.outer(c32, rx)
    mx += np.multiply.outer(s32, ry)
    mx += (poses[:, 0] - field.x0).astype(np.float32)[:, None]
    my = np.multiply.outer(c32, ry)
    my -= np.multiply.outer(s32, rx)
    my += (poses[:, 1] - field.y0).astype(np.float32)[:, None]
    return mx, my


def scores(
    field: DirectionField,
    rel: np.ndarray,
    unit: np.ndarray,
    poses: np.ndarray,
    ignore_polarity: bool = False,
) -> np.ndarray:
    """Similarity (P,) in [0, 1] of the model (``rel``, ``unit``: (N,) complex) at ``poses``.

    Computed as ``(cos a * sum(u . s) + sin a * sum(u x s)) / N`` with the image direction s
    sampled at the posed points: the rotation of the model gradients u is applied to the
    two sums, not to every point (float32 sampling maps; ``cv2.remap`` resolves 1/32 px).
    """
    if rel.size == 0:
        return np.zeros(len(poses))
    a = np.deg2rad(poses[:, 2])
    c, s = np.cos(a), np.sin(a)
    mx, my = _sampling_maps(field, rel, poses, c, s)
    sx = cv2.remap(field.nx, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                   borderValue=0.0)
    sy = cv2.remap(field.ny, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                   borderValue=0.0)
    ux = unit.real.astype(np.float32)
    uy = unit.imag.astype(np.float32)
    dot = (sx @ ux + sy @ uy).astype(np.float64)  # sum of u . s per pose
    cross = (sx @ uy - sy @ ux).astype(np.float64)  # sum of (uy sx - ux sy) per pose
    total = (c * dot + s * cross) / rel.size
    if ignore_polarity:
        total = np.abs(total)
    return np.clip(total, 0.0, 1.0)
