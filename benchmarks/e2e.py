"""End-to-end benchmark: calibrate, run a multi-wafer job on chipcell-sim, judge it by the truth.

Run::

    python -m benchmarks.e2e --out bench-out                  # quick: realistic, 40 units, 2 wafers
    python -m benchmarks.e2e --ablation --out bench-abl        # + each compensation off in turn
    python -m benchmarks.e2e --profiles ideal realistic harsh  # one row per simulator profile
    python -m benchmarks.e2e --long --out bench-long           # the long run: 500 units, 4 wafers,
                                                               # a line pattern of supply waits

Each row starts a fresh simulator (``chipcell-sim --profile P``, same seed: the same machine),
calibrates it (``chipcell calibrate``'s routine), runs the job through
:func:`controller.job.run.run_job` across the magazine's wafers, and reports:

- from the sim's truth file: the placement error of every placed die (die centre - cross
  centre, um; die angle - cross angle, deg) with mean, sigma, |mean| + 3 sigma and Cpk
  against +-15 um and +-0.5 deg (targets: |mean| + 3 sigma <= 5 um and <= 0.05 deg);
- from the journal: the controller's own post-place measurement of the same units, and its
  difference from the truth per unit;
- the cycle time: p50 over placed units of the machine time from a unit's first step to the
  next unit's (when that one is placed too; from the journal, its writes between the steps
  included), and the p50 of the units' step-time sums beside it;
- UPH (machine time, the report's: placed units per machine hour of the Execute phase), the
  machine hours the run covered (wall time of the job x time scale: Execute, holds, supply
  waits, wafer exchanges, drift checks);
- the **physics-limited cycle** and the ratio actual / physics-limited. Counted per placed
  unit, from the configured drives only (never from the sim's mechanics):

  * per move (``moves:<step>:<axes>`` in the unit's motion ledger, one per move the cycle
    started, one-sided backlash approach legs included): the trapezoid time of the slowest
    axis of the move at the profile limits (station.toml's drive profiles capped by the
    safety limits: :func:`controller.job.context.axis_profiles`; the drives here plan
    trapezoids, no jerk limit), booked by :class:`controller.cycle.motion.Motion` as
    ``limit:<step>``. A vibration-shaped move (:mod:`controller.cycle.shaping`) commands a
    longer profile than that; the difference is counted against the controller, not in the
    limit (the step split shows it as "of it shaping");
  * plus, per move, the settle time the in-position window implies: the longest configured
    in-position time of the moved axes (the time the encoder must stay inside the window
    before the drive reports IN-POS / target reached; the drives' ``[axes.<axis>]
    in_position_time`` of the simulator profile, the parameter the CiA 402 drives expose as
    0x6068; 0 when unset). Ringing of the structure beyond that is not counted: it is the
    machine's mechanics, not a configured figure, and shows up as "settle beyond window";
  * plus one exposure per frame the cycle needs (``EXPOSURE_S`` per grabbing step) and the
    configured blow-off pulse of the place step (``[cycle] blow_off_s``);
  * not counted: vacuum build-up (the controller polls the sensor; the time it takes is the
    pneumatics', not configured), wafer mapping, drift checks, wafer exchanges, strip
    indexing (not part of a unit's moves).

  The step breakdown splits each step's actual machine time into profile, window time,
  measured settle beyond the window (in-position waits past the profile's end minus the
  window time: ringing plus status polling) and the rest (software and I/O), with the cycle
  thread's CPU time per step (``cpu:<step>``, wall CPU s, independent of load and time scale).
  The ratio means something only at ``--time-scale 1``: at K every ms of software is K ms of
  machine time. A second ratio puts the measured in-position waits (ringing included) in
  place of the window times: actual / that is the share of software and I/O alone;
- with ``--ablation``: the same realistic run with each compensation switched off in turn
  (backlash, drift, the drift check's axis scale, local alignment, feedback) and with camera
  settle confirmation switched
  on, which stands in for the settle row: the drives' in-position wait cannot be switched off
  (it is the drivers' wait), so the row shows what confirming settling by camera costs and
  gives on top of it. Two rows are about the cycle more than accuracy: ``shaping off`` (the
  drives' own trapezoids instead of the vibration-aware ones of
  :mod:`controller.cycle.shaping`; the structural modes are measured by the calibration only
  where the link samples fast enough: at time scale 1, at 10 only on a quiet machine) and
  ``backlash compensate`` (x and y add the measured play instead of a one-sided approach leg;
  theta stays one-sided, its play needs ``chipcell calibrate --theta-die``). Two rows change
  other than [compensation] keys: ``soft landing off`` (``[cycle] place_touchdown_mm = 0``: Z
  lands at its full speed) and ``calibration still off`` (the calibration grabs at the
  drives' in-position, ``CalibrationPlan.still_um = 0``). ``flat field on`` measures the top
  camera's flat field over the sim's white tile first (:mod:`controller.flat_field_command`)
  and divides it out of every top frame of the calibration and the job. ``still window 0.5 um`` and
  ``still window 1 um`` widen ``[compensation] still_window_um`` from its 0.2 um (and
  ``still_window_deg`` to 0.005 / 0.01): cycle time against accuracy.

The long run (``--long``): 500 units over 4 wafers at time scale 10 with a line pattern: after
every 50 placed units the station waits ``--idle-s`` machine seconds (default 900) for
substrate supply, as an operator Hold and Unhold through the state machine (the Hold starts
after the unit's verify, while nothing moves). The machine's thermal drift goes on in machine
time during the waits (the simulator's warm-up and ambient swing), so the drift check's time
trigger is due after each wait. 500 units at ~2.5 s machine cycles alone are ~21 min; the
waits make it > 2 h of machine time honestly, as a line with supply gaps runs.

Nobody is there to Unhold a fault Hold: by default it ends the row after 60 s (status
"held"); ``--acknowledge N`` Unholds up to N fault Holds 1 s after they happen (an operator who
acknowledges and goes on; each one's reason is in ``fault_holds_acknowledged``).
``--start-drift-mm`` sets the tolerance of the fiducial check at Starting (station.toml:
10 um; a machine calibrated cold drifts past it while it is calibrated, the more so at a
time scale where the calibration's software time is machine time too; the drift checks, the
first one before the first unit, correct what it lets pass). ``--warmup-s`` idles the homed
station before calibrating. ``--fault CLASS=RULE`` lays a ``[faults]`` entry over
station.toml's (e.g. ``communication=retry 5 then hold`` with ``--acknowledge``: on a loaded
machine a CANopen SDO reply can miss its 0.3 s timeout, and the default aborts the job).

``--nominal`` adds a run with design values instead of a calibration. Output:
``<out>/e2e.json`` and PNG plots (``error_scatter.png``, ``error_hist.png``).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import signal
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

SPEC_UM = 15.0
SPEC_DEG = 0.5
#: one substrate strip big enough for the whole job (the sim allows rows * cols <= 99): the
#: benchmark measures placement, not strip indexing
STRIP_ROWS, STRIP_COLS, STRIP_PITCH = 9, 11, 3.5
EXPOSURE_S = 0.002  # sim default exposure (machine s)
FRAMES_PER_UNIT = {"locate_die": 1, "measure_on_nozzle": 1, "locate_site": 1, "verify": 1}
#: motion-ledger labels that are not part of a unit's cycle (once per wafer / every N units)
NOT_CYCLE = ("wafer_mapping", "drift_check")


class BenchmarkConfigError(ValueError):
    """A benchmark input (a profile's drive table, an option) is not usable; says which."""


def drive_in_position(profile: str, text: str | None = None) -> dict[str, float]:
    """Configured in-position time per axis (machine s) of the simulator profile ``profile``:
    ``[axes.<axis>] in_position_time`` (0 when the profile leaves it unset). ``text``: the
    profile's TOML (default: read from the installed ``sim/profiles``)."""
    if text is None:
        from importlib.resources import files

        text = files("sim").joinpath("profiles", f"{profile}.toml").read_text(encoding="utf-8")
    axes = tomllib.loads(text).get("axes", {})
    out: dict[str, float] = {}
    for name in ("x", "y", "z", "theta"):
        value = dict(axes.get(name, {})).get("in_position_time", 0.0)
        if isinstance(value, bool) or not isinstance(value, int | float) or value < 0:
            raise BenchmarkConfigError(
                f"profile {profile}: axes.{name}.in_position_time must be a number >= 0 (s), "
                f"got {value!r}")
        out[name] = float(value)
    return out


def physics_limited(motion_times: dict[str, float], steps: set[str],
                    in_position_s: dict[str, float], dwells: dict[str, float] | None = None
                    ) -> dict[str, float]:
    """The physics-limited time of one unit (machine s, module doc): ``profile`` (the
    trapezoid times of its moves at the drives' limits: the ledger's ``limit:<step>`` keys,
    else the commanded profile times), ``commanded`` (the profile times commanded: longer
    where a move was shaped), ``window`` (per move the longest in-position time of its axes),
    ``exposure`` (one per grabbing step in ``steps``), ``dwell`` (the configured dwells of the
    steps in ``steps``: ``dwells`` step -> machine s, e.g. the place step's blow-off pulse) and
    their ``total``."""
    commanded = window = 0.0
    limits: dict[str, float] = {}
    for key, value in motion_times.items():
        parts = str(key).split(":")
        if len(parts) == 1 and key not in NOT_CYCLE:
            commanded += float(value)
        elif parts[0] == "limit" and len(parts) == 2 and parts[1] not in NOT_CYCLE:
            limits[parts[1]] = float(value)
        elif parts[0] == "moves" and len(parts) == 3 and parts[1] not in NOT_CYCLE:
            axes = [a for a in parts[2].split("+") if a]
            unknown = [a for a in axes if a not in in_position_s]
            if unknown:
                raise BenchmarkConfigError(f"motion ledger {key!r}: no in-position time for "
                                           f"axis {', '.join(unknown)}")
            window += float(value) * max((in_position_s[a] for a in axes), default=0.0)
    exposure = sum(n for step, n in FRAMES_PER_UNIT.items() if step in steps) * EXPOSURE_S
    dwell = sum(float(v) for step, v in (dwells or {}).items() if step in steps)
    profile = sum(limits.get(step, float(v)) for step, v in motion_times.items()
                  if ":" not in str(step) and step not in NOT_CYCLE)
    return {"profile": profile, "commanded": commanded, "window": window,
            "exposure": exposure, "dwell": dwell, "total": profile + window + exposure + dwell}


class SupplyWaits:
    """A line pattern: after every ``every`` placed units (counted at verify), an operator
    Hold of ``idle_s`` machine seconds (a wait for substrate supply), then Unhold. Passed to
    ``run_job`` as an observer; ``machine`` is the job's state machine. Every wait has a
    timeout; a Hold or Unhold the state machine refuses is recorded in :attr:`errors`."""

    def __init__(self, machine: Any, every: int, idle_s: float, time_scale: float,
                 last: int, timeout_s: float = 60.0) -> None:
        if every < 1 or not idle_s > 0 or not time_scale > 0:
            raise BenchmarkConfigError(f"supply waits need every >= 1, idle_s > 0 and a time "
                                       f"scale > 0, got {every}, {idle_s}, {time_scale}")
        self.machine, self.every, self.idle_s = machine, every, idle_s
        self.time_scale, self.timeout_s = time_scale, timeout_s
        self.last = last  # no wait after the job's last unit
        self.active = False  # a supply wait's Hold is under way
        self.placed = 0
        self.waits: list[float] = []  # machine s each wait lasted (Held entered -> Unhold)
        self.errors: list[str] = []
        self._threads: list[threading.Thread] = []

    def step_started(self, unit: Any, step: str) -> None:
        pass

    def unit_verified(self, unit: Any) -> None:
        pass

    def step_done(self, unit: Any, step: str, seconds: float) -> None:
        if step != "verify":
            return
        self.placed += 1
        if self.placed % self.every or self.placed >= self.last:
            return
        from controller.station.states import Command

        self.active = True
        try:
            self.machine.command(Command.HOLD, "line: waiting for substrate supply")
        except Exception as exc:  # a Hold refused (e.g. already holding): no wait
            self.active = False
            self.errors.append(f"hold after {self.placed} units: {exc}")
            return
        thread = threading.Thread(target=self._unhold_later, daemon=True,
                                  name=f"supply-wait-{self.placed}")
        self._threads.append(thread)
        thread.start()

    def _unhold_later(self) -> None:
        from controller.station.states import Command, State

        try:
            self.machine.wait_for(State.HELD, self.timeout_s)
            t0 = time.monotonic()
            time.sleep(self.idle_s / self.time_scale)
            self.machine.command(Command.UNHOLD, "line: substrate supply back")
            self.waits.append((time.monotonic() - t0) * self.time_scale)
        except Exception as exc:
            self.errors.append(f"supply wait after {self.placed} units: {exc!r}")
        finally:
            self.active = False

    def join(self, timeout_s: float) -> None:
        for thread in self._threads:
            thread.join(timeout_s)


class FaultAcknowledger:
    """An operator who acknowledges fault Holds: each Held that is not a supply wait is
    Unheld after ``after_s`` wall seconds, at most ``limit`` times (then the job's operator
    timeout ends the row). Each acknowledged Hold's reason is kept in :attr:`acknowledged`."""

    def __init__(self, machine: Any, limit: int, supply: SupplyWaits | None,
                 after_s: float = 1.0) -> None:
        self.machine, self.limit, self.supply, self.after_s = machine, limit, supply, after_s
        self.acknowledged: list[str] = []
        self.errors: list[str] = []
        self._reason = ""
        self._lock = threading.Lock()
        self._remove = machine.on_change(self._changed)

    def _changed(self, transition: Any) -> None:
        from controller.station.states import State

        if transition.target == State.HOLDING:
            self._reason = str(transition.reason)
        if transition.target != State.HELD or (self.supply is not None and self.supply.active):
            return
        with self._lock:
            if len(self.acknowledged) >= self.limit:
                return
            self.acknowledged.append(self._reason)
        threading.Thread(target=self._unhold, daemon=True, name="fault-ack").start()

    def _unhold(self) -> None:
        from controller.station.states import Command, State

        time.sleep(self.after_s)
        try:
            if self.machine.state == State.HELD:
                self.machine.command(Command.UNHOLD, "benchmark operator: fault acknowledged")
        except Exception as exc:
            self.errors.append(repr(exc))

    def close(self) -> None:
        self._remove()


def stats(values: list[float], spec: float) -> dict[str, float | int | None]:
    """mean, sigma, 3 sigma, max |.|, Cpk against +-spec (None without data)."""
    if not values:
        return {"n": 0, "mean": None, "sigma": None, "three_sigma": None, "max_abs": None,
                "cpk": None}
    arr = np.asarray(values, dtype=np.float64)
    mean = float(arr.mean())
    sigma = float(arr.std(ddof=1)) if len(arr) > 1 else 0.0
    cpk = (spec - abs(mean)) / (3.0 * sigma) if sigma > 0 else math.inf
    return {"n": len(arr), "mean": mean, "sigma": sigma, "three_sigma": 3.0 * sigma,
            "max_abs": float(np.abs(arr).max()), "cpk": cpk}


def wrap180(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def truth_errors(truth: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Placement error per placed die id: dx_um, dy_um, dtheta_deg (die - cross, machine)."""
    sites = {s["id"]: s for s in truth["sites"]}
    out: dict[str, dict[str, Any]] = {}
    for die in truth["dies"]:
        if die["state"] != "placed" or die.get("site") not in sites:
            continue
        site = sites[die["site"]]
        out[die["id"]] = {"site": site["id"], "dx_um": (die["x"] - site["x"]) * 1e3,
                          "dy_um": (die["y"] - site["y"]) * 1e3,
                          "dtheta_deg": wrap180(die["angle"] - site["angle"])}
    return out


def sim_config_text(rows: int, cols: int, wafers: int) -> str:
    """Sim TOML laid over the profile: wafers big enough for the job, a magazine of
    ``wafers``, large strips (else: the profile's values)."""
    return (f"[world.wafer]\nrows = {rows}\ncols = {cols}\n\n[world.substrate]\n"
            f"rows = {STRIP_ROWS}\ncols = {STRIP_COLS}\npitch = {STRIP_PITCH}\n\n"
            f"[world.magazine]\nwafers = {wafers}\n")


def job_for(units: int, rows: int, cols: int, wafers: int, job_id: str) -> Any:
    """The packaged demo job, scaled to ``units`` dies on a magazine of rows x cols wafers."""
    from controller.job.recipe import default_job_path, parse_job

    data = tomllib.loads(default_job_path().read_text(encoding="utf-8"))
    data["job"].update(id=job_id, die_count=units)
    data["wafer"].update(rows=rows, cols=cols, magazine=wafers, reference_dies=[
        [0, 0], [0, cols - 1], [rows - 1, 0], [rows - 1, cols - 1]])
    data["substrate"].update(rows=STRIP_ROWS, cols=STRIP_COLS, pitch_mm=STRIP_PITCH,
                             strips=max(1, math.ceil(units / (STRIP_ROWS * STRIP_COLS))))
    return parse_job(data, default_job_path().parent)


#: ablation rows: [compensation] keys changed from the defaults ("cycle.<key>": a [cycle]
#: key; "calibration.<field>": a field of the calibration's CalibrationPlan)
ABLATIONS: dict[str, dict[str, Any]] = {
    "all on": {},
    "backlash off": {"backlash": {"x": "off", "y": "off", "theta": "off"}},
    "drift off": {"drift_every_units": 0, "drift_every_s": 0.0, "drift_temperature_k": 0.0},
    "drift scale off": {"drift_scale": "off"},
    "local alignment off": {"local_alignment": False},
    "feedback off": {"feedback": False},
    "settle confirmation on": {"settle_confirm": True},
    "shaping off": {"shaping": False},
    "still window off": {"still_window_um": 0.0, "still_window_deg": 0.0},
    "still window 0.5 um": {"still_window_um": 0.5, "still_window_deg": 0.005},
    "still window 1 um": {"still_window_um": 1.0, "still_window_deg": 0.01},
    "backlash compensate": {"backlash": {"x": "compensate", "y": "compensate",
                                         "theta": "one_sided"}},
    "soft landing off": {"cycle.place_touchdown_mm": 0.0},
    "calibration still off": {"calibration.still_um": 0.0},
    "flat field on": {"flat_field": True},
}


def run_once(label: str, nominal: bool, units: int, seed: int, time_scale: float,
             out: Path, profile: str = "realistic", wafers: int = 2,
             compensation: dict[str, Any] | None = None, idle_every: int = 0,
             idle_s: float = 0.0, warmup_s: float = 0.0, demo_job: bool = False,
             start_drift_mm: float | None = None, acknowledge: int = 0,
             faults: dict[str, str] | None = None, sim_extra: str = "") -> dict[str, Any]:
    """One sim, (calibration), one job (with supply waits every ``idle_every`` units of
    ``idle_s`` machine s when both are set; ``warmup_s`` machine s of idling after homing,
    before the calibration; ``demo_job``: the packaged job of ``chipcell demo`` for ``units``
    dies on the profile's own wafers and strips; ``start_drift_mm``: ``[calibration]
    drift_tolerance_mm`` of the check at Starting, default station.toml's; ``acknowledge``:
    fault Holds a :class:`FaultAcknowledger` Unholds; ``faults``: ``[faults]`` entries laid
    over station.toml's; ``sim_extra``: sim TOML appended to the benchmark's own, e.g. one
    error model switched off); the per-unit data and the report."""
    from controller.calibration import CalibrationPlan, run_calibration
    from controller.calibration_model import save_calibration
    from controller.config import load_default_station_config
    from controller.demo.ready import sim_drivers
    from controller.job.run import run_job
    from controller.report import build_report
    from controller.station.states import StateMachine
    from drivers.station import Station
    from tests.support.simproc import SimProcess

    run_dir = out / label
    run_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("journal.sqlite", "journal.sqlite-wal", "journal.sqlite-shm"):
        (run_dir / stale).unlink(missing_ok=True)
    # each wafer holds about its share of the job (85 % good dies), so the job uses them all
    side = max(3, math.ceil(math.sqrt(units / wafers / 0.85)))
    sim_toml = run_dir / "sim.toml"
    extra = f"\n{sim_extra}\n" if sim_extra else ""
    sim_toml.write_text(extra if demo_job else sim_config_text(side, side, wafers) + extra)
    sim_args = [] if demo_job and not extra else ["--config", str(sim_toml)]
    notes: list[str] = []
    with SimProcess(*sim_args, "--profile", profile, "--seed", str(seed),
                    "--time-scale", str(time_scale), truth=True, start_timeout=60.0) as sim:
        cfg = load_default_station_config(run_dir)
        drivers = sim_drivers(sim.ready)
        changes = dict(compensation or {})
        cycle = {k.split(".", 1)[1]: changes.pop(k) for k in list(changes)
                 if k.startswith("cycle.")}
        plan = {k.split(".", 1)[1]: changes.pop(k) for k in list(changes)
                if k.startswith("calibration.")}
        flat_field = bool(changes.pop("flat_field", False))
        if flat_field:
            from controller.config import FlatFieldConfig
            from controller.demo.ready import SIM_WHITE_TILE_XY

            cfg = dataclasses.replace(cfg, flat_field=FlatFieldConfig(
                paths={"top": run_dir / "flat-top.npz"}, top_target_xy=SIM_WHITE_TILE_XY))
        cfg = dataclasses.replace(cfg, drivers=drivers, compensation=cfg.compensation.model_copy(
            update=changes), cycle=cfg.cycle.model_copy(update=cycle))
        if faults:
            from controller.config import default_station_text
            from controller.fault_policy import FaultPolicy

            table = dict(tomllib.loads(default_station_text()).get("faults", {}))
            cfg = dataclasses.replace(cfg, faults=FaultPolicy.from_mapping({**table, **faults}))
        if start_drift_mm is not None:
            cfg = dataclasses.replace(cfg, calibration=dataclasses.replace(
                cfg.calibration, drift_tolerance_mm=start_drift_mm))
        calibration_s = None
        if not nominal:
            started = time.perf_counter()
            station = Station.connect(drivers)
            try:
                station.enable_all()
                station.home_all()
                if warmup_s > 0:  # the machine warms up (time-based in the sim), then calibrates
                    notes.append(f"warm-up: {warmup_s:g} machine s before calibrating")
                    time.sleep(warmup_s / time_scale)
                if flat_field:
                    from controller.flat_field_command import measure
                    from controller.flat_fields import install_flat_fields

                    measure(station, cfg, "top", cfg.flat_field.paths["top"],
                            cfg.flat_field.frames)
                    install_flat_fields(station, cfg)
                cal = run_calibration(station, cfg.geometry, notes.append,
                                      plan=CalibrationPlan(**plan), station_id=cfg.station_id,
                                      time_scale=time_scale)
            finally:
                station.close()
            save_calibration(cal, cfg.calibration.path)
            calibration_s = time.perf_counter() - started
        if demo_job:
            from controller.job.recipe import load_default_job

            job = load_default_job(units)
        else:
            job = job_for(units, side, side, wafers, f"e2e-{label}")
        machine = StateMachine()
        waits = (SupplyWaits(machine, idle_every, idle_s, time_scale, units)
                 if idle_every and idle_s else None)
        ack = FaultAcknowledger(machine, acknowledge, waits) if acknowledge > 0 else None
        # a fault Hold nobody acknowledges ends the row after a minute of wall time
        operator_timeout = 60.0 + (idle_s / time_scale if waits else 0.0)
        job_started = time.perf_counter()
        result = run_job(cfg, job, nominal=nominal, time_scale=time_scale, say=notes.append,
                         machine=machine, observers=[waits] if waits else [],
                         operator_timeout_s=operator_timeout, api=False)
        covered_machine_s = (time.perf_counter() - job_started) * time_scale
        if waits is not None:
            waits.join(5.0)
        if ack is not None:
            ack.close()
        truth = sim.truth()
    (run_dir / "truth.json").write_text(json.dumps(truth))
    report = build_report(result.units, result.faults, elapsed_s=result.elapsed_s,
                          time_scale=time_scale, meta=result.meta)
    errors = truth_errors(truth)
    journal = {u["die_id"]: u for u in result.units if u.get("result") == "placed"}
    per_unit: list[dict[str, Any]] = []
    for die_id, e in errors.items():
        u = journal.get(die_id, {})
        per_unit.append({"die_id": die_id, **e,
                         "journal_dx_um": u.get("post_dx_um"), "journal_dy_um": u.get("post_dy_um"),
                         "journal_dtheta_deg": u.get("post_dtheta_deg"),
                         "wafer_id": u.get("wafer_id"), "step_times": u.get("step_times"),
                         "motion_times": u.get("motion_times")})
    with_journal = [p for p in per_unit if p["journal_dx_um"] is not None]
    journal_vs_truth = {
        "n": len(with_journal),
        "x_um": stats([p["journal_dx_um"] - p["dx_um"] for p in with_journal], SPEC_UM),
        "y_um": stats([p["journal_dy_um"] - p["dy_um"] for p in with_journal], SPEC_UM),
        "theta_deg": stats([p["journal_dtheta_deg"] - p["dtheta_deg"] for p in with_journal
                            if p["journal_dtheta_deg"] is not None], SPEC_DEG),
    }
    wafers_used = sorted({str(u.get("wafer_id")) for u in result.units
                          if u.get("result") == "placed"})
    return {"label": label, "nominal": nominal, "status": result.status, "profile": profile,
            "compensation": dict(compensation or {}), "wafers_used": wafers_used,
            "message": result.message, "calibration_wall_s": calibration_s,
            "placed": len(per_unit), "accuracy_vs_truth": accuracy(per_unit),
            "journal_minus_truth": journal_vs_truth,
            "throughput": throughput(report, result, drive_in_position(profile),
                                     {"place": cfg.cycle.blow_off_s},
                                     unit_to_unit(run_dir / "journal.sqlite", time_scale)),
            "covered_machine_h": covered_machine_s / 3600.0,
            "supply_waits": None if waits is None else {
                "every_units": idle_every, "idle_machine_s": idle_s, "waits": len(waits.waits),
                "waited_machine_s": sum(waits.waits), "errors": waits.errors},
            "drift_checks": _drift_checks(result.events),
            "fault_holds_acknowledged": None if ack is None else ack.acknowledged,
            "faults": [{k: f.get(k) for k in ("fault_class", "message", "action")}
                       for f in result.faults],
            "report": {k: report[k] for k in ("counts", "time", "steps", "faults")},
            "units": per_unit, "log_tail": notes[-20:]}


def _drift_checks(events: list[dict[str, Any]]) -> dict[str, Any]:
    """The drift checks of a job (``drift_update`` events): how many, why, the largest shift
    (um), the largest axis scale measured (ppm of x; None with ``drift_scale = "off"``) and
    whether all were applied."""
    checks = [e.get("data") or {} for e in events if e.get("kind") == "drift_update"]
    reasons: dict[str, int] = {}
    for c in checks:
        kind = _reason_kind(str(c.get("reason")))
        reasons[kind] = reasons.get(kind, 0) + 1
    top = [math.hypot(*c["top_mm"]) * 1e3 for c in checks if c.get("top_mm")]
    scale = [float(c["scale_ppm"][0]) for c in checks if c.get("scale_ppm")]
    return {"n": len(checks), "reasons": reasons, "max_top_um": max(top) if top else None,
            "max_scale_ppm": max(scale, key=abs) if scale else None,
            "all_applied": all(bool(c.get("applied")) for c in checks)}


def unit_to_unit(journal: Path, time_scale: float) -> dict[str, float]:
    """Machine s from the first step of each placed unit to the first step of the next unit,
    when that one was placed too (journal wall clock x ``time_scale``): the cycle as the line
    sees it, the journal's writes between steps included; die id -> s."""
    import sqlite3

    conn = sqlite3.connect(f"file:{journal}?mode=ro", uri=True)
    try:
        rows = conn.execute(
            "SELECT u.die_id, u.result, MIN(s.begun) FROM steps s JOIN units u "
            "ON u.unit_id = s.unit_id GROUP BY s.unit_id ORDER BY MIN(s.begun)").fetchall()
    finally:
        conn.close()
    out: dict[str, float] = {}
    for (die, result, begun), (_, nxt, nxt_begun) in itertools.pairwise(rows):
        if result == "placed" and nxt == "placed":
            out[str(die)] = (float(nxt_begun) - float(begun)) * time_scale
    return out


def _reason_kind(reason: str) -> str:
    """The trigger of a drift check from its journaled reason (controller.job.drift)."""
    for kind, marker in (("first", "first check"), ("units", "units since"),
                         ("time", " s since"), ("temperature", "temperature ")):
        if marker in reason:
            return kind
    return reason


def _p50(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def throughput(report: dict[str, Any], result: Any, in_position_s: dict[str, float],
               dwells: dict[str, float] | None = None,
               cycles: dict[str, float] | None = None) -> dict[str, Any]:
    """UPH, cycle time, physics-limited cycle (module doc) and their ratio, with the per-step
    split of the actual time (machine s, p50 over placed units). ``cycles``: die id -> unit to
    unit machine s (:func:`unit_to_unit`); the cycle time then is their p50, else the p50 of
    the units' step-time sums."""
    placed = [u for u in result.units if u.get("result") == "placed"]
    ts = report["time"]["time_scale"]
    actual, limited, with_settle = [], [], []
    parts: dict[str, list[float]] = {"profile": [], "window": [], "exposure": [], "dwell": []}
    split: dict[str, dict[str, list[float]]] = {}
    for u in placed:
        steps = {str(k): float(v) for k, v in dict(u.get("step_times") or {}).items()}
        motion = {str(k): float(v) for k, v in dict(u.get("motion_times") or {}).items()}
        actual.append(sum(steps.values()) * ts)
        phys = physics_limited(motion, set(steps), in_position_s, dwells)
        limited.append(phys["total"])
        # the measured in-position waits in place of the configured window times: what is
        # left above this is software and I/O alone
        settled = sum(max(v, 0.0) for k, v in motion.items() if k.startswith("settle:")
                      and k.split(":", 1)[1] not in NOT_CYCLE)
        with_settle.append(phys["total"] - phys["window"] + max(settled, phys["window"]))
        for key in parts:
            parts[key].append(phys[key])
        for step, wall in steps.items():
            one = physics_limited({k: v for k, v in motion.items()
                                   if k in (step, f"limit:{step}")
                                   or k.startswith(f"moves:{step}:")},
                                  {step}, in_position_s, dwells)
            settle = motion.get(f"settle:{step}", 0.0)
            row = split.setdefault(step, {k: [] for k in (
                "actual", "profile", "shaping", "window", "dwell", "settle_beyond_window",
                "still", "rest", "cpu_wall_s")})
            row["actual"].append(wall * ts)
            row["profile"].append(one["commanded"])
            row["shaping"].append(one["commanded"] - one["profile"])
            row["window"].append(one["window"])
            row["dwell"].append(one["dwell"] + one["exposure"])
            row["settle_beyond_window"].append(max(0.0, settle - one["window"]))
            row["still"].append(motion.get(f"still:{step}", 0.0))
            row["rest"].append(wall * ts - one["commanded"] - max(settle, one["window"])
                               - one["exposure"] - one["dwell"])
            row["cpu_wall_s"].append(motion.get(f"cpu:{step}", 0.0))
    steps50 = _p50(actual)
    a50 = _p50(list((cycles or {}).values())) or steps50
    m50, s50 = _p50(limited), _p50(with_settle)
    return {"uph_machine": report["time"]["uph_machine"],
            "settle_p50_machine_s": report["time"].get("settle_p50_s"),
            "elapsed_machine_s": report["time"]["elapsed_machine_s"],
            "cycle_p50_machine_s": a50, "step_sum_p50_machine_s": steps50,
            "physics_limited_p50_s": m50,
            "physics_limited_parts_p50_s": {k: _p50(v) for k, v in parts.items()},
            "uph_physics_limited": 3600.0 / m50 if m50 else None,
            "actual_over_physics_limited": (a50 / m50) if a50 and m50 else None,
            "with_measured_settle_p50_s": s50,
            "actual_over_with_measured_settle": (a50 / s50) if a50 and s50 else None,
            "in_position_time_s": dict(in_position_s),
            "steps_p50_machine_s": {step: {k: _p50(v) for k, v in row.items()}
                                    for step, row in split.items()}}


def plot(runs: list[dict[str, Any]], out: Path) -> list[Path]:
    """Error scatter (x vs y) and per-axis histograms, calibrated vs nominal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    for run in runs:
        dx = [p["dx_um"] for p in run["units"]]
        dy = [p["dy_um"] for p in run["units"]]
        ax.scatter(dx, dy, s=10, label=f"{run.get('row', run['label'])} (n={len(dx)})",
                   alpha=0.7)
    ax.add_patch(plt.Rectangle((-SPEC_UM, -SPEC_UM), 2 * SPEC_UM, 2 * SPEC_UM, fill=False,
                               ls="--", color="grey", label="+-15 um"))
    ax.set_xlabel("x error (um)")
    ax.set_ylabel("y error (um)")
    ax.set_title("placement error vs truth")
    ax.axhline(0, color="k", lw=0.5)
    ax.axvline(0, color="k", lw=0.5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    paths.append(out / "error_scatter.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, key, unit in zip(axes, ("dx_um", "dy_um", "dtheta_deg"), ("um", "um", "deg"),
                             strict=True):
        values = [p[key] for run in runs for p in run["units"]]
        edges = np.linspace(min(values), max(values), 41) if values else 10
        for run in runs:
            ax.hist([p[key] for p in run["units"]], bins=edges, alpha=0.6,
                    label=run.get("row", run["label"]))
        ax.set_xlabel(f"{key.split('_')[0][1:]} error ({unit})")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("units")
    fig.suptitle("placement error histograms (truth)")
    paths.append(out / "error_hist.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    return paths


def accuracy(units: list[dict[str, Any]]) -> dict[str, Any]:
    """Truth-based placement statistics of a list of per-unit rows."""
    return {"x_um": stats([p["dx_um"] for p in units], SPEC_UM),
            "y_um": stats([p["dy_um"] for p in units], SPEC_UM),
            "theta_deg": stats([p["dtheta_deg"] for p in units], SPEC_DEG)}


def plan_rows(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The runs to make: one per profile (all compensations on), the ablation rows on
    realistic, and the nominal run."""
    rows = [{"label": f"{p}", "profile": p, "nominal": False, "compensation": {}}
            for p in args.profiles]
    if args.ablation:
        names = args.ablation_rows or [n for n, change in ABLATIONS.items() if change]
        rows += [{"label": f"realistic, {name}", "profile": "realistic", "nominal": False,
                  "compensation": ABLATIONS[name]} for name in names]
    if args.nominal:
        rows.append({"label": "realistic, nominal geometry", "profile": "realistic",
                     "nominal": True, "compensation": {}})
    return rows


def _check(acc: dict[str, Any], key: str) -> float | None:
    a = acc[key]
    return None if a["mean"] is None else abs(a["mean"]) + a["three_sigma"]


#: sim tables the benchmark writes itself (a repeat would be a TOML error in the sim)
_OWN_SIM_TABLES = (("world", "wafer"), ("world", "substrate"), ("world", "magazine"))


def _sim_extra(parser: argparse.ArgumentParser, path: str | None) -> str:
    """The text of ``--sim-extra`` (checked: TOML, no table the benchmark writes), or ""."""
    if not path:
        return ""
    try:
        text = Path(path).read_text(encoding="utf-8")
        data = tomllib.loads(text)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        parser.error(f"--sim-extra {path}: {exc}")
    for top, sub in _OWN_SIM_TABLES:
        if sub in data.get(top, {}):
            parser.error(f"--sim-extra {path}: [{top}.{sub}] is written by the benchmark")
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="chipcell end-to-end benchmark")
    parser.add_argument("--units", type=int, default=None,
                        help="dies per job (default 40; 500 with --long)")
    parser.add_argument("--wafers", type=int, default=None,
                        help="wafers in the magazine (default 2; 4 with --long)")
    parser.add_argument("--long", action="store_true",
                        help="the long run: 500 units over 4 wafers with a supply wait of "
                        "--idle-s every 50 units (>= 2 h machine time)")
    parser.add_argument("--idle-every", type=int, default=None,
                        help="a supply wait (operator Hold) after every N placed units "
                        "(default 0 = none; 50 with --long)")
    parser.add_argument("--demo-job", action="store_true",
                        help="run chipcell demo's packaged job (--units dies, default 24) on "
                        "the profile's own wafers and strips instead of the benchmark's")
    parser.add_argument("--warmup-s", type=float, default=0.0,
                        help="machine seconds the homed station idles before it is calibrated "
                        "(a warm-up; default 0: calibrated cold)")
    parser.add_argument("--start-drift-mm", type=float, default=None,
                        help="tolerance (mm) of the fiducial check at Starting (default "
                        "station.toml's 0.010; the drift checks then correct what it let pass)")
    parser.add_argument("--acknowledge", type=int, default=0,
                        help="fault Holds a benchmark operator Unholds after 1 s (default 0: "
                        "the first fault Hold ends the row after 60 s)")
    parser.add_argument("--fault", action="append", default=[], metavar="CLASS=RULE",
                        help="a [faults] entry laid over station.toml's, e.g. "
                        "'communication=retry 5 then hold' (repeatable)")
    parser.add_argument("--idle-s", type=float, default=900.0,
                        help="machine seconds of each supply wait (default 900)")
    parser.add_argument("--profiles", nargs="*", default=["realistic"],
                        choices=("ideal", "realistic", "harsh"),
                        help="one row per profile (none given: only the --ablation rows)")
    parser.add_argument("--ablation", action="store_true",
                        help="also the realistic run with each compensation off in turn")
    parser.add_argument("--ablation-rows", nargs="+", default=None,
                        choices=[n for n, change in ABLATIONS.items() if change],
                        help="with --ablation: only these rows (default all)")
    parser.add_argument("--nominal", action="store_true",
                        help="also a run with design values instead of a calibration")
    parser.add_argument("--seed", type=int, default=1, help="the machine (sim seed)")
    parser.add_argument("--sim-extra", metavar="FILE",
                        help="sim TOML laid over the profile after the benchmark's own sim "
                        "config, e.g. one error model off ('[world.place] enabled = false'); "
                        "it may not repeat [world.wafer], [world.substrate], [world.magazine]")
    parser.add_argument("--time-scale", type=float, default=10.0,
                        help="sim time scale (default 10; the cycle-time ratio means something "
                        "only at 1, software latency is multiplied by it)")
    parser.add_argument("--out", default="bench-e2e")
    args = parser.parse_args(argv)
    units = args.units or (500 if args.long else 24 if args.demo_job else 40)
    wafers = args.wafers or (4 if args.long else 2)
    if not 1 <= wafers <= 99:
        parser.error("--wafers must be 1..99")
    if units < 1:
        parser.error("--units must be >= 1")
    if not args.time_scale > 0:
        parser.error("--time-scale must be > 0")
    idle_every = args.idle_every if args.idle_every is not None else (50 if args.long else 0)
    if idle_every < 0 or not args.idle_s > 0:
        parser.error("--idle-every must be >= 0 and --idle-s > 0")
    if args.warmup_s < 0:
        parser.error("--warmup-s must be >= 0")
    faults: dict[str, str] = {}
    for entry in args.fault:
        name, sep, rule = entry.partition("=")
        if not sep or not name.strip() or not rule.strip():
            parser.error(f"--fault must be CLASS=RULE, got {entry!r}")
        faults[name.strip()] = rule.strip()
    if faults:
        from controller.fault_policy import FaultPolicy, FaultPolicyError

        try:
            FaultPolicy.from_mapping(faults)
        except FaultPolicyError as exc:
            parser.error(f"--fault: {exc}")
    sim_extra = _sim_extra(parser, args.sim_extra)
    if args.acknowledge < 0:
        parser.error("--acknowledge must be >= 0")
    if args.start_drift_mm is not None and not 0 < args.start_drift_mm <= 1:
        parser.error("--start-drift-mm must be in (0, 1] mm")
    # SIGTERM ends the run through the context managers (the sims are stopped)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    for row in plan_rows(args):
        print(f"e2e: {row['label']}: {units} units, {wafers} wafers, seed {args.seed}",
              file=sys.stderr)
        slug = row["label"].replace(", ", "-").replace(" ", "_")
        try:
            run = run_once(slug, row["nominal"], units, args.seed, args.time_scale, out,
                           row["profile"], wafers, row["compensation"], idle_every,
                           args.idle_s, args.warmup_s, args.demo_job, args.start_drift_mm,
                           args.acknowledge, faults, sim_extra)
        except Exception as exc:  # one failed run must not lose the others
            print(f"e2e: {row['label']} failed: {exc!r}", file=sys.stderr)
            failed.append({"label": row["label"], "error": repr(exc)})
            continue
        run["row"] = row["label"]
        runs.append(run)
    plots = plot(runs, out) if runs else []
    summary = {"units_per_job": units, "wafers": wafers, "seed": args.seed,
               "time_scale": args.time_scale,
               "supply_waits": {"every_units": idle_every, "idle_machine_s": args.idle_s},
               "warmup_machine_s": args.warmup_s, "start_drift_mm": args.start_drift_mm,
               "acknowledge_fault_holds": args.acknowledge, "faults": faults,
               "spec": {"xy_um": SPEC_UM, "theta_deg": SPEC_DEG},
               "target": {"xy_um": 5.0, "theta_deg": 0.05},
               "runs": runs, "failed_runs": failed, "plots": [str(p) for p in plots]}
    (out / "e2e.json").write_text(json.dumps(summary, indent=1, default=str))
    print_tables(runs)
    print(f"written: {out / 'e2e.json'}, {', '.join(str(p) for p in plots)}")
    return 1 if failed else 0


def print_tables(runs: list[dict[str, Any]]) -> None:
    """The summary table (one row per run) and the step split of each run, as Markdown."""
    print("| row | status | placed | wafers | machine h (Execute / covered) | drift checks | "
          "x |mean|+3s um | y |mean|+3s um | theta |mean|+3s deg | UPH | cycle p50 s | "
          "physics-limited s | ratio | with measured settle s | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for run in runs:
        acc, tp = run["accuracy_vs_truth"], run["throughput"]
        acked = run.get("fault_holds_acknowledged")
        status = f"{run['status']}" + (f" ({len(acked)} holds acknowledged)" if acked else "")
        print(f"| {run['row']} | {status} | {run['placed']} | "
              f"{len(run['wafers_used'])} | {_f(tp['elapsed_machine_s'] / 3600.0)} / "
              f"{_f(run['covered_machine_h'])} | {run['drift_checks']['n']} | "
              f"{_f(_check(acc, 'x_um'))} | {_f(_check(acc, 'y_um'))} | "
              f"{_f(_check(acc, 'theta_deg'), '.4f')} | {_f(tp['uph_machine'], '.0f')} | "
              f"{_f(tp['cycle_p50_machine_s'], '.3f')} | "
              f"{_f(tp['physics_limited_p50_s'], '.3f')} | "
              f"{_f(tp['actual_over_physics_limited'], '.3f')} | "
              f"{_f(tp['with_measured_settle_p50_s'], '.3f')} | "
              f"{_f(tp['actual_over_with_measured_settle'], '.3f')} |")
    for run in runs:
        tp = run["throughput"]
        print(f"\n{run['row']}: step p50, machine s (cpu: the cycle thread's CPU s, wall)")
        print("| step | actual | profile commanded | of it shaping | in-position window | "
              "exposure, dwell | settle beyond window | of it still window | "
              "rest (software, I/O) | cpu |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for step, row in tp["steps_p50_machine_s"].items():
            print(f"| {step} | {_f(row['actual'], '.3f')} | {_f(row['profile'], '.3f')} | "
                  f"{_f(row.get('shaping'), '.3f')} | "
                  f"{_f(row['window'], '.3f')} | {_f(row['dwell'], '.3f')} | "
                  f"{_f(row['settle_beyond_window'], '.3f')} | "
                  f"{_f(row.get('still'), '.3f')} | "
                  f"{_f(row['rest'], '.3f')} | {_f(row['cpu_wall_s'], '.3f')} |")


def _f(value: Any, spec: str = ".2f") -> str:
    return "n/a" if value is None else format(float(value), spec)


if __name__ == "__main__":
    raise SystemExit(main())
