"""How fast the station stops, on the wire: the sim's motion log, in machine ms.

Run::

    python -m benchmarks.stop_reaction                 # 20 trials per in-process case, 5 per
                                                       # process case, every mode
    python -m benchmarks.stop_reaction --trials 5 --process-trials 2 --modes produce

Cases (each against a fresh ``chipcell-sim`` at time scale 1, so machine time = wall time):

- ``abort``: ``StateMachine.command(Abort)`` from another thread in the middle of a long X
  move (|target - from| > 50 mm, X at speed) of a job run by
  :func:`controller.job.run.run_job`; the cause's time is the sim's clock read just before
  the command (so the figure includes one control round trip, ~1 ms).
- ``door``: the sim's door input opened (``{"cmd": "fault", "kind": "door", "open": true}``)
  at the same moment; the cause's time is the fault entry's. The interlocks' ``poll_s`` and
  ``debounce_s`` set this one: ``--poll-s`` / ``--debounce-s`` (default: the packaged
  station.toml's).
- ``estop``: the sim's e-stop pressed, likewise. The sim's drives stop on the e-stop by
  themselves (a hard-wired circuit); the controller's Abort follows.
- ``sigkill``, ``sigstop``: a ``chipcell run`` subprocess killed / stopped mid-move (X
  commanded at ``--slow-mm-s`` so the move outlasts the watchdog); the drives' communication
  watchdogs stop them: the figure is the signal -> X ``stop`` (kind ``watchdog``). The
  watchdog is 0.5 s for these trials (``[drivers.axes.*] watchdog_s``, a real station's
  default; the simulator's own station config uses 1.0 s).
- ``sigterm``: likewise with SIGTERM; the controller's own make-safe quick-stops the drives.

Per case: ``stop`` = cause -> the ``stop`` event on X, ``rest`` = cause -> X at standstill
(machine ms), median and max over the trials. The in-process cases use one job per mode and
recover between trials (Unhold, or Clear / Reset / Start), so each trial stops a different
move of the same job. Prints a table and, with ``--json FILE``, writes the trials.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import signal
import statistics
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from controller.config import StationConfig
from controller.job.recipe import Job
from controller.job.result import JobResult
from controller.job.run import run_job
from controller.station.states import Command, CommandRefused, Mode, State, StateMachine
from tests.integration.job_support import (
    calibration_for,
    chipcell_run,
    job_data,
    job_with,
    station_config,
    station_data,
    toml_text,
)
from tests.support.simproc import SimProcess

SEED = 1
LONG_MM = 50.0  # a move longer than this is "long"
POLL_S = 0.01  # how often the watcher polls the sim's control endpoint (wall s); faster
# polling loads the sim (a TCP connection and a JSON reply each) and delays its drives' replies

__all__ = [
    "JobThread",
    "Reaction",
    "SimWire",
    "react",
    "run_process_trial",
    "write_process_files",
]


class SimWire:
    """What the sim's control endpoint tells about its axes (machine time, s)."""

    def __init__(self, sim: SimProcess) -> None:
        self.sim = sim

    def _ask(self, request: dict[str, Any]) -> dict[str, Any]:
        reply = self.sim.control(request)
        if not reply.get("ok"):
            raise RuntimeError(f"sim refused {request}: {reply.get('error')}")
        return reply

    def now(self) -> float:
        """The sim's machine time (s)."""
        return float(self._ask({"cmd": "time"})["t"])

    def events(self, axis: str, since: float = 0.0) -> list[dict[str, Any]]:
        """Motion log events of ``axis`` at ``t >= since``."""
        reply = self._ask({"cmd": "motion_log", "axis": axis, "since": since})
        events: list[dict[str, Any]] = reply["axes"][axis]
        return events

    def axis_status(self, axis: str) -> dict[str, Any]:
        status: dict[str, Any] = self._ask({"cmd": "status"})["axes"][axis]
        return status

    def fault(self, kind: str, **keys: Any) -> float:
        """Inject a fault; the machine time of its entry."""
        return float(self._ask({"cmd": "fault", "kind": kind, **keys})["entry"]["t"])

    def wait_long_move(self, axis: str, since: float, timeout: float,
                       while_: Callable[[], bool] = lambda: True,
                       min_mm: float = LONG_MM,
                       check: Callable[[], None] = lambda: None,
                       descending: bool = False) -> dict[str, Any]:
        """The first ``move`` of ``axis`` at ``t >= since`` longer than ``min_mm`` (towards
        lower positions only, if ``descending``) that is still under way (no ``stop`` /
        ``rest`` after it) while ``while_()`` holds; then wait until the axis is at (0.95 of)
        the commanded speed. TimeoutError otherwise; ``check()`` runs at every poll and may
        raise to give up early."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            check()
            events = self.events(axis, since)
            for i, e in enumerate(events):
                if e["event"] != "move" or e.get("detail") != "move":
                    continue
                if abs(e["target"] - e["from"]) <= min_mm or (
                        descending and e["target"] >= e["from"]):
                    continue
                if any(later["event"] in ("stop", "rest") for later in events[i + 1:]):
                    since = e["t"] + 1e-9  # over already: look for the next one
                    continue
                if not while_():
                    since = e["t"] + 1e-9
                    continue
                if self._at_speed(axis, e, deadline):
                    return e
                since = e["t"] + 1e-9
            time.sleep(POLL_S)
        raise TimeoutError(f"no move of {axis} longer than {min_mm} mm within {timeout} s")

    def _at_speed(self, axis: str, move: Mapping[str, Any], deadline: float) -> bool:
        want = 0.95 * abs(float(move["velocity"]))
        while time.monotonic() < deadline:
            s = self.axis_status(axis)
            if not s["moving"]:
                return False
            if abs(s["velocity"]) >= want:
                return True
            time.sleep(POLL_S)
        return False

    def wait_stop(self, axis: str, since: float, timeout: float
                  ) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
        """The first ``stop`` of ``axis`` at ``t >= since`` and the ``rest`` after it (or the
        first ``rest`` if the axis arrived without a stop); ``None`` for what never came
        within ``timeout`` wall s."""
        deadline = time.monotonic() + timeout
        stop: dict[str, Any] | None = None
        while True:
            for e in self.events(axis, since):
                if e["event"] == "stop" and stop is None:
                    stop = e
                elif e["event"] == "rest" and (stop is None or e["t"] >= stop["t"]):
                    return stop, e
            if time.monotonic() > deadline:
                return stop, None
            time.sleep(POLL_S)


@dataclasses.dataclass(frozen=True)
class Reaction:
    """One stop on the wire: ``cause_t`` -> the X ``stop`` event and the ``rest`` after it
    (machine s; ``None`` when absent), the stop's ``kind`` and the speed it stopped from."""

    case: str
    mode: str
    cause_t: float
    stop_t: float | None
    rest_t: float | None
    kind: str | None
    speed: float | None

    @property
    def stop_ms(self) -> float | None:
        return None if self.stop_t is None else (self.stop_t - self.cause_t) * 1000.0

    @property
    def rest_ms(self) -> float | None:
        return None if self.rest_t is None else (self.rest_t - self.cause_t) * 1000.0

    def describe(self) -> str:
        def ms(v: float | None) -> str:
            return "none" if v is None else f"{v:.1f} ms"
        return (f"{self.case} in {self.mode}: stop command {ms(self.stop_ms)} "
                f"({self.kind}, from {self.speed} mm/s), standstill {ms(self.rest_ms)}")


