"""Closed-loop post-place feedback: the systematic part of the verify step's offsets, corrected.

The verify step measures each placed die against its site's cross with the top camera (dx, dy
in um, dtheta in deg; :attr:`controller.cycle.model.UnitState.post_place`). What stays the same
from die to die (a place bias growing with Z speed, the camera-to-nozzle offset drifting with
temperature, the up-looking camera's own drift) shows as the mean of those offsets.
:class:`PlaceFeedback` keeps an exponentially weighted moving average per axis of what each
offset *would have been without the correction applied to that die* (the offset minus that
correction; the first ``1 / alpha`` of them averaged evenly) and returns the next
correction: minus that average, each axis bounded by ``max_um`` / ``max_deg`` (a larger
estimate is clipped, never followed blindly). The correction is added to the place target,
so a die lands at target + correction + bias and its offset minus the correction it got is
the bias.

The same offsets feed an x̄ chart per axis (:class:`XbarChart`): subgroups of ``subgroup``
consecutive offsets; the centre line is the target 0; sigma of a subgroup mean comes from the
first ``baseline`` subgroups: the larger of the within-subgroup estimate (s̄ / c4 / sqrt(n))
and the spread of those subgroups' means (a slowly wandering mean would otherwise signal).
The Western Electric rules (Western Electric Statistical Quality Control Handbook, 1956;
the four zone rules):

1. one point beyond 3 sigma;
2. two of three consecutive points beyond 2 sigma, on the same side;
3. four of five consecutive points beyond 1 sigma, on the same side;
4. eight consecutive points on the same side of the centre line.

A signal (:class:`SpcSignal`) names the axis and the rule; the job runner holds the station
with it.

A drift update corrects the model for the drift since the previous update; the estimate holds
only the part of that drift the offsets observed since then had seen. With the drift taken as
linear in time between updates, that part is the drift times the estimate's weighted mean age
of those offsets over the time between the updates (:meth:`PlaceFeedback.model_moved`). After
a long stop with no die placed (a supply wait) almost none of it: moving the estimate by the
whole update had placed the dies after each wait 2-6 um off, and held the station on the SPC
chart (500-unit run, issue 11). Units: um for x and y, deg for theta; an injected clock (any
seconds: only ratios of times are used), no I/O.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

AXES: tuple[str, ...] = ("x", "y", "theta")

RULES: dict[int, str] = {
    1: "one point beyond 3 sigma",
    2: "two of three points beyond 2 sigma on one side",
    3: "four of five points beyond 1 sigma on one side",
    4: "eight points in a row on one side of the centre line",
}


@dataclass(frozen=True)
class SpcSignal:
    """An out-of-control x̄ point: ``axis``, Western Electric ``rule`` (1..4), the subgroup
    mean and the chart's sigma (um, or deg for theta)."""

    axis: str
    rule: int
    mean: float
    sigma: float
    subgroup: int

    def message(self) -> str:
        unit = "deg" if self.axis == "theta" else "um"
        return (f"SPC: post-place {self.axis} out of control, Western Electric rule "
                f"{self.rule} ({RULES[self.rule]}): subgroup {self.subgroup} mean "
                f"{self.mean:+.3g} {unit}, sigma of the mean {self.sigma:.3g} {unit}")


def _c4(n: int) -> float:
    """Bias correction of the sample standard deviation for ``n`` normal samples."""
    return math.sqrt(2.0 / (n - 1)) * math.exp(math.lgamma(n / 2.0) - math.lgamma((n - 1) / 2.0))


