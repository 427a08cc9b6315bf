"""The corpus's component and mark library: shapes in their own frame, with exact truth.

Every design is a list of layers ``(shape, grey)`` about the part's origin (its centre of
symmetry), painted in order; shapes are convex polygons (N, 2) px or :class:`Disc` (see
:mod:`benchmarks.corpus.optics`). Placing a design at (x, y, angle) moves its origin there and
turns it counter-clockwise on screen by ``angle`` degrees (``cv2.getRotationMatrix2D``'s
sense), so the truth of a placed part is exactly its pose.

Components (:func:`components`):

* QFP/TQFP, pitch 0.4 / 0.5 / 0.65 / 0.8 mm, drawn at 3 ... 12 px lead width, four polarity
  schemes (leads brighter or darker than the body, body darker or brighter than the
  background), gull-wing leads as a shoulder and a brighter/darker foot;
* SOIC (two rows), QFN (flush pads and an exposed pad), a BGA-like ball grid (discs);
* bare dies: bond pads, fine texture (a seeded grid of small blocks), plain.

Marks (:func:`marks`): plus-sign, cross in a square frame, L-mark, circle; bright or dark,
thin (3 px) or thick (10 px) strokes, with or without a surrounding square frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from benchmarks.corpus.optics import Disc, Layer, Shape


def rect(width: float, height: float, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    """Corners (4, 2) of an axis-aligned width x height rectangle centred on (cx, cy)."""
    w, h = width / 2.0, height / 2.0
    return np.array([[cx - w, cy - h], [cx + w, cy - h], [cx + w, cy + h], [cx - w, cy + h]])


def rotation(angle_deg: float) -> np.ndarray:
    """2x2 matrix turning (dx, dy) counter-clockwise on screen (y down) by ``angle_deg``."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, s], [-s, c]])


def place_shape(shape: Shape, x: float, y: float, angle_deg: float) -> Shape:
    """``shape`` (about its origin) moved to pose (x, y, angle)."""
    rot = rotation(angle_deg)
    if isinstance(shape, Disc):
        c = rot @ np.array([shape.cx, shape.cy]) + (x, y)
        return Disc(float(c[0]), float(c[1]), shape.r)
    return np.asarray(shape, dtype=np.float64) @ rot.T + np.array([x, y])


def place(layers: Sequence[Layer], x: float, y: float, angle_deg: float) -> list[Layer]:
    """Every layer moved to pose (x, y, angle)."""
    return [(place_shape(s, x, y, angle_deg), g) for s, g in layers]


@dataclass(frozen=True)
class Design:
    """A part or mark: layers about its origin, its background grey, size and metadata.

    ``extent``: half-size (px) of its bounding square (for choosing a frame size);
    ``lead_width``: smallest feature width, px (leads, strokes); ``period``: rotational
    symmetry, deg (90 for a square part or a plus, 360 when unique).
    """

    name: str
    family: str
    layers: list[Layer]
    background: float
    extent: float
    lead_width: float
    period: float = 90.0
    tags: dict[str, str] = field(default_factory=dict)


#: (background, body, lead) greys of the four polarity schemes
POLARITIES: dict[str, tuple[float, float, float]] = {
    "leads>body<bg": (150.0, 45.0, 225.0),
    "leads>body>bg": (25.0, 110.0, 215.0),
    "leads<body<bg": (230.0, 160.0, 60.0),
    "leads<body>bg": (30.0, 205.0, 110.0),
}


def _leads_on_side(
    n: int, pitch: float, width: float, length: float, half_body: float, foot: float,
    lead_grey: float, foot_grey: float,
) -> list[Layer]:
    """Leads along the body's +x side (rotate for the others): shoulder then foot."""
    out: list[Layer] = []
    y0 = -(n - 1) / 2.0 * pitch
    for i in range(n):
        y = y0 + i * pitch
        sh = length - foot
        out.append((rect(sh, width, half_body + sh / 2.0, y), lead_grey))
        out.append((rect(foot, width, half_body + sh + foot / 2.0, y), foot_grey))
    return out


def _turn(layers: Sequence[Layer], quarter: int) -> list[Layer]:
    return place(layers, 0.0, 0.0, 90.0 * quarter)


