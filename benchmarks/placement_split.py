"""Split each placed die's x / y error against the simulator's truth into where it arose.

Reads one row of a ``benchmarks.e2e`` output (``DIR/<row>/truth.json`` and
``journal.sqlite``). Per placed unit, in um along x and y:

- ``site``: the place target minus the site's true position minus the feedback correction the
  unit got: the site's cross as located, through the calibration;
- ``correction``: the post-place feedback's correction, rebuilt from the journal's verify
  offsets with the feedback's own rule (the first ``1 / alpha`` averaged evenly, then the
  EWMA weight ``--alpha``; each verify feeds the next unit, a
  drift update applied after a unit moves the estimate by the part of the drift it had seen,
  :meth:`controller.job.feedback.PlaceFeedback.model_moved`, as journaled with the update,
  before that unit's deferred verify is taken in), so this is close, not exact;
- ``before release``: where the die was when it was let go (its landed pose minus the place
  slip the truth drew) minus the place target: the die on the nozzle, the motion, the drift;
- ``slip``: the place slip the truth drew;
- ``total``: landed minus the site's true position;
- ``verify − truth``: the verify step's measured offset minus the true one.

And per placed unit in degrees (:func:`split_theta`; exact, from the journal, nothing rebuilt):

- ``site``: the site's cross angle as located minus its true angle;
- ``correction``: the feedback's θ correction the unit got (the commanded place angle minus
  the located site angle plus the die's measured angle on the nozzle);
- ``nozzle and theta``: the die's angle before release minus the commanded nozzle angle minus
  its measured angle on the nozzle: the up-looking measurement's error and θ's positioning;
- ``slip``, ``total``, ``verify − truth`` as for x and y.

Usage: ``python -m benchmarks.placement_split DIR [--row realistic] [--alpha 0.2]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sqlite3
import sys
from collections.abc import Sequence
from contextlib import closing
from pathlib import Path
from typing import Any

import numpy as np

PARTS = ("site", "correction", "before release", "slip", "total", "verify − truth")


def _truth(row_dir: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The truth file's sites by id and its place-slip draws by die id."""
    truth = json.loads((row_dir / "truth.json").read_text())
    return {s["id"]: s for s in truth["sites"]}, truth["imperfections"]["place"]["draws"]


def split(row_dir: Path, alpha: float) -> dict[str, np.ndarray]:
    """Per part, an (n, 2) array of the x / y contributions (um), one row per placed unit."""
    sites, slips = _truth(row_dir)
    with closing(sqlite3.connect(row_dir / "journal.sqlite")) as db:
        rows = db.execute(
            "SELECT die_id, site_id, target_x_mm, target_y_mm, post_dx_mm, post_dy_mm, "
            "finished FROM units WHERE result='placed' ORDER BY unit_id").fetchall()
        updates = [(t, json.loads(d)) for t, d in db.execute(
            "SELECT time, data FROM events WHERE kind='drift_update' ORDER BY event_id")]
    moves = [(t, _moved(d)) for t, d in updates if d.get("applied")]
    if not rows:
        raise ValueError(f"{row_dir}: no placed unit in the journal")
    estimate: np.ndarray | None = None
    out: dict[str, list[np.ndarray]] = {p: [] for p in PARTS}
    for i, (die, site_id, tx, ty, pdx, pdy, _finished) in enumerate(rows):
        applied = np.zeros(2) if estimate is None else -estimate
        site = sites[site_id]
        true_site = np.array([site["x"], site["y"]])
        landed = np.array([site["die_pose"]["x"], site["die_pose"]["y"]])
        slip = np.array([slips[die]["dx"], slips[die]["dy"]]) if die in slips else np.zeros(2)
        target = np.array([tx, ty])
        verify = np.array([pdx, pdy]) * 1e3
        out["site"].append((target - true_site) * 1e3 - applied)
        out["correction"].append(applied)
        out["before release"].append((landed - slip - target) * 1e3)
        out["slip"].append(slip * 1e3)
        out["total"].append((landed - true_site) * 1e3)
        out["verify − truth"].append(verify - (landed - true_site) * 1e3)
        raw = verify - applied
        # the drift updates after this unit and before the next one ends come before this
        # unit's deferred verify is taken in: the estimate moves with each (none yet: no-op)
        bound = rows[i + 1][6] if i + 1 < len(rows) else math.inf
        while moves and moves[0][0] <= (math.inf if bound is None else bound):
            if estimate is not None:
                estimate = estimate + moves[0][1]
            moves.pop(0)
        gain = max(alpha, 1.0 / (i + 1))  # the feedback's own rule: the first 1/alpha evenly
        estimate = raw if estimate is None else estimate + gain * (raw - estimate)
    return {p: np.array(v) for p, v in out.items()}