@dataclass
class XbarChart:
    """x̄ chart of one axis; :meth:`add` one offset, returns a signal when a point breaks a rule."""

    axis: str
    subgroup: int = 5
    baseline: int = 5
    rules: tuple[int, ...] = (1, 2, 3, 4)
    means: list[float] = field(default_factory=list)
    sigma: float | None = None
    _current: list[float] = field(default_factory=list)
    _spreads: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.subgroup < 2:
            raise ValueError(f"subgroup must be >= 2, got {self.subgroup}")
        if self.baseline < 1:
            raise ValueError(f"baseline must be >= 1, got {self.baseline}")
        bad = [r for r in self.rules if r not in RULES]
        if bad:
            raise ValueError(f"rules: {bad} are not Western Electric rules 1..4")

    def add(self, value: float) -> SpcSignal | None:
        self._current.append(float(value))
        if len(self._current) < self.subgroup:
            return None
        group, self._current = self._current, []
        n = len(group)
        mean = sum(group) / n
        self.means.append(mean)
        if self.sigma is None:
            self._spreads.append(math.sqrt(sum((v - mean) ** 2 for v in group) / (n - 1)))
            if len(self._spreads) < self.baseline:
                return None
            s_bar = sum(self._spreads) / len(self._spreads)
            within = s_bar / _c4(n) / math.sqrt(n)
            m = sum(self.means) / len(self.means)
            between = (math.sqrt(sum((v - m) ** 2 for v in self.means) / (len(self.means) - 1))
                       if len(self.means) > 1 else 0.0)
            # the larger: a process whose mean wanders slowly (drift the feedback follows)
            # has subgroup means spread wider than the within-subgroup spread says, and
            # would otherwise signal on that wander alone
            self.sigma = max(within, between, 1e-12)
            return None
        rule = broken_rule([m / self.sigma for m in self.means[self.baseline:]], self.rules)
        if rule is None:
            return None
        return SpcSignal(self.axis, rule, mean, self.sigma, len(self.means))

    def restart(self) -> None:
        """Start the chart's run rules over (after the signal was dealt with); sigma is kept."""
        self.means = self.means[:self.baseline]
        self._current = []


def broken_rule(z: Sequence[float], rules: Iterable[int] = (1, 2, 3, 4)) -> int | None:
    """The first Western Electric rule the last point of ``z`` (points in sigma units about
    the centre line) breaks, or None."""
    wanted = set(rules)
    if not z:
        return None

    def same_side(points: Sequence[float], beyond: float, need: int) -> bool:
        return (sum(p > beyond for p in points) >= need
                or sum(p < -beyond for p in points) >= need)

    last = z[-1]
    if 1 in wanted and abs(last) > 3.0:
        return 1
    if 2 in wanted and abs(last) > 2.0 and same_side(z[-3:], 2.0, 2):
        return 2
    if 3 in wanted and abs(last) > 1.0 and same_side(z[-5:], 1.0, 4):
        return 3
    if 4 in wanted and len(z) >= 8 and same_side(z[-8:], 0.0, 8):
        return 4
    return None


