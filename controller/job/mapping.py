"""Teach the die model and map the wafer from its reference dies, checked before any pick.

The recipe names reference dies; each has fall-backs (its inward neighbours,
:func:`~controller.job.wafer_map.choose_references`), so a missing reference die is replaced by
one of its own neighbours. The recipe's reference dies are all located first; a fall-back is
located only in place of its own reference die (so the map spans the wafer as the recipe meant,
not two neighbouring dies one pitch apart). The map (an affine fit,
:func:`~controller.job.wafer_map.fit_mapping`) must place every reference die it uses within
``[mapping] max_residual_mm`` of where the camera found it. When one does not, that die is set
aside and the next candidate is located instead (a die found at the wrong place is outvoted by
its neighbours); when the candidates run out the map is refused with
:class:`WaferMapRefusedError`, whose message names every reference die tried and its residual.
The job runner then holds the station: no die is picked from a map that does not fit.

With three or more reference dies wanted, the dies used must not all lie on one line (a row or
a column of the wafer): such a set fixes only one pitch vector, and the map would extrapolate
the other from the first two dies found (seed 11 of the simulator: R01C00 missing left R00C00,
R00C01, R00C07 and R00C06, a 3.8 deg error in the map and 49 dies written off as missing).
The next candidate is then located as well.

The teach die must be a good one: a model taught from an inked die carries its ink dot, so no
inked die would look inked against it (seed 20 of the simulator: R00C00 is inked, and it and
R00C05 were placed). The ink check is therefore run the other way round against the other
reference dies found (each as the good die, the taught die as the one checked); when most of
them flag the taught die, the model is taught from the next candidate instead.

Coarse alignment: a wafer is not always where the recipe's grid says (a magazine puts each
wafer down with its own offset, up to about a die pitch, and turned by a degree or two). The
teach frame is searched whole (:func:`teach_outline`): every square outline of the die's size
lying wholly inside the frame is a die of the grid, and the one taken for the teach cell is the
one nearest the frame centre whose choice puts no other outline of the frame outside the
wafer's rows and columns (an edge or corner cell has no die beyond it: with an offset beyond
half a pitch the die nearest the centre may be its inner neighbour, which this tells apart).
The taught die's measured position minus its nominal one is the wafer's coarse offset. Every
die after it is looked at where the dies found so far predict it (:func:`predict_position`:
the offset from one die, a similarity fit, i.e. offset, rotation and scale, from two or more),
so a turned wafer is followed as its dies are found. A reference die not found where predicted
is looked for once more after a stepping-stone die half-way towards it from the nearest die
found (its position corrects the rotation over the shorter distance), so the reference dies
fall inside ``[mapping] teach_search_radius_mm``.

The taught model and the map are kept in the journal folder, so a resume uses the same ones.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from controller.die_vision import DieModel, DieSighting, TeachError, square_pose, upright_crop
from controller.job.context import JobContext
from controller.job.wafer_map import (
    WaferMapping,
    WaferMappingError,
    choose_references,
    fit_mapping,
    reference_residuals,
)
from controller.journal import StepStatus

__all__ = ["WaferMapRefusedError", "WaferMapper", "predict_position", "teach_outline"]

#: frames taken while mapping: (row, col) -> (image, head x mm, head y mm when it was taken)
_Frames = dict[tuple[int, int], tuple[np.ndarray, float, float]]


class WaferMapRefusedError(Exception):
    """The wafer cannot be mapped from its reference dies (the message says why, per die)."""


class WaferMapper:
    """Teaches and maps for ``ctx``; ``look(x, y, what)`` puts the top camera over (x, y) mm
    and returns a frame (the head's position is read from ``ctx.motion`` afterwards)."""

    def __init__(self, ctx: JobContext, look: Callable[[float, float, str], np.ndarray]
                 ) -> None:
        self.ctx = ctx
        self.look = look
        #: the wafer's coarse offset (measured minus nominal, mm) found at the teach die
        self.coarse_mm: tuple[float, float] = (0.0, 0.0)
        #: dies found while mapping: (row, col) -> measured machine x, y (mm)
        self.anchors: dict[tuple[int, int], tuple[float, float]] = {}

    def restore(self) -> tuple[DieModel, WaferMapping] | None:
        """The model and map of this job from the journal folder (a resume), if any."""
        ctx, spec = self.ctx, self.ctx.job.die
        size_px = spec.size_mm[0] / ctx.config.geometry.top_pixel_mm
        event = [e for e in ctx.journal.events("wafer_mapped")
                 if e.ref == ctx.job.wafer.wafer_id]
        if not event:
            return None
        model = self._recipe_model(size_px)
        if model is None:
            image = cv2.imread(str(self.template_path), cv2.IMREAD_GRAYSCALE)
            if image is None:
                return None
            model = DieModel(image, size_px)
            bias = event[-1].data.get("die_bias")
            if bias is not None:
                model.bias = (float(bias[0]), float(bias[1]), float(bias[2]))
        return model, WaferMapping.from_dict(event[-1].data)

    @property
    def template_path(self) -> Path:
        return self.ctx.workdir / f"{self.ctx.job.job_id}-die-template.png"

    def _recipe_model(self, size_px: float) -> DieModel | None:
        spec = self.ctx.job.die
        if spec.template is None:
            return None
        image = cv2.imread(str(spec.template), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise WaferMapRefusedError(f"die.template: cannot read {spec.template}")
        return DieModel(image, size_px)

    def teach_and_map(self) -> tuple[DieModel, WaferMapping]:
        """Teach (unless the recipe names a template), locate the reference dies, fit and check
        the map; WaferMapRefusedError when it cannot be made."""
        ctx = self.ctx
        wafer, spec, geo = ctx.job.wafer, ctx.job.die, ctx.config.geometry
        size_px = spec.size_mm[0] / geo.top_pixel_mm
        wanted = len(wafer.reference_dies)
        candidates = choose_references(list(wafer.reference_dies), wafer.rows, wafer.cols)
        teach_cells = ([spec.teach] if spec.teach else []) + [c for c in candidates
                                                              if c != spec.teach]
        step = ctx.journal.begin_step(None, "wafer_mapping", {"references": candidates})
        try:
            model, frames = self._teach(teach_cells, size_px)
            mapping, residuals = self._map(model, candidates, frames, wanted, size_px)
        except WaferMapRefusedError as exc:
            ctx.journal.end_step(step, StepStatus.FAILED, {"error": str(exc)})
            raise
        ctx.workdir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(self.template_path), model.template)
        data = {**mapping.to_dict(), "reference_residuals_um": residuals}
        ctx.journal.end_step(step, StepStatus.DONE, data)
        ctx.journal.record_event("wafer_mapped", wafer.wafer_id,
                                 {**data, "die_bias": list(model.bias),
                                  "coarse_offset_mm": list(self.coarse_mm)})
        worst = max(residuals.values()) if residuals else 0.0
        ctx.say(f"wafer mapped from {mapping.references} reference dies, "
                f"residual {mapping.residual_mm * 1000:.1f} um (worst die {worst:.1f} um)")
        return model, mapping

    def _look_at(self, cell: tuple[int, int], frames: _Frames) -> tuple[np.ndarray, float, float]:
        """The frame of ``cell`` with the head's x, y (mm) it was taken at (kept in ``frames``),
        taken where the dies found so far predict the die."""
        if cell not in frames:
            if self.anchors:
                x, y = predict_position(self.ctx.job.wafer.position, self.anchors, cell)
            else:
                x, y = self.ctx.job.wafer.position(*cell)
                x, y = x + self.coarse_mm[0], y + self.coarse_mm[1]
            image = self.look(x, y, "wafer_mapping")
            frames[cell] = (image, self.ctx.motion.position("x"), self.ctx.motion.position("y"))
        return frames[cell]

    def _locate(self, model: DieModel, cell: tuple[int, int], frames: _Frames,
                radius_px: float) -> tuple[DieSighting, tuple[float, float]] | None:
        """Look for ``cell``'s die where it is predicted; found: the sighting and its machine
        x, y (mm), kept as an anchor of the prediction."""
        geo = self.ctx.config.geometry
        w, h = geo.top_image_size
        image, hx, hy = self._look_at(cell, frames)
        seen = model.locate(image, ((w - 1) / 2.0, (h - 1) / 2.0), radius_px)
        if seen is None:
            return None
        xy = self.ctx.cal.top_point(seen.u, seen.v, hx, hy)
        self.anchors[cell] = xy
        return seen, xy

    def _locate_stepping(self, model: DieModel, cell: tuple[int, int], frames: _Frames,
                         radius_px: float) -> tuple[DieSighting, tuple[float, float]] | None:
        """:meth:`_locate`; when not found there, once more after a stepping-stone die
        half-way from the nearest die found (which corrects the predicted rotation)."""
        got = self._locate(model, cell, frames, radius_px)
        if got is not None or not self.anchors:
            return got
        near = min(self.anchors, key=lambda a: (a[0] - cell[0]) ** 2 + (a[1] - cell[1]) ** 2)
        stone = ((near[0] + cell[0]) // 2, (near[1] + cell[1]) // 2)
        if stone in (near, cell) or stone in self.anchors:
            return None
        before = predict_position(self.ctx.job.wafer.position, self.anchors, cell)
        if self._locate(model, stone, frames, radius_px) is None:
            return None
        after = predict_position(self.ctx.job.wafer.position, self.anchors, cell)
        if math.hypot(after[0] - before[0], after[1] - before[1]) < 1e-4:
            return None  # the stepping stone changed nothing: looking again would not help
        self.ctx.say(f"wafer {self.ctx.job.wafer.wafer_id}: die {self.ctx.job.wafer.die_id(*cell)} "
                     f"not where predicted; looked again after die "
                     f"{self.ctx.job.wafer.die_id(*stone)} ({(after[0] - before[0]) * 1000:+.0f}, "
                     f"{(after[1] - before[1]) * 1000:+.0f} um)")
        del frames[cell]
        return self._locate(model, cell, frames, radius_px)

    def _teach(self, cells: list[tuple[int, int]], size_px: float
               ) -> tuple[DieModel, _Frames]:
        ctx, wafer = self.ctx, self.ctx.job.wafer
        frames: _Frames = {}
        model = self._recipe_model(size_px)
        if model is not None:
            return model, frames
        self.coarse_mm = (0.0, 0.0)
        self.anchors = {}
        for cell in cells:
            image, hx, hy = self._look_at(cell, frames)
            try:
                near = teach_outline(image, size_px, cell, self._grid_of(hx, hy, cell),
                                     wafer.rows, wafer.cols)
                model = DieModel.teach(image, size_px, near)
                u, v, _ = square_pose(image, size_px, near)
            except TeachError as exc:
                ctx.say(f"teach at die {wafer.die_id(*cell)}: {exc}")
                continue
            self._coarse_align(cell, u, v, hx, hy, frames)
            if self._taught_from_inked(model, cell, frames):
                ctx.say(f"teach at die {wafer.die_id(*cell)}: it has a dark blob the other "
                        "reference dies lack (inked): teaching from the next one")
                continue
            ctx.say(f"die model taught from {wafer.die_id(*cell)}")
            return model, frames
        raise WaferMapRefusedError("wafer mapping: no die outline found at any reference die "
                              f"({', '.join(wafer.die_id(*c) for c in cells)})")

    def _grid_of(self, hx: float, hy: float, cell: tuple[int, int]
                 ) -> Callable[[float, float], tuple[float, float]]:
        """Pixel (u, v) of a frame taken with the head at (hx, hy) -> its (row, col) offset
        from ``cell``'s nominal position, in pitches of the recipe's grid."""
        wafer = self.ctx.job.wafer
        origin = np.array(wafer.position(*cell))
        basis = np.column_stack([np.array(wafer.position(cell[0] + 1, cell[1])) - origin,
                                 np.array(wafer.position(cell[0], cell[1] + 1)) - origin])
        inverse = np.linalg.inv(basis)

        def grid(u: float, v: float) -> tuple[float, float]:
            d = np.array(self.ctx.cal.top_point(u, v, hx, hy)) - origin
            dr, dc = inverse @ d
            return float(dr), float(dc)

        return grid

    def _coarse_align(self, cell: tuple[int, int], u: float, v: float, hx: float, hy: float,
                      frames: _Frames) -> None:
        """Take the wafer's coarse offset from the taught die seen at pixel (u, v) with the head
        at (hx, hy); frames taken before it (at nominal positions) are dropped."""
        ctx = self.ctx
        mx, my = ctx.cal.top_point(u, v, hx, hy)
        nx, ny = ctx.job.wafer.position(*cell)
        self.coarse_mm = (mx - nx, my - ny)
        self.anchors = {cell: (mx, my)}
        frames.clear()
        ctx.say(f"wafer {ctx.job.wafer.wafer_id}: coarse offset "
                f"{self.coarse_mm[0] * 1000:+.0f}, {self.coarse_mm[1] * 1000:+.0f} um "
                f"at die {ctx.job.wafer.die_id(*cell)}")

    def _taught_from_inked(self, model: DieModel, cell: tuple[int, int], frames: _Frames
                           ) -> bool:
        """Whether the die ``model`` was just taught from looks inked: the ink check run the
        other way round (each other reference die as the good one, the taught die as the one
        checked) flags it against most of the other reference dies that are found."""
        geo = self.ctx.config.geometry
        w, h = geo.top_image_size
        centre = ((w - 1) / 2.0, (h - 1) / 2.0)
        radius_px = self.ctx.config.mapping.teach_search_radius_mm / geo.top_pixel_mm
        taught = model.locate(self._look_at(cell, frames)[0], centre, radius_px)
        if taught is None:
            return False
        size = model.template.shape[0]
        votes: list[bool] = []
        for other in self.ctx.job.wafer.reference_dies:
            if other == cell:
                continue
            image = self._look_at(other, frames)[0]
            seen = model.locate(image, centre, radius_px)
            if seen is None:
                continue
            probe = DieModel(upright_crop(image, seen.u, seen.v, seen.angle, size),
                             model.size_px, ink_delta=model.ink_delta,
                             ink_min_area_px=model.ink_min_area_px, matcher=model.matcher)
            votes.append(probe.is_inked(self._look_at(cell, frames)[0], taught.u, taught.v,
                                        taught.angle))
        return sum(votes) * 2 > len(votes)

    def _map(self, model: DieModel, candidates: list[tuple[int, int]],
             frames: _Frames, wanted: int, size_px: float
             ) -> tuple[WaferMapping, dict[str, float]]:
        ctx, wafer, geo = self.ctx, self.ctx.job.wafer, self.ctx.config.geometry
        limit_mm = ctx.config.mapping.max_residual_mm
        radius_px = ctx.config.mapping.teach_search_radius_mm / geo.top_pixel_mm
        found: dict[tuple[int, int], tuple[float, float]] = {}
        tried: dict[tuple[int, int], str] = {}  # die -> what became of it
        bias_samples: list[tuple[DieSighting, tuple[float, float, float]]] = []
        # the recipe's reference dies first; a fall-back only stands in for its own reference
        # die (moved to the front when that die is not found or set aside)
        queue = [c for c in candidates if c in wafer.reference_dies]
        queue += [c for c in candidates if c not in queue]

        def stand_in(cell: tuple[int, int]) -> None:
            for fallback in reversed(choose_references([cell], wafer.rows, wafer.cols)[1:]):
                if fallback in queue:
                    queue.remove(fallback)
                    queue.insert(0, fallback)

        mapping: WaferMapping | None = None
        while True:
            while queue and (len(found) < wanted or not _spans_plane(found, wanted)):
                cell = queue.pop(0)
                got = self._locate_stepping(model, cell, frames, radius_px)
                if got is None:
                    tried[cell] = "not found"
                    stand_in(cell)
                    continue
                seen, found[cell] = got
                image = self._look_at(cell, frames)[0]
                tried[cell] = "found"
                if not seen.inked:
                    with contextlib.suppress(TeachError):
                        bias_samples.append((seen, square_pose(image, size_px,
                                                               (seen.u, seen.v))))
            try:
                mapping = fit_mapping(found, wafer.position)
            except WaferMappingError as exc:
                raise WaferMapRefusedError(f"{exc}; tried {_describe(wafer, tried)}") from exc
            residuals = reference_residuals(mapping, found)
            worst = max(residuals, key=lambda c: residuals[c])
            enough = len(found) >= min(wanted, 3)
            if residuals[worst] <= limit_mm and enough and _spans_plane(found, wanted):
                break
            if residuals[worst] <= limit_mm and not enough:
                raise WaferMapRefusedError(
                    f"wafer {wafer.wafer_id}: only {len(found)} of {wanted} reference dies "
                    f"found (tried {_describe(wafer, tried)})")
            if residuals[worst] <= limit_mm:
                raise WaferMapRefusedError(
                    f"wafer {wafer.wafer_id}: the reference dies found lie on one line "
                    f"({', '.join(wafer.die_id(*c) for c in found)}), so they fix only one "
                    f"pitch vector of the map (tried {_describe(wafer, tried)}); check the "
                    "recipe's reference dies, then Unhold to map again")
            if len(found) > 1 and queue:
                tried[worst] = f"set aside, {residuals[worst] * 1000:.1f} um off the map"
                del found[worst]
                self.anchors.pop(worst, None)
                stand_in(worst)
                continue
            detail = ", ".join(f"{wafer.die_id(*c)} {r * 1000:.1f} um"
                               for c, r in sorted(residuals.items()))
            raise WaferMapRefusedError(
                f"wafer {wafer.wafer_id}: the reference dies do not fit one map within "
                f"{limit_mm * 1000:g} um (residuals: {detail}; tried {_describe(wafer, tried)}); "
                "check the wafer's position and the recipe's reference dies, then Unhold to "
                "map again")
        model.set_bias(bias_samples)
        return mapping, {wafer.die_id(*c): round(r * 1000.0, 2) for c, r in residuals.items()}


def _spans_plane(found: Mapping[tuple[int, int], Any], wanted: int) -> bool:
    """Whether the (row, col) cells of ``found`` fix both pitch vectors of an affine map
    (not all on one line); always true when fewer than three reference dies are wanted."""
    if wanted < 3:
        return True
    cells = np.array(list(found), dtype=np.float64).reshape(-1, 2)
    return len(cells) >= 3 and int(np.linalg.matrix_rank(np.c_[cells, np.ones(len(cells))])) == 3


def _describe(wafer: Any, tried: dict[tuple[int, int], str]) -> str:
    return ", ".join(f"{wafer.die_id(*c)} {what}" for c, what in tried.items()) or "none"


def predict_position(position: Callable[[int, int], tuple[float, float]],
                     anchors: Mapping[tuple[int, int], tuple[float, float]],
                     cell: tuple[int, int]) -> tuple[float, float]:
    """Machine x, y (mm) of ``cell`` predicted from the dies found (``anchors``: cell ->
    measured x, y) and the recipe's grid ``position(row, col)``: one die gives the offset, two
    or more a least-squares similarity (offset, rotation, scale) of nominal onto measured."""
    if not anchors:
        raise ValueError("predict_position needs at least one die found")
    cells = list(anchors)
    nominal = np.array([complex(*position(*c)) for c in cells])
    measured = np.array([complex(*anchors[c]) for c in cells])
    target = complex(*position(*cell))
    if len(cells) == 1:
        z = target + (measured[0] - nominal[0])
    else:
        n0, m0 = nominal.mean(), measured.mean()
        dn, dm = nominal - n0, measured - m0
        a = complex(np.vdot(dn, dm) / np.vdot(dn, dn))  # sum(conj(dn) dm) / sum(|dn|^2)
        z = m0 + a * (target - n0)
    return float(z.real), float(z.imag)


def _outlines(image: np.ndarray, size_px: float) -> list[tuple[float, float]]:
    """Centroids (u, v) px of the square outlines of about ``size_px`` (area within -44 % /
    +56 %, as :func:`square_pose`) lying wholly inside the frame, either polarity."""
    img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    img = np.clip(img, 0, 255).astype(np.uint8)
    h, w = img.shape
    blurred = cv2.GaussianBlur(img, (5, 5), 1.0)
    _, binary = cv2.threshold(blurred, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    want = size_px * size_px
    out: list[tuple[float, float]] = []
    for mask in (binary, 255 - binary):
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        for contour in contours:
            area = cv2.contourArea(contour)
            x, y, bw, bh = cv2.boundingRect(contour)
            if not 0.56 * want <= area <= 1.56 * want:
                continue
            if x <= 1 or y <= 1 or x + bw >= w - 1 or y + bh >= h - 1:
                continue  # cut by the frame's edge: its centroid is not the die's
            m = cv2.moments(contour)
            out.append((m["m10"] / m["m00"], m["m01"] / m["m00"]))
    return out


def teach_outline(image: np.ndarray, size_px: float, cell: tuple[int, int],
                  grid: Callable[[float, float], tuple[float, float]],
                  rows: int | None = None, cols: int | None = None) -> tuple[float, float]:
    """Pixel (u, v) of the outline to teach ``cell``'s die from, the frame searched whole.

    ``grid(u, v)``: a pixel's (row, col) offset from the cell's nominal position in pitches.
    Taking outline *i* for the cell implies every other outline *j* sits at the cell plus the
    rounded grid difference of j and i; a choice that puts one outside rows x cols (when
    given; ``grid``'s wafer otherwise unbounded) is wrong: the die nearest the frame centre may
    be the inner neighbour of an edge cell when the wafer lies more than half a pitch off.
    The nearest consistent outline is returned; TeachError when there is none."""
    h, w = image.shape[:2]
    centre = ((w - 1) / 2.0, (h - 1) / 2.0)
    found = _outlines(image, size_px)
    if not found:
        raise TeachError(f"no square die outline of about {size_px:.0f} px wholly inside the "
                         "frame")
    at = [grid(u, v) for u, v in found]
    order = sorted(range(len(found)), key=lambda i: math.hypot(found[i][0] - centre[0],
                                                               found[i][1] - centre[1]))
    for i in order:
        consistent = True
        for j in range(len(found)):
            r = cell[0] + round(at[j][0] - at[i][0])
            c = cell[1] + round(at[j][1] - at[i][1])
            if r < 0 or c < 0 or (rows is not None and r >= rows) or (
                    cols is not None and c >= cols):
                consistent = False
                break
        if consistent:
            return found[i]
    raise TeachError(f"{len(found)} die outlines in the frame, none of them can be die "
                     f"R{cell[0]:02d}C{cell[1]:02d} (each puts another die off the wafer)")
