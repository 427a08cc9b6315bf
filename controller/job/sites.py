"""Substrate sites: which site the next die goes to, and indexing a new strip when one is full.

A strip index is journaled write-ahead (``index`` step): ``INDEX 1`` on the IO board, then
``INDEX_DONE`` within ``[cycle] index_timeout_s``; after a crash :meth:`Sites.resume_index`
asks the IO board instead of indexing again.
"""

from __future__ import annotations

from collections.abc import Callable

from controller.cycle import CycleError, SiteTarget
from controller.job.context import JobContext
from controller.job.recipe import SiteRef
from controller.journal import StepStatus
from controller.vocabulary import FaultClass


class NoSiteError(Exception):
    """No free site is left on the strips of the job."""


class Sites:
    """Site allocation for ``ctx``'s job; ``gate(step)`` runs before an index (Hold/Stop)."""

    def __init__(self, ctx: JobContext, gate: Callable[[str], None],
                 sleep: Callable[[float], None], clock: Callable[[], float]) -> None:
        self.ctx = ctx
        self._gate = gate
        self._sleep = sleep
        self._clock = clock
        self.strip = ctx.job.substrate.first_strip

    @staticmethod
    def target(ref: SiteRef) -> SiteTarget:
        return SiteTarget(ref.site_id, ref.strip, ref.index, ref.x_mm, ref.y_mm)

    def target_for(self, site_id: str) -> SiteTarget | None:
        sub = self.ctx.job.substrate
        for strip in sub.strip_numbers():
            for ref in sub.sites(strip):
                if ref.site_id == site_id:
                    return self.target(ref)
        return None

    def placeholder(self) -> SiteTarget:
        return SiteTarget("", self.strip, -1, *self.ctx.job.substrate.origin_mm)

    def next_site(self) -> SiteTarget:
        """The next free site, indexing a new strip when the one in place is full."""
        ctx, sub = self.ctx, self.ctx.job.substrate
        last = sub.first_strip + sub.strips - 1
        while True:
            used = ctx.journal.sites_used()
            if ctx.current_unit is not None and ctx.current_unit.site.site_id:
                used.add(ctx.current_unit.site.site_id)
            for ref in sub.sites(self.strip):
                if ref.site_id not in used:
                    return self.target(ref)
            if self.strip >= last:
                raise NoSiteError(f"every site of strips {sub.first_strip}..{last} is used")
            self.index_strip()

    def resume_index(self) -> None:
        """Count the strips indexed so far; finish an index a crash interrupted."""
        journal = self.ctx.journal
        self.strip = self.ctx.job.substrate.first_strip + len(journal.events("strip_indexed"))
        for s in journal.pending_steps():
            if s.step == "index":
                self.ctx.say("resume: a strip index was under way; asking the IO board")
                self._finish_index(s.step_id)

    def index_strip(self) -> None:
        self._gate("index")
        step = self.ctx.journal.begin_step(None, "index", {"from_strip": self.strip})
        self.ctx.station.io.start_index()
        self._finish_index(step)

    def _finish_index(self, step: int) -> None:
        ctx = self.ctx
        io = ctx.station.io
        limit = ctx.config.cycle.index_timeout_s
        deadline = self._clock() + ctx.machine_s(limit)
        while not io.index_done():
            if self._clock() > deadline:
                ctx.journal.end_step(step, StepStatus.FAILED, {"error": "INDEX_DONE not seen"})
                raise CycleError(FaultClass.INDEX, f"substrate index not done within {limit:g} s",
                                 "index", {"strip": self.strip})
            self._sleep(0.005)
        ctx.journal.end_step(step, StepStatus.DONE, {})
        self.strip += 1
        ctx.journal.record_event("strip_indexed", str(self.strip), {"strip": self.strip})
        ctx.say(f"strip {self.strip} in place")