THETA_PARTS = ("site", "correction", "nozzle and theta", "slip", "total", "verify − truth")


def split_theta(row_dir: Path) -> dict[str, np.ndarray]:
    """Per θ part, an (n,) array of the contributions (deg), one per placed unit."""
    sites, slips = _truth(row_dir)
    with closing(sqlite3.connect(row_dir / "journal.sqlite")) as db:
        rows = db.execute(
            "SELECT u.unit_id, u.die_id, u.site_id, u.target_theta_deg, u.nozzle_dtheta_deg, "
            "u.post_dtheta_deg, s.data FROM units u JOIN steps s ON s.unit_id = u.unit_id "
            "WHERE u.result = 'placed' AND s.step = 'place' AND s.status = 'done' "
            "ORDER BY u.unit_id, s.step_id").fetchall()
    out: dict[str, list[float]] = {p: [] for p in THETA_PARTS}
    seen: set[int] = set()
    for unit_id, die, site_id, located, on_nozzle, verify, data in rows:
        if unit_id in seen:  # a place retried: the last one that was done is not needed
            continue
        seen.add(unit_id)
        commanded = json.loads(data)["place_target"][2]
        site = sites[site_id]
        landed = site["die_pose"]["angle"]
        slip = slips[die]["dtheta"] if die in slips else 0.0
        out["site"].append(located - site["angle"])
        out["correction"].append(commanded - located + on_nozzle)
        out["nozzle and theta"].append(landed - slip - commanded - on_nozzle)
        out["slip"].append(slip)
        out["total"].append(landed - site["angle"])
        out["verify − truth"].append(math.nan if verify is None
                                     else verify - (landed - site["angle"]))
    if not out["total"]:
        raise ValueError(f"{row_dir}: no placed unit with a place step in the journal")
    return {p: np.array(v) for p, v in out.items()}


def _moved(update: dict[str, list[float]]) -> np.ndarray:
    """How far a drift update moved the feedback's estimate (um): as journaled, else (before
    ``feedback_moved_um`` was journaled) by how far it moves every landing, the top shift's
    change minus the up-looking camera's."""
    if "feedback_moved_um" in update:
        return np.array(update["feedback_moved_um"], dtype=float)
    top = np.array(update["top_mm"]) - np.array(update["previous_top_mm"])
    bottom = np.array(update["bottom_mm"]) - np.array(update["previous_bottom_mm"])
    return (top - bottom) * 1000.0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.placement_split",
                                description=__doc__.splitlines()[0])
    p.add_argument("dir", type=Path, help="a benchmarks.e2e --out directory")
    p.add_argument("--row", default="realistic", help="the row's folder (default realistic)")
    p.add_argument("--alpha", type=float, default=0.2, help="[compensation] feedback_alpha")
    args = p.parse_args(argv)
    row_dir = args.dir / args.row
    if not (row_dir / "truth.json").is_file() or not (row_dir / "journal.sqlite").is_file():
        print(f"placement_split: {row_dir} has no truth.json and journal.sqlite",
              file=sys.stderr)
        return 2
    try:
        parts = split(row_dir, args.alpha)
        theta = split_theta(row_dir)
    except (ValueError, KeyError, sqlite3.Error) as exc:
        print(f"placement_split: {exc}", file=sys.stderr)
        return 2
    n = len(parts["total"])
    print(f"{row_dir}: {n} placed units, um (mean / sigma)")
    print("| part | x mean | x sigma | y mean | y sigma |")
    print("|---|---|---|---|---|")
    for name, v in parts.items():
        print(f"| {name} | {v[:, 0].mean():+.2f} | {v[:, 0].std(ddof=1):.2f} | "
              f"{v[:, 1].mean():+.2f} | {v[:, 1].std(ddof=1):.2f} |")
    print("\ntheta, mdeg (mean / sigma)")
    print("| part | mean | sigma |")
    print("|---|---|---|")
    for name, a in theta.items():
        a = a[np.isfinite(a)]
        sd = a.std(ddof=1) * 1e3 if len(a) > 1 else math.nan
        print(f"| {name} | {a.mean() * 1e3:+.1f} | {sd:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
