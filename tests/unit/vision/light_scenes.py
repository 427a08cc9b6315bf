"""Die models and scenes for the locator tests (exact area-coverage rendering).

A die is a list of (polygon about the die centre, grey level) layers. ``die_layers`` is a
~180 px die with pads, a logo block and a corner dot (unique angle over 360 degrees);
``symmetric_die_layers`` has four-fold symmetric pads and only one small dot breaking the
symmetry.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tests.support import scenes

Layers = list[tuple[np.ndarray, float]]
BACKGROUND = 40.0


def _rect(w: float, h: float, cx: float, cy: float) -> np.ndarray:
    return scenes.rectangle(w, h) + np.array([cx, cy])


def die_layers(size: float = 180.0) -> Layers:
    """Die body (level 170) with pads, an off-centre logo and a corner dot."""
    s = size / 180.0
    layers: Layers = [(scenes.rectangle(180 * s, 180 * s), 170.0)]
    for i in range(5):  # pads along the top and bottom edges
        cx = (-60 + 30 * i) * s
        layers.append((_rect(18 * s, 14 * s, cx, -72 * s), 230.0))
        layers.append((_rect(18 * s, 14 * s, cx, 72 * s), 230.0))
    for cy in (-25.0, 25.0):  # two pads on the left edge only
        layers.append((_rect(14 * s, 18 * s, -72 * s, cy * s), 230.0))
    layers.append((_rect(56 * s, 26 * s, 20 * s, 10 * s), 100.0))  # logo block
    layers.append((scenes.circle(8 * s, (55 * s, -40 * s), n=240), 240.0))  # mark
    return layers


def symmetric_die_layers(size: float = 180.0) -> Layers:
    """Four-fold symmetric die; one 5 px dot near a corner fixes the angle."""
    s = size / 180.0
    layers: Layers = [(scenes.rectangle(180 * s, 180 * s), 170.0)]
    for cx, cy in ((-60, -60), (60, -60), (60, 60), (-60, 60)):
        layers.append((_rect(30 * s, 30 * s, cx * s, cy * s), 225.0))
    layers.append((scenes.rectangle(50 * s, 50 * s), 110.0))
    layers.append((scenes.circle(5 * s, (-30 * s, -72 * s), n=180), 235.0))
    return layers


def posed(layers: Layers, x: float, y: float, angle: float) -> Layers:
    """Layers moved to pose (x, y, angle deg CCW on screen)."""
    return [(scenes.place(poly, x, y, angle), level) for poly, level in layers]


def template(layers: Layers, canvas: int = 220, blur: float = 0.8) -> np.ndarray:
    """The die at angle 0 centred on a ``canvas`` px square (origin = canvas centre)."""
    c = (canvas - 1) / 2.0
    img = scenes.render((canvas, canvas), posed(layers, c, c, 0.0), BACKGROUND)
    return scenes.to_uint8(scenes.blur(img, blur))


def scene(
    shape: tuple[int, int],
    dies: Sequence[tuple[float, float, float]],
    layers: Layers,
    *,
    blur: float = 0.8,
    noise: float = 0.0,
    gain: float = 1.0,
    gradient: float = 0.0,
    occluders: Sequence[tuple[np.ndarray, float]] = (),
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Render dies at poses (x, y, angle), then occluders, blur, light and noise; uint8."""
    all_layers: Layers = []
    for x, y, a in dies:
        all_layers.extend(posed(layers, x, y, a))
    all_layers.extend(occluders)
    img = scenes.render(shape, all_layers, BACKGROUND)
    img = scenes.blur(img, blur)
    img = scenes.light(img, gain, gradient)
    img = scenes.noise(img, noise, rng if rng is not None else np.random.default_rng(0))
    return scenes.to_uint8(img)


def angle_error(a: float, b: float) -> float:
    """|a - b| in degrees on the circle."""
    return abs((a - b + 180.0) % 360.0 - 180.0)