def react(wire: SimWire, case: str, mode: str, cause: Callable[[], float],
          since: float, *, axis: str = "x", timeout: float = 30.0,
          while_: Callable[[], bool] = lambda: True) -> Reaction:
    """Wait for a long move of ``axis`` (at ``t >= since``, while ``while_()``), fire
    ``cause()`` (returns its machine time) and read the stop that follows off the wire."""
    wire.wait_long_move(axis, since, timeout, while_)
    t0 = cause()
    stop, rest = wire.wait_stop(axis, t0, 3.0)
    return Reaction(case, mode, t0, None if stop is None else float(stop["t"]),
                    None if rest is None else float(rest["t"]),
                    None if stop is None else str(stop["kind"]),
                    None if stop is None else abs(float(stop["velocity"])))


# ---- a job in this process ----------------------------------------------------------------


class JobThread:
    """``run_job(config, job, machine=machine)`` in a thread; on exit the job is aborted if it
    still runs and the thread joined (RuntimeError if it does not end in ``join_s``)."""

    def __init__(self, config: StationConfig, job: Job, machine: StateMachine, *,
                 operator_timeout_s: float = 3.0, join_s: float = 60.0,
                 nominal: bool = False) -> None:
        self.machine = machine
        self._nominal = nominal
        self.result: JobResult | None = None
        self.error: BaseException | None = None
        self._join_s = join_s
        self._thread = threading.Thread(target=self._run, args=(config, job, operator_timeout_s),
                                        name="stop-reaction-job", daemon=True)

    def _run(self, config: StationConfig, job: Job, operator_timeout_s: float) -> None:
        try:
            self.result = run_job(config, job, machine=self.machine, say=lambda line: None,
                                  operator_timeout_s=operator_timeout_s, api=False,
                                  progress=False, nominal=self._nominal)
        except BaseException as exc:  # reported by the caller
            self.error = exc

    def __enter__(self) -> JobThread:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.end()

    def end(self) -> JobResult | None:
        """Abort the job if it still runs, wait for it; its result."""
        if self._thread.is_alive():
            with contextlib.suppress(CommandRefused):
                self.machine.command(Command.ABORT, "benchmark: end of the job")
        self._thread.join(self._join_s)
        if self._thread.is_alive():
            raise RuntimeError(f"the job did not end within {self._join_s} s")
        return self.result

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()