@dataclass
class PlaceFeedback:
    """EWMA per axis of the uncorrected post-place offset; the bounded correction against it.

    ``alpha`` (0, 1] is the EWMA weight of the newest offset once ``1 / alpha`` offsets are in
    (before that they are averaged evenly: the weight of the n-th is ``max(alpha, 1 / n)``);
    ``max_um`` / ``max_deg`` bound the correction per axis. ``enabled`` False keeps the SPC
    charts but corrects nothing.
    """

    alpha: float = 0.2
    max_um: float = 10.0
    max_deg: float = 0.1
    enabled: bool = True
    charts: dict[str, XbarChart] = field(default_factory=dict)
    estimate: dict[str, float] = field(default_factory=dict)
    count: int = 0
    #: SPC signals not yet dealt with (the job runner takes them with :meth:`take_signals`)
    signals: list[SpcSignal] = field(default_factory=list)
    clock: Callable[[], float] = time.monotonic
    #: when the model last moved (or the feedback started), and the estimate's weighted mean
    #: of its offsets' times after that (s; the weights are the estimate's own)
    _since: float = field(default=math.nan, repr=False)
    _age: float = field(default=0.0, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if self.max_um < 0 or self.max_deg < 0:
            raise ValueError("max_um and max_deg must be >= 0")
        if math.isnan(self._since):
            self._since = self.clock()

    def correction(self) -> tuple[float, float, float]:
        """Correction (dx um, dy um, dtheta deg) to add to the next place target."""
        if not self.enabled or not self.estimate:
            return (0.0, 0.0, 0.0)

        def bound(value: float, limit: float) -> float:
            return max(-limit, min(limit, -value))

        return (bound(self.estimate["x"], self.max_um), bound(self.estimate["y"], self.max_um),
                bound(self.estimate["theta"], self.max_deg))

    def observe(self, offset: tuple[float, float, float],
                applied: tuple[float, float, float]) -> SpcSignal | None:
        """One verify offset (dx um, dy um, dtheta deg) of a die placed with correction
        ``applied``; updates the estimate and the charts, returns an SPC signal if any."""
        # the die landed at target + applied + bias: the bias is the offset minus the correction
        raw = {a: float(o) - float(c) for a, o, c in zip(AXES, offset, applied, strict=True)}
        if not all(math.isfinite(v) for v in raw.values()):
            raise ValueError(f"post-place offset must be finite, got {offset} / {applied}")
        # the first offsets are averaged evenly (weight 1/n), then the EWMA's weight: one die's
        # noise would otherwise stay in the estimate for 1/alpha dies
        gain = max(self.alpha, 1.0 / (self.count + 1))
        age = max(0.0, self.clock() - self._since)
        if not self.estimate:
            self.estimate = dict(raw)
            self._age = age
        else:
            for a in AXES:
                self.estimate[a] += gain * (raw[a] - self.estimate[a])
            self._age += gain * (age - self._age)
        self.count += 1
        signal = None
        for a, value in zip(AXES, offset, strict=True):
            chart = self.charts.get(a)
            if chart is not None:
                found = chart.add(float(value))
                signal = signal or found
        if signal is not None:
            self.signals.append(signal)
        return signal

    def model_moved(self, dx_um: float, dy_um: float) -> tuple[float, float]:
        """The station's model changed (a drift update) so that every die now lands
        (``dx_um``, ``dy_um``) further than it did; returns how far the estimate moved (um).

        The estimate had followed the part of the drift its offsets since the last update had
        seen: drift taken as linear in time, the update times the estimate's weighted mean age
        of those offsets over the time since that update. That part moves at once (left
        alone, it would be corrected a second time until new offsets had pulled it back); the
        rest (drift while nothing was placed) the estimate never had."""
        if not (math.isfinite(dx_um) and math.isfinite(dy_um)):
            raise ValueError(f"model shift must be finite, got {dx_um}, {dy_um}")
        now = self.clock()
        span = now - self._since
        seen = 1.0 if span <= 0.0 else min(1.0, max(0.0, self._age / span))
        moved = (0.0, 0.0)
        if self.estimate:
            moved = (seen * float(dx_um), seen * float(dy_um))
            self.estimate["x"] += moved[0]
            self.estimate["y"] += moved[1]
        self._since, self._age = now, 0.0
        return moved

    def take_signals(self) -> list[SpcSignal]:
        """The signals since the last call; the charts' run rules start over after one."""
        out, self.signals = self.signals, []
        if out:
            for chart in self.charts.values():
                chart.restart()
        return out

    def to_dict(self) -> dict[str, object]:
        return {"estimate": dict(self.estimate), "correction": list(self.correction()),
                "count": self.count}


def make_feedback(alpha: float, max_um: float, max_deg: float, enabled: bool, spc: bool,
                  subgroup: int, baseline: int, rules: Sequence[int],
                  clock: Callable[[], float] = time.monotonic) -> PlaceFeedback:
    """A :class:`PlaceFeedback` with an x̄ chart per axis when ``spc`` is on."""
    charts = ({a: XbarChart(a, subgroup, baseline, tuple(rules)) for a in AXES} if spc else {})
    return PlaceFeedback(alpha, max_um, max_deg, enabled, charts, clock=clock)
