"""Seed sweep: ``chipcell demo`` over a range of simulator seeds, every unit judged by the truth.

Run::

    python -m benchmarks.seed_sweep --seeds 1-30 --dies 12 --time-scale 10 --out sweep-out

Each seed runs ``chipcell demo --seed N --dies D --time-scale K --out OUT/seedN --no-progress``
as a subprocess (its own simulator, its own calibration) with a wall-time limit, then
:func:`judge_run` compares every unit of the journal (``OUT/seedN/journal.sqlite``) with the
simulator's truth file (``OUT/seedN/truth.json``):

- a die the truth calls good (not bad, not missing) that the journal writes off as ``missing``
  is *lost*, and so is one with any other non-placed result and no fault recorded against it;
- ``missing`` must be a die the truth calls missing, ``skipped_bad`` one it calls bad;
- a ``placed`` die must be placed in the truth, on the same site, and no site holds two dies;
- a run that does not complete must exit non-zero and say why on its last line; no run
  prints a traceback.

It prints one line per seed (exit code, status, placed, missing with the truth's verdict, map
residuals) and writes ``OUT/seed_sweep.json``. Exit code 0 when no seed has a problem, 1 else.
``--judge-only`` judges the runs already in ``OUT`` again, without running anything. With four
corner reference dies the affine map leaves the same residual at each of them, so the worst
reference die is then the map's rms.
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
#: unit results that leave a die on the wafer (or lose it) without placing it
_NOT_PLACED = frozenset({"skipped", "pick_failed", "dropped", "failed"})


@dataclass
class SeedRun:
    """The judged outcome of one demo run (counts from the journal; residuals in um)."""

    seed: int
    exit_code: int
    status: str  # "complete", "held", "stopped", ... (from the demo's last line)
    last_line: str
    placed: int = 0
    missing: int = 0
    missing_truth_agrees: bool = True  # every journal 'missing' is missing in the truth
    inked: int = 0
    other: dict[str, int] = field(default_factory=dict)  # other final results, by result
    faults: dict[str, int] = field(default_factory=dict)  # by fault class
    map_residual_um: float | None = None  # rms of the map fit
    reference_residuals_um: dict[str, float] = field(default_factory=dict)
    map_error: str = ""  # why the map was refused, if it was
    lost: list[str] = field(default_factory=list)  # good dies written off (ids with result)
    problems: list[str] = field(default_factory=list)  # everything that disagrees
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.problems


def parse_seeds(text: str) -> list[int]:
    """``"1-30"``, ``"3,11,17"`` or a mix (``"1-5,11"``) -> sorted seeds; ValueError if bad."""
    seeds: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if lo > hi:
                    raise ValueError
                seeds.update(range(lo, hi + 1))
            else:
                seeds.add(int(part))
        except ValueError:
            raise ValueError(f"--seeds: {part!r} is not a seed or a range lo-hi") from None
    if not seeds or min(seeds) < 0:
        raise ValueError(f"--seeds: {text!r} names no non-negative seed")
    return sorted(seeds)


def run_demo(seed: int, out: Path, dies: int, time_scale: float, timeout_s: float
             ) -> tuple[int, str]:
    """Run ``chipcell demo`` for ``seed`` into ``out``; (exit code, its output).

    A run over ``timeout_s`` wall seconds is killed and reported with exit code -9.
    """
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "controller.cli", "demo", "--seed", str(seed),
           "--dies", str(dies), "--time-scale", f"{time_scale:g}", "--out", str(out),
           "--no-progress"]
    try:
        proc = subprocess.run(cmd, cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              timeout=timeout_s, check=False)
    except subprocess.TimeoutExpired as exc:
        text = exc.output.decode(errors="replace") if isinstance(exc.output, bytes) else ""
        text += f"\nseed sweep: killed after {timeout_s:g} s\n"
        (out / "demo.log").write_text(text)
        (out / "exit_code").write_text("-9\n")
        return -9, text
    text = proc.stdout.decode(errors="replace")
    (out / "demo.log").write_text(text)
    (out / "exit_code").write_text(f"{proc.returncode}\n")
    return proc.returncode, text


def recorded_run(seed: int, out: Path, previous: Mapping[int, int] | None = None
                 ) -> tuple[int, str]:
    """(exit code, output) of a run already in ``out`` (``demo.log`` and ``exit_code``, or the
    exit code from ``previous`` {seed: code}); FileNotFoundError when there is none."""
    text = (out / "demo.log").read_text()
    code_file = out / "exit_code"
    if code_file.exists():
        return int(code_file.read_text().strip()), text
    if previous is not None and seed in previous:
        return previous[seed], text
    raise FileNotFoundError(f"{code_file}: no exit code recorded for seed {seed}")


def _rows(path: Path, sql: str) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    conn.row_factory = sqlite3.Row
    try:
        return [dict(r) for r in conn.execute(sql)]
    except sqlite3.OperationalError:
        return []
    finally:
        conn.close()


def _status(last_line: str) -> str:
    """``job complete: 12 placed`` -> ``complete``; anything else -> its first words."""
    if last_line.startswith("job ") and ":" in last_line:
        return last_line[4:last_line.index(":")].strip()
    return "error"


def judge_units(units: Sequence[Mapping[str, Any]], faults: Sequence[Mapping[str, Any]],
                truth: Mapping[str, Any], complete: bool = True) -> tuple[list[str], list[str]]:
    """(lost dies, problems) of a journal's units against the sim's truth (see the module
    docstring); each entry names the die, its journal result and the truth's state. A
    ``pending`` unit is a problem in a ``complete`` job only (a held or aborted job resumes it)."""
    dies = {d["id"]: d for d in truth.get("dies", [])}
    faulted = {str(f.get("die_id")) for f in faults if f.get("die_id")}
    lost: list[str] = []
    problems: list[str] = []
    sites: dict[str, str] = {}
    for u in units:
        die_id, result = str(u["die_id"]), str(u["result"])
        die = dies.get(die_id)
        if die is None:
            problems.append(f"{die_id}: in the journal, not in the truth")
            continue
        good = not die["bad"] and not die["missing"]
        said = f"{die_id}: journal {result}, truth {die['state']}" + (
            " (bad)" if die["bad"] else "") + (" (missing)" if die["missing"] else "")
        if result == "placed":
            if die["state"] != "placed" or die.get("site") != u.get("site_id"):
                problems.append(f"{said}, journal site {u.get('site_id')}, truth site "
                                f"{die.get('site')}")
            site = str(u.get("site_id"))
            if site in sites:
                problems.append(f"site {site} holds two dies ({sites[site]}, {die_id})")
            sites[site] = die_id
            if not good:
                problems.append(f"{said}: a die the truth calls bad or missing was placed")
        elif result == "missing":
            if good and die["state"] == "on_wafer":
                lost.append(said)
            elif not die["missing"]:
                problems.append(f"{said}: recorded missing, but the truth has it")
        elif result == "pending":
            if complete:
                problems.append(f"{said}: still pending in a complete job")
        elif result == "skipped_bad":
            if not die["bad"]:
                problems.append(f"{said}: skipped as bad, but the truth calls it good")
        elif result in _NOT_PLACED:
            if good and die_id not in faulted:
                lost.append(f"{said}, no fault recorded for it")
            if result == "dropped" and die["state"] != "dropped":
                problems.append(f"{said}: recorded dropped")
        else:
            problems.append(f"{said}: unknown result")
    placed_truth = [d for d in dies.values() if d["state"] == "placed"]
    for d in placed_truth:
        if d["id"] not in sites.values():
            problems.append(f"{d['id']}: placed in the truth (site {d.get('site')}), not in "
                            "the journal")
        if not d.get("site"):
            problems.append(f"{d['id']}: placed off any free site (a site used twice?)")
    problems.extend(f"lost: {x}" for x in lost)
    return lost, problems


def judge_run(seed: int, out: Path, exit_code: int, output: str) -> SeedRun:
    """Judge the demo run in ``out`` (its exit code and output) against its truth file."""
    lines = [ln for ln in output.strip().splitlines() if ln.strip()]
    last = lines[-1] if lines else ""
    run = SeedRun(seed, exit_code, _status(last), last)
    journal = out / "journal.sqlite"
    units = _rows(journal, "SELECT * FROM units ORDER BY unit_id")
    faults = _rows(journal, "SELECT * FROM faults")
    for u in units:
        result = str(u["result"])
        if result == "placed":
            run.placed += 1
        elif result == "missing":
            run.missing += 1
        elif result == "skipped_bad":
            run.inked += 1
        else:
            run.other[result] = run.other.get(result, 0) + 1
    for f in faults:
        cls = str(f.get("fault_class"))
        run.faults[cls] = run.faults.get(cls, 0) + 1
    for ev in _rows(journal, "SELECT data FROM events WHERE kind = 'wafer_mapped'"):
        data = json.loads(ev["data"] or "{}")
        run.map_residual_um = round(float(data["residual_mm"]) * 1000.0, 2)
        run.reference_residuals_um = dict(data.get("reference_residuals_um") or {})
    for st in _rows(journal, "SELECT result_data FROM steps WHERE step = 'wafer_mapping'"):
        data = json.loads(st["result_data"] or "{}")
        if "error" in data:
            run.map_error = str(data["error"])
    truth_path = out / "truth.json"
    if not truth_path.exists():
        run.problems.append(f"no truth file {truth_path}")
        return run
    truth = json.loads(truth_path.read_text())
    run.lost, run.problems = judge_units(units, faults, truth, run.status == "complete")
    truth_missing = {d["id"] for d in truth.get("dies", []) if d["missing"]}
    run.missing_truth_agrees = all(str(u["die_id"]) in truth_missing for u in units
                                   if u["result"] == "missing")
    if run.status == "complete" and exit_code != 0:
        run.problems.append(f"complete but exit code {exit_code}")
    if run.status != "complete":
        if exit_code == 0:
            run.problems.append(f"not complete ({last!r}) but exit code 0")
        if not last:
            run.problems.append("not complete and no reason given (no output)")
    if "Traceback (most recent call last)" in output:
        run.problems.append("a traceback in the demo's output (see demo.log)")
    return run


def sweep(seeds: Sequence[int], out: Path, dies: int = 12, time_scale: float = 10.0,
          timeout_s: float = 600.0, say: Any = print, judge_only: bool = False
          ) -> list[SeedRun]:
    """Run and judge every seed in turn (``judge_only``: judge the runs already in ``out``
    again); ``say(line)`` gets one table row per seed."""
    runs = []
    previous: dict[int, tuple[int, float]] = {}
    if judge_only and (out / "seed_sweep.json").exists():
        old = json.loads((out / "seed_sweep.json").read_text())
        previous = {int(r["seed"]): (int(r["exit_code"]), float(r["wall_s"]))
                    for r in old["runs"]}
    say(header())
    for seed in seeds:
        t0 = time.monotonic()
        folder = out / f"seed{seed}"
        if judge_only:
            code, text = recorded_run(seed, folder, {k: v[0] for k, v in previous.items()})
        else:
            code, text = run_demo(seed, folder, dies, time_scale, timeout_s)
        run = judge_run(seed, folder, code, text)
        run.wall_s = (previous.get(seed, (0, 0.0))[1] if judge_only
                      else round(time.monotonic() - t0, 1))
        runs.append(run)
        say(row(run))
    return runs


def header() -> str:
    return (f"{'seed':>4} {'exit':>4} {'status':<9} {'placed':>6} {'missing':>7} "
            f"{'truth':>5} {'lost':>4} {'map rms':>8} {'worst ref':>16} {'wall':>6}  problems")


def row(run: SeedRun) -> str:
    worst = (max(run.reference_residuals_um.items(), key=lambda kv: kv[1])
             if run.reference_residuals_um else None)
    worst_txt = f"{worst[0][-6:]} {worst[1]:.1f}" if worst else "-"
    rms = f"{run.map_residual_um:.1f}" if run.map_residual_um is not None else "-"
    extra = "; ".join(run.problems[:3]) or (run.map_error[:80] if run.map_error else "")
    if run.status != "complete" and not run.problems:
        extra = extra or run.last_line[:100]
    return (f"{run.seed:>4} {run.exit_code:>4} {run.status:<9} {run.placed:>6} "
            f"{run.missing:>7} {'yes' if run.missing_truth_agrees else 'NO':>5} "
            f"{len(run.lost):>4} {rms:>8} {worst_txt:>16} {run.wall_s:>6.1f}  {extra}")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.seed_sweep",
                                description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="1-30", help="seeds: 1-30, 3,11,17 or a mix")
    p.add_argument("--dies", type=int, default=12, help="good dies per job (default 12)")
    p.add_argument("--time-scale", type=float, default=10.0, help="sim speed-up (default 10)")
    p.add_argument("--timeout", type=float, default=600.0,
                   help="wall seconds per seed before the run is killed (default 600)")
    p.add_argument("--out", default="seed-sweep-out", help="output folder")
    p.add_argument("--judge-only", action="store_true",
                   help="do not run: judge the runs already in --out again")
    args = p.parse_args(list(argv) if argv is not None else None)
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as exc:
        print(f"seed sweep: {exc}", file=sys.stderr)
        return 2
    if args.dies < 1 or not args.time_scale > 0 or not args.timeout > 0:
        print("seed sweep: --dies must be >= 1, --time-scale and --timeout > 0",
              file=sys.stderr)
        return 2
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    try:
        runs = sweep(seeds, out, args.dies, args.time_scale, args.timeout,
                     judge_only=args.judge_only)
    except FileNotFoundError as exc:
        print(f"seed sweep: --judge-only: {exc}", file=sys.stderr)
        return 2
    bad = [r for r in runs if not r.ok]
    summary = {"seeds": seeds, "dies": args.dies, "time_scale": args.time_scale,
               "complete": sum(r.status == "complete" for r in runs),
               "lost": sum(len(r.lost) for r in runs), "seeds_with_problems":
               [r.seed for r in bad], "runs": [asdict(r) for r in runs]}
    (out / "seed_sweep.json").write_text(json.dumps(summary, indent=2))
    print(f"{len(runs)} seeds: {summary['complete']} complete, {summary['lost']} good dies "
          f"lost, problems in seeds {summary['seeds_with_problems'] or 'none'}; "
          f"{out / 'seed_sweep.json'}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
