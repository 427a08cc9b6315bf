"""The result of a template search: one located instance of the model."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Match:
    """One found instance of a model in an image.

    ``x``, ``y``: where the template origin lies in the image, pixels (pixel (0, 0)'s centre
    is (0.0, 0.0), x right, y down). ``angle``: rotation of the instance relative to the
    template, degrees counter-clockwise on screen (as ``cv2.getRotationMatrix2D``), in
    (-180, 180]. ``score``: normalised gradient-direction similarity in [0, 1].

    Diagnostics: ``votes`` is the height of the position-accumulator peak the instance came
    from (fuzzy votes, arbitrary units); ``residual`` is the RMS grey-level residual of the
    final sub-pixel alignment (NaN when that stage did not run); ``level`` is the pyramid level
    the voting ran on (0 = full resolution).
    """

    x: float
    y: float
    angle: float
    score: float
    votes: float = 0.0
    residual: float = float("nan")
    level: int = 0