def qfp(pitch_mm: float, lead_px: float, polarity: str, max_half: float = 170.0) -> Design:
    """QFP/TQFP: lead width 0.45 pitch, drawn ``lead_px`` wide; four sides of leads."""
    bg, body, lead = POLARITIES[polarity]
    scale = lead_px / (0.45 * pitch_mm)  # px per mm
    pitch = pitch_mm * scale
    length = 1.0 * scale  # lead length out of the body
    n = int(np.clip((2 * (max_half - length) / pitch) - 3, 4, 16))
    half_body = ((n + 1) * pitch) / 2.0
    foot_grey = lead + (20.0 if lead > body else -20.0)
    side = _leads_on_side(n, pitch, lead_px, length, half_body, 0.6 * length, lead, foot_grey)
    layers: list[Layer] = [(rect(2 * half_body, 2 * half_body), body)]
    for q in range(4):
        layers += _turn(side, q)
    name = f"QFP p{pitch_mm} w{lead_px:g} {polarity}"
    return Design(name, "QFP", layers, bg, half_body + length, lead_px, 90.0,
                  {"polarity": polarity})


def soic(lead_px: float, polarity: str) -> Design:
    """SOIC: pitch 1.27 mm, lead 0.42 mm drawn ``lead_px`` wide, leads on two long sides."""
    bg, body, lead = POLARITIES[polarity]
    scale = lead_px / 0.42
    pitch, length = 1.27 * scale, 1.0 * scale
    n = int(np.clip(260.0 / pitch, 3, 8))
    half_long = (n * pitch) / 2.0
    half_short = 0.6 * half_long
    foot_grey = lead + (20.0 if lead > body else -20.0)
    layers: list[Layer] = [(rect(2 * half_short, 2 * half_long), body)]
    side = _leads_on_side(n, pitch, lead_px, length, half_short, 0.6 * length, lead, foot_grey)
    layers += side + _turn(side, 2)
    return Design(f"SOIC w{lead_px:g} {polarity}", "SOIC", layers, bg, half_long + length,
                  lead_px, 180.0, {"polarity": polarity})


def qfn(pad_px: float, polarity: str) -> Design:
    """QFN: pitch 0.5 mm, pads 0.25 mm drawn ``pad_px`` wide, flush with the body edge, and
    an exposed centre pad."""
    bg, body, lead = POLARITIES[polarity]
    scale = pad_px / 0.25
    pitch, pad_len = 0.5 * scale, 0.4 * scale
    n = int(np.clip(240.0 / pitch - 2, 4, 12))
    half_body = (n + 1) * pitch / 2.0
    layers: list[Layer] = [(rect(2 * half_body, 2 * half_body), body)]
    y0 = -(n - 1) / 2.0 * pitch
    side = [(rect(pad_len, pad_px, half_body - pad_len / 2.0, y0 + i * pitch), lead)
            for i in range(n)]
    for q in range(4):
        layers += _turn(side, q)
    layers.append((rect(1.1 * half_body, 1.1 * half_body), lead))
    return Design(f"QFN w{pad_px:g} {polarity}", "QFN", layers, bg, half_body, pad_px, 90.0,
                  {"polarity": polarity})


def bga(ball_px: float, polarity: str) -> Design:
    """BGA-like: a square substrate with an n x n grid of balls ``ball_px`` in diameter."""
    bg, body, lead = POLARITIES[polarity]
    pitch = 2.0 * ball_px
    n = int(np.clip(220.0 / pitch, 4, 12))
    half_body = (n + 1) * pitch / 2.0
    layers: list[Layer] = [(rect(2 * half_body, 2 * half_body), body)]
    c0 = -(n - 1) / 2.0 * pitch
    for i in range(n):
        for j in range(n):
            layers.append((Disc(c0 + i * pitch, c0 + j * pitch, ball_px / 2.0), lead))
    return Design(f"BGA d{ball_px:g} {polarity}", "BGA", layers, bg, half_body, ball_px, 90.0,
                  {"polarity": polarity})


