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
wafer down with its own offset, a few tenths of a mm). The teach frame is searched whole; the
taught die's measured position minus its nominal one is the wafer's coarse offset, and every
reference die after it is looked at with that offset applied (the teach die too, once more,
centred), so the reference dies fall inside ``[mapping] teach_search_radius_mm``.

The taught model and the map are kept in the journal folder, so a resume uses the same ones.
"""

from __future__ import annotations

import contextlib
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

__all__ = ["WaferMapRefusedError", "WaferMapper"]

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
        """The frame of ``cell`` with the head's x, y (mm) it was taken at (kept in ``frames``)."""
        if cell not in frames:
            x, y = self.ctx.job.wafer.position(*cell)
            image = self.look(x + self.coarse_mm[0], y + self.coarse_mm[1], "wafer_mapping")
            frames[cell] = (image, self.ctx.motion.position("x"), self.ctx.motion.position("y"))
        return frames[cell]

    def _teach(self, cells: list[tuple[int, int]], size_px: float
               ) -> tuple[DieModel, _Frames]:
        ctx, wafer = self.ctx, self.ctx.job.wafer
        frames: _Frames = {}
        model = self._recipe_model(size_px)
        if model is not None:
            return model, frames
        self.coarse_mm = (0.0, 0.0)
        for cell in cells:
            image, hx, hy = self._look_at(cell, frames)
            try:
                model = DieModel.teach(image, size_px)
                u, v, _ = square_pose(image, size_px)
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

    def _coarse_align(self, cell: tuple[int, int], u: float, v: float, hx: float, hy: float,
                      frames: _Frames) -> None:
        """Take the wafer's coarse offset from the taught die seen at pixel (u, v) with the head
        at (hx, hy); frames taken before it (at nominal positions) are dropped."""
        ctx = self.ctx
        mx, my = ctx.cal.top_point(u, v, hx, hy)
        nx, ny = ctx.job.wafer.position(*cell)
        self.coarse_mm = (mx - nx, my - ny)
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
        w, h = geo.top_image_size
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
                image, hx, hy = self._look_at(cell, frames)
                seen = model.locate(image, ((w - 1) / 2.0, (h - 1) / 2.0), radius_px)
                if seen is None:
                    tried[cell] = "not found"
                    stand_in(cell)
                    continue
                found[cell] = ctx.cal.top_point(seen.u, seen.v, hx, hy)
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