def command_until(machine: StateMachine, cmd: Command, timeout: float) -> None:
    """Issue ``cmd`` until it is accepted (an interlock's debounced release refuses it at
    first); CommandRefused after ``timeout`` wall s."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            machine.command(cmd, "benchmark")
            return
        except CommandRefused:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def back_to_execute(machine: StateMachine, wire: SimWire, case: str,
                    timeout: float = 20.0) -> None:
    """Undo ``case``'s cause and bring the job back to Execute."""
    if case == "door":
        wire.fault("door", open=False)
    elif case == "estop":
        wire.fault("estop", on=False)
    state = machine.wait_for({State.HELD, State.STOPPED, State.ABORTED}, timeout)
    if state is State.HELD:
        command_until(machine, Command.UNHOLD, timeout)
    else:
        if state is State.ABORTED:
            command_until(machine, Command.CLEAR, timeout)
            machine.wait_for(State.STOPPED, timeout)
        command_until(machine, Command.RESET, timeout)
        machine.wait_for(State.IDLE, timeout)
        command_until(machine, Command.START, timeout)
    machine.wait_for(State.EXECUTE, timeout)


def cause_for(case: str, machine: StateMachine, wire: SimWire) -> Callable[[], float]:
    """The function that fires ``case`` and returns its machine time."""
    if case == "door":
        return lambda: wire.fault("door", open=True)
    if case == "estop":
        return lambda: wire.fault("estop", on=True)
    if case == "abort":
        def abort() -> float:
            t0 = wire.now()
            machine.command(Command.ABORT, "benchmark: abort mid-move")
            return t0
        return abort
    raise ValueError(f"unknown in-process case {case!r}")


def in_process_trials(folder: Path, mode: Mode, cases: Sequence[str], trials: int,
                      poll_s: float | None, debounce_s: float | None,
                      say: Callable[[str], None], nominal: bool = True) -> list[Reaction]:
    """``trials`` of every case, taking turns, on one job in ``mode`` on one sim
    (``nominal``: on design geometry, no calibration; stopping does not need one)."""
    if not nominal:
        calibration_for(SEED, folder)
    machine = StateMachine(mode=mode)
    out: list[Reaction] = []
    with SimProcess("--seed", str(SEED), "--time-scale", "1") as sim:
        wire = SimWire(sim)
        config = station_config(folder, sim.ready)
        changes = {k: v for k, v in (("poll_s", poll_s), ("debounce_s", debounce_s))
                   if v is not None}
        if changes:
            config = dataclasses.replace(
                config, interlocks=config.interlocks.model_copy(update=changes))
        job = job_with(40)
        with JobThread(config, job, machine, operator_timeout_s=30.0,
                       nominal=nominal) as run:
            machine.wait_for(State.EXECUTE, 60.0)
            since = wire.now()
            for _ in range(trials):
                for case in cases:
                    r = react(wire, case, mode.value, cause_for(case, machine, wire), since,
                              while_=lambda: machine.state is State.EXECUTE and run.alive)
                    say(r.describe())
                    out.append(r)
                    since = r.cause_t
                    back_to_execute(machine, wire, case)
    return out


# ---- a `chipcell run` subprocess ----------------------------------------------------------


def write_process_files(folder: Path, ready: Mapping[str, Any], *, dies: int = 4,
                        xy_mm_s: float | None = None, watchdog_s: float | None = None,
                        calibrate: bool = False, z_mm_s: float | None = None
                        ) -> tuple[Path, Path]:
    """station.toml ([drivers] from the sim's ready line, API on an ephemeral port, X/Y at
    ``xy_mm_s``, Z at ``z_mm_s`` and every drive's ``watchdog_s`` if given) and job.toml for
    ``chipcell run`` in ``folder``; with ``calibrate``, a calibration file too (else run with
    ``--nominal``)."""
    folder.mkdir(parents=True, exist_ok=True)
    if calibrate:
        calibration_for(SEED, folder)
    data = station_data(ready)
    data["api"]["port"] = 0
    if xy_mm_s is not None:
        for name in ("x", "y"):
            data["drivers"]["axes"][name]["default_velocity"] = xy_mm_s
    if z_mm_s is not None:
        data["drivers"]["axes"]["z"]["default_velocity"] = z_mm_s
    if watchdog_s is not None:
        for axis in data["drivers"]["axes"].values():
            axis["watchdog_s"] = watchdog_s
    station = folder / "station.toml"
    station.write_text(toml_text(data))
    job = folder / "job.toml"
    job.write_text(toml_text(job_data(dies)))
    return station, job