def bare_die(kind: str, polarity: str, half: float = 110.0) -> Design:
    """Bare die: ``kind`` "bond_pads" (pads round the rim), "texture" (seeded fine blocks) or
    "plain"."""
    bg, body, lead = POLARITIES[polarity]
    layers: list[Layer] = [(rect(2 * half, 2 * half), body)]
    if kind == "bond_pads":
        n, pad = 9, 10.0
        pitch = (2 * half - 40.0) / (n - 1)
        side = [(rect(pad, pad, half - 12.0, -half + 20.0 + i * pitch), lead) for i in range(n)]
        for q in range(4):
            layers += _turn(side, q)
    elif kind == "texture":
        rng = np.random.default_rng(4242)  # part of the design, not an evaluation seed
        cell = 6.0
        k = int((2 * half - 30.0) // cell)
        base = -(k - 1) / 2.0 * cell
        for i in range(k):
            for j in range(k):
                if rng.random() < 0.35:
                    g = body + (lead - body) * rng.uniform(0.2, 0.5)
                    layers.append((rect(cell * 0.6, cell * 0.6, base + i * cell,
                                        base + j * cell), float(g)))
    elif kind != "plain":
        raise ValueError(f"unknown bare die kind {kind!r}")
    return Design(f"die {kind} {polarity}", "die", layers, bg, half, 10.0, 90.0,
                  {"polarity": polarity})


def components() -> list[Design]:
    """The whole component library (deterministic)."""
    out: list[Design] = []
    widths = (3.0, 4.0, 6.0, 8.0, 12.0)
    pitches = (0.4, 0.5, 0.65, 0.8)
    pols = list(POLARITIES)
    for i, w in enumerate(widths):
        for j, p in enumerate(pitches):
            out.append(qfp(p, w, pols[(i + j) % 4]))
    for i, pol in enumerate(pols):
        out.append(soic((4.0, 8.0)[i % 2], pol))
        out.append(qfn((4.0, 6.0)[i % 2], pol))
        out.append(bga((6.0, 10.0)[i % 2], pol))
        out.append(bare_die(("bond_pads", "texture", "plain", "bond_pads")[i], pol))
    return out


def _bars(kind: str, arm: float, stroke: float) -> list[np.ndarray]:
    if kind == "plus":
        return [rect(2 * arm, stroke), rect(stroke, 2 * arm)]
    if kind == "L":  # corner at the origin, arms along +x and +y (outer edges through 0)
        return [rect(arm, stroke, arm / 2.0, stroke / 2.0),
                rect(stroke, arm, stroke / 2.0, arm / 2.0)]
    raise ValueError(kind)


def mark(kind: str, bright: bool, stroke: float, framed: bool, arm: float = 36.0) -> Design:
    """A fiducial: ``kind`` "plus", "L" or "circle"; ``bright`` on dark or dark on bright;
    ``stroke`` px; ``framed`` adds a square frame (stroke 2 px) round it.

    Truth: the plus's centre, the L's outer corner, the circle's centre, all at the origin.
    """
    fg, bg = (210.0, 40.0) if bright else (45.0, 200.0)
    layers: list[Layer] = []
    if kind == "circle":
        layers.append((Disc(0.0, 0.0, arm / 2.0), fg))
        period = 360.0
    else:
        layers += [(b, fg) for b in _bars(kind, arm, stroke)]
        period = 90.0 if kind == "plus" else 360.0
    extent = arm + 14.0
    if framed:
        f = arm + 10.0
        cx = 0.0 if kind != "L" else arm / 2.0
        t = 2.0
        layers += [(rect(2 * f, t, cx, cx - f), fg), (rect(2 * f, t, cx, cx + f), fg),
                   (rect(t, 2 * f, cx - f, cx), fg), (rect(t, 2 * f, cx + f, cx), fg)]
        extent = f + 6.0 + abs(cx)
    name = f"{kind} {'bright' if bright else 'dark'} s{stroke:g}{' framed' if framed else ''}"
    return Design(name, kind, layers, bg, extent, stroke, period,
                  {"bright": str(bright), "framed": str(framed)})


def marks() -> list[Design]:
    """The mark library: every kind x polarity x stroke (3, 10 px) x frame."""
    out = []
    for kind in ("plus", "L", "circle"):
        for bright in (True, False):
            for stroke in ((3.0, 10.0) if kind != "circle" else (0.0,)):
                for framed in (False, True):
                    out.append(mark(kind, bright, stroke, framed))
    return out