class Output:
    """Drains a subprocess's stdout into a list of lines (a thread)."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._drain, args=(proc,), daemon=True,
                                        name="chipcell-run-output")
        self._thread.start()

    def _drain(self, proc: subprocess.Popen[bytes]) -> None:
        if proc.stdout is None:
            return
        for raw in proc.stdout:
            self.lines.append(raw.decode(errors="replace").rstrip())

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)

    @property
    def text(self) -> str:
        return "\n".join(self.lines)


@contextlib.contextmanager
def chipcell_process(station: Path, job: Path, *extra: str
                     ) -> Iterator[tuple[subprocess.Popen[bytes], Output]]:
    """``chipcell run`` as a subprocess; on exit it is continued, killed and reaped."""
    proc = chipcell_run(station, job, "--no-api", "--no-progress", *extra)
    out = Output(proc)
    try:
        yield proc, out
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGCONT)
                proc.kill()
        proc.wait(timeout=10)
        out.join(5)
        if proc.stdout is not None:
            proc.stdout.close()


@dataclasses.dataclass
class ProcessTrial:
    """One signal to a ``chipcell run``: the X reaction, the axes' status once settled, the
    exit code (``None`` if still running when read), the truth's nozzle before and after,
    the process output."""

    reaction: Reaction
    axes: dict[str, dict[str, Any]]
    logs: dict[str, list[dict[str, Any]]]
    returncode: int | None
    nozzle_before: dict[str, Any]
    nozzle_after: dict[str, Any]
    output: str


def _nozzle(sim: SimProcess) -> dict[str, Any]:
    nozzle: dict[str, Any] = sim.truth()["nozzle"]
    return nozzle


def run_process_trial(folder: Path, sig: signal.Signals, *, xy_mm_s: float = 100.0,
                      settle_s: float = 1.5, carrying: bool = True,
                      watchdog_s: float | None = None, nominal: bool = True,
                      axis: str = "x", min_mm: float = LONG_MM, descending: bool = False,
                      z_mm_s: float | None = None) -> ProcessTrial:
    """Start a sim and ``chipcell run``; send ``sig`` mid-way through a move of ``axis``
    longer than ``min_mm`` (``descending``: downwards only; with a die on the nozzle if
    ``carrying``); read the reaction of that axis, wait ``settle_s`` wall s (the watchdogs
    trip meanwhile) and the axes' status and logs. ``watchdog_s``: every drive's (default
    the packaged station.toml's); ``z_mm_s``: Z's speed; ``nominal``: ``chipcell run
    --nominal``, no calibration needed. The process is continued, killed and reaped before
    this returns; so is the sim."""
    with SimProcess("--seed", str(SEED), "--time-scale", "1", truth=True) as sim:
        wire = SimWire(sim)
        station, job = write_process_files(folder, sim.ready, xy_mm_s=xy_mm_s,
                                           watchdog_s=watchdog_s, calibrate=not nominal,
                                           z_mm_s=z_mm_s)
        with chipcell_process(station, job, *(["--nominal"] if nominal else [])) as (proc,
                                                                                   out):

            def alive() -> None:
                if proc.poll() is not None:
                    out.join(5)
                    raise RuntimeError(f"chipcell run exited ({proc.returncode}) before the "
                                       f"move:\n{out.text}")

            def ready() -> bool:
                return not carrying or _nozzle(sim).get("carrying") is not None

            try:
                wire.wait_long_move(axis, 0.0, 90.0, ready, min_mm, check=alive,
                                    descending=descending)
            except TimeoutError as exc:
                raise TimeoutError(f"{exc}; chipcell run said:\n{out.text}") from exc
            before = _nozzle(sim)
            t0 = wire.now()
            proc.send_signal(sig)
            stop, rest = wire.wait_stop(axis, t0, 3.0)
            if sig is signal.SIGTERM:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=20)
            time.sleep(max(0.0, settle_s - (wire.now() - t0)))
            code = proc.poll()
            axes = {a: wire.axis_status(a) for a in ("x", "y", "z", "theta")}
            logs = {a: wire.events(a, t0) for a in ("x", "y", "z", "theta")}
        after = _nozzle(sim)
        out.join(5)
        reaction = Reaction(sig.name.lower(), "produce", t0,
                            None if stop is None else float(stop["t"]),
                            None if rest is None else float(rest["t"]),
                            None if stop is None else str(stop["kind"]),
                            None if stop is None else abs(float(stop["velocity"])))
        return ProcessTrial(reaction, axes, logs, code, before, after, out.text)


# ---- the table ----------------------------------------------------------------------------


def table(reactions: Sequence[Reaction]) -> str:
    """Median and max of stop and standstill per (case, mode), machine ms."""
    groups: dict[tuple[str, str], list[Reaction]] = {}
    for r in reactions:
        groups.setdefault((r.case, r.mode), []).append(r)
    lines = ["| case | mode | n | cause -> X stop: median / max | cause -> X standstill: "
             "median / max | stop kinds | missed |",
             "|---|---|---|---|---|---|---|"]
    for (case, mode), rs in groups.items():
        stops = [r.stop_ms for r in rs if r.stop_ms is not None]
        rests = [r.rest_ms for r in rs if r.rest_ms is not None and r.stop_ms is not None]
        kinds = ", ".join(sorted({str(r.kind) for r in rs if r.kind}))

        def mm(v: list[float]) -> str:
            return f"{statistics.median(v):.1f} / {max(v):.1f} ms" if v else "-"
        lines.append(f"| {case} | {mode} | {len(rs)} | {mm(stops)} | {mm(rests)} | {kinds} "
                     f"| {len(rs) - len(stops)} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.stop_reaction",
                                description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--trials", type=int, default=20, help="trials per in-process case")
    p.add_argument("--process-trials", type=int, default=5,
                   help="trials per signal case (a sim and a chipcell run each)")
    p.add_argument("--modes", nargs="+", default=["produce", "maintenance", "manual"],
                   choices=["produce", "maintenance", "manual"])
    p.add_argument("--cases", nargs="+",
                   default=["abort", "door", "estop", "sigterm", "sigkill", "sigstop"],
                   choices=["abort", "door", "estop", "sigterm", "sigkill", "sigstop"])
    p.add_argument("--poll-s", type=float, help="[interlocks] poll_s (default: station.toml)")
    p.add_argument("--debounce-s", type=float,
                   help="[interlocks] debounce_s (default: station.toml)")
    p.add_argument("--slow-mm-s", type=float, default=100.0,
                   help="X/Y speed in the signal cases, mm/s (default 100)")
    p.add_argument("--json", help="write every trial to this file")
    p.add_argument("--quiet", action="store_true", help="print only the table")
    args = p.parse_args(argv)
    if args.trials < 1 or args.process_trials < 0:
        p.error("--trials must be >= 1 and --process-trials >= 0")

    def say(line: str) -> None:
        if not args.quiet:
            print(line, flush=True)

    reactions: list[Reaction] = []
    failed: list[str] = []
    in_proc = [c for c in args.cases if c in ("abort", "door", "estop")]
    signals = [c for c in args.cases if c.startswith("sig")]
    with tempfile.TemporaryDirectory(prefix="stop-reaction-") as tmp:
        root = Path(tmp)
        if in_proc:
            for mode in args.modes:
                reactions += in_process_trials(root / mode, Mode.parse(mode), in_proc,
                                               args.trials, args.poll_s, args.debounce_s, say)
        for name in signals:
            sig = signal.Signals[name.upper()]
            for i in range(args.process_trials):
                try:
                    trial = run_process_trial(root / f"{name}-{i}", sig,
                                              xy_mm_s=args.slow_mm_s, watchdog_s=0.5)
                except (TimeoutError, RuntimeError) as exc:  # the next trial may work
                    failed.append(f"{name} trial {i + 1}: {str(exc)[-500:]}")
                    say(failed[-1])
                    continue
                say(trial.reaction.describe())
                reactions.append(trial.reaction)
    print(f"stop reaction, machine ms (sim time scale 1, seed {SEED}); interlocks poll_s "
          f"{args.poll_s or 'default'}, debounce_s {args.debounce_s or 'default'}")
    print(table(reactions))
    for line in failed:
        print(f"trial not measured: {line.splitlines()[0]}")
    if args.json:
        Path(args.json).write_text(json.dumps(
            [{**dataclasses.asdict(r), "stop_ms": r.stop_ms, "rest_ms": r.rest_ms}
             for r in reactions], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
