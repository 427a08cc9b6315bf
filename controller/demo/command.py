"""``chipcell demo``: the main job on embedded defaults, against a simulator it starts itself.

Steps: start ``chipcell-sim --truth-out OUT/truth.json`` (seed, time scale), build the drivers
config from its ready line, calibrate unless ``OUT/calibration.json`` is valid for this station,
run the packaged 24-die job (``--dies N`` places N good dies; inked and missing ones are skipped)
with live progress and the chosen fault profile, then write ``OUT/report.json``,
``OUT/report.md`` and ``OUT/post_place.png`` and print a summary (with the placement error
against the simulator's ground truth). Exit 0 when the job completes; the simulator is stopped
in every case. With ``--flat-field`` the top camera's flat field is measured first over the
simulator's white tile (``OUT/flat-top.npz``, kept while usable) and divided out of every top
frame; a calibration measured with other flat fields is made again.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from controller.demo.fault_profiles import PROFILES, FaultInjector, SimControl, profile


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="chipcell demo", description=__doc__.splitlines()[0])
    p.add_argument("--dies", type=int, default=None, help="good dies to place (default 24)")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="simulator speed-up, machine s per wall s (default 1: real time, so "
                   "UPH and the overhead ratio are meaningful; 10 for a quick run)")
    p.add_argument("--seed", type=int, default=1, help="simulator seed (default 1)")
    p.add_argument("--profile", default="realistic", choices=("ideal", "realistic", "harsh"),
                   help="simulator error profile, passed as chipcell-sim --profile "
                   "(default realistic)")
    p.add_argument("--out", default="chipcell-demo-out", help="output folder")
    p.add_argument("--faults", default="none", choices=sorted(PROFILES),
                   help="fault-injection profile (default none)")
    p.add_argument("--nominal", action="store_true",
                   help="use nominal geometry instead of calibrating (a baseline run)")
    p.add_argument("--recalibrate", action="store_true",
                   help="calibrate even if a valid calibration file is present")
    p.add_argument("--no-progress", action="store_true", help="no live progress line")
    p.add_argument("--opcua", action="store_true",
                   help="serve OPC UA PackML ([opcua], default opc.tcp://127.0.0.1:4840/chipcell/)")
    p.add_argument("--secs", action="store_true",
                   help="serve SECS/GEM, HSMS passive ([secs], default 127.0.0.1:5000)")
    p.add_argument("--serve", action="store_true",
                   help="after the demo job, keep the station up (HMI, API, line adapters) "
                   "for the next recipe, selected and started in the HMI's Job page (or by "
                   "SECS PP-SELECT and START), until Ctrl-C or SIGTERM")
    p.add_argument("--recipes", default=None,
                   help="with --serve: the folder of job.toml recipes to offer (default: the "
                   "packaged controller/defaults/recipes, made for after --dies 4)")
    p.add_argument("--flat-field", action="store_true",
                   help="measure the top camera's flat field over the simulator's white tile "
                   "(OUT/flat-top.npz, unless there) and divide it out of every top frame; "
                   "calibrates again when it was just measured")
    p.add_argument("--mqtt", action="store_true",
                   help="publish units, faults and states to the MQTT broker of [mqtt] "
                   "(default 127.0.0.1:1883, topics chipcell/<station>/...); start the broker "
                   "first, e.g. mosquitto -p 1883")
    return p


def truth_errors(truth: dict[str, Any], units: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Placement error of every placed unit against the simulator's truth (um, deg)."""
    dies = {d["id"]: d for d in truth.get("dies", [])}
    sites = {s["id"]: s for s in truth.get("sites", [])}
    rows = []
    for u in units:
        if u.get("result") != "placed":
            continue
        die, site = dies.get(u["die_id"]), sites.get(u.get("site_id") or "")
        if die is None or site is None:
            continue
        da = (die["angle"] - site["angle"] + 45.0) % 90.0 - 45.0
        rows.append({"die_id": u["die_id"], "wafer_id": u.get("wafer_id"),
                     "site_id": site["id"],
                     "dx_um": (die["x"] - site["x"]) * 1000.0,
                     "dy_um": (die["y"] - site["y"]) * 1000.0, "dtheta_deg": da})
    out: dict[str, Any] = {"n": len(rows), "units": rows}
    for key in ("dx_um", "dy_um", "dtheta_deg"):
        vals = [r[key] for r in rows]
        if len(vals) > 1:
            mean = sum(vals) / len(vals)
            std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1))
            out[key] = {"mean": mean, "std": std, "three_sigma": 3 * std,
                        "abs_mean_plus_3sigma": abs(mean) + 3 * std,
                        "max_abs": max(abs(v) for v in vals)}
    return out


def default_recipes() -> Path:
    """The packaged recipes folder (``controller/defaults/recipes``)."""
    from importlib import resources

    return Path(str(resources.files("controller.defaults") / "recipes"))


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _measure_flat_field(config: Any) -> None:
    """The top camera's flat field over the simulator's white tile, into its
    ``[flat_field]`` file (``chipcell flat-field``'s capture)."""
    from controller.calibration import home_axes
    from controller.flat_field_command import measure
    from drivers.station import Station

    path = config.flat_field.paths["top"]
    station = Station.connect(config.drivers)
    try:
        home_axes(station, lambda line: None)
        flat, level = measure(station, config, "top", path, config.flat_field.frames)
    finally:
        station.close()
    _say(f"flat field of the top camera -> {path} ({config.flat_field.frames} frames at grey "
         f"{level:.0f}; gain {flat.gain.min():.3f}..{flat.gain.max():.3f})")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the demo; returns the exit code (0 complete, 1 job not complete, 2 setup error)."""
    args = _parser().parse_args(list(argv) if argv is not None else None)
    if not args.time_scale > 0:
        _say(f"chipcell demo: --time-scale must be > 0, got {args.time_scale}")
        return 2
    # the CAN libraries warn about every partial TCP read and SDO-configured modes: keep the
    # demo's terminal for the station's own lines
    for noisy in ("can", "canopen"):
        logging.getLogger(noisy).setLevel(logging.ERROR)
    from controller.calibration import home_axes, run_calibration
    from controller.calibration_model import (
        CalibrationFileError,
        load_calibration,
        save_calibration,
    )
    from controller.config import FlatFieldConfig, load_default_station_config
    from controller.demo.ready import SIM_WHITE_TILE_XY, sim_drivers
    from controller.demo.sim_process import SimLaunchError, SimSubprocess
    from controller.flat_fields import (
        FlatFieldFileError,
        calibration_mismatch,
        configured_flat_field_ids,
        install_flat_fields,
        load_flat_field,
    )
    from controller.job.recipe import load_default_job
    from controller.job.run import JobStartError, run_job, serve_station
    from controller.report import build_report, render_summary, write_report
    from drivers.station import Station
    from vision.flat_field import FlatFieldError

    if args.recipes and not args.serve:
        _say("chipcell demo: --recipes needs --serve")
        return 2
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    triggers = profile(args.faults)
    job = load_default_job(args.dies)
    for stale in out.glob("journal.sqlite*"):
        stale.unlink()
    truth_path = out / "truth.json"
    try:
        sim = SimSubprocess(["--seed", str(args.seed), "--time-scale", str(args.time_scale),
                             "--profile", args.profile, "--truth-out", str(truth_path)],
                            log_path=out / "sim.log")
    except SimLaunchError as exc:
        _say(f"chipcell demo: {exc} (see {out / 'sim.log'})")
        return 2
    control: SimControl | None = None
    injector: FaultInjector | None = None
    try:
        ready = sim.ready
        _say(f"simulator ready (pid {ready.get('pid')}, time scale {args.time_scale:g}, "
             f"seed {args.seed}, profile {args.profile})")
        config = load_default_station_config(out)
        config = dataclasses.replace(config, drivers=sim_drivers(ready))
        if args.opcua:
            config = dataclasses.replace(config, opcua=config.opcua.model_copy(
                update={"enabled": True}))
        if args.secs:
            config = dataclasses.replace(config, secs=config.secs.model_copy(
                update={"enabled": True}))
        if args.mqtt:
            config = dataclasses.replace(config, mqtt=config.mqtt.model_copy(
                update={"enabled": True}))
            _say(f"MQTT: mqtt://{config.mqtt.host}:{config.mqtt.port} topics "
                 f"{config.mqtt.topic_prefix}/{config.station_id}/unit|unit_update|fault|state")
        cal_path = config.calibration.path
        fresh_flat = False
        if args.flat_field:
            config = dataclasses.replace(config, flat_field=FlatFieldConfig(
                paths={"top": out / "flat-top.npz"}, top_target_xy=SIM_WHITE_TILE_XY))
            flat_path = config.flat_field.paths["top"]
            fresh_flat = not flat_path.exists()
            if not fresh_flat:
                try:
                    load_flat_field(flat_path, "top", config.geometry.top_image_size)
                except FlatFieldFileError as exc:
                    _say(f"{exc}: measuring it again")
                    fresh_flat = True
            if fresh_flat:
                try:
                    _measure_flat_field(config)
                except FlatFieldError as exc:
                    _say(f"chipcell demo: no flat field: {exc}")
                    return 2
        if not args.nominal:
            cal = None
            if not args.recalibrate and not fresh_flat:
                try:
                    cal = load_calibration(cal_path, config.station_id,
                                           config.calibration.max_age_s)
                    mismatch = calibration_mismatch(cal, configured_flat_field_ids(config))
                    if mismatch:
                        _say(f"calibration needed: {mismatch}")
                        cal = None
                    else:
                        _say(f"calibration {cal_path} is valid: not recalibrating")
                except CalibrationFileError as exc:
                    _say(f"calibration needed: {exc}")
            if cal is None:
                t0 = time.monotonic()
                station = Station.connect(config.drivers)  # type: ignore[arg-type]
                try:
                    install_flat_fields(station, config)
                    home_axes(station, lambda line: None)
                    cal = run_calibration(station, config.geometry, _say,
                                          station_id=config.station_id,
                                          time_scale=args.time_scale)
                finally:
                    station.close()
                save_calibration(cal, cal_path)
                _say(f"calibrated in {time.monotonic() - t0:.1f} s -> {cal_path}")
        control_ep = ready["control"]
        control = SimControl(control_ep["host"], int(control_ep["port"]))
        injector = FaultInjector(triggers, control.send, log=_say)
        t0 = time.monotonic()

        def finish(result: Any) -> int:
            """Report the demo job; its exit code."""
            wall = time.monotonic() - t0
            assert injector is not None
            injector.close()
            truth = json.loads(truth_path.read_text()) if truth_path.exists() else {}
            report = build_report(
                result.units, result.faults, elapsed_s=result.elapsed_s or wall,
                time_scale=args.time_scale,
                meta={**result.meta, "seed": args.seed, "sim_profile": args.profile,
                      "faults_profile": args.faults,
                      "status": result.status, "dies_wanted": job.die_count},
            )
            report["truth"] = truth_errors(truth, result.units)
            report["events"] = result.events
            paths = write_report(report, out)
            print(render_summary(report))
            t = report["truth"]
            if t.get("dx_um"):
                check = {k: t[k]["abs_mean_plus_3sigma"]
                         for k in ("dx_um", "dy_um", "dtheta_deg")}
                wafers = sorted({str(u.get("wafer_id")) for u in result.units
                                 if u.get("result") == "placed"})
                print(f"placement vs truth (sim, {t['n']} placed on {len(wafers)} wafer(s) "
                      f"{', '.join(wafers)}): |mean| + 3 sigma x {check['dx_um']:.2f} um, "
                      f"y {check['dy_um']:.2f} um, theta {check['dtheta_deg']:.4f} deg")
                print(f"truth (sim): 3 sigma x {t['dx_um']['three_sigma']:.2f} um, "
                      f"y {t['dy_um']['three_sigma']:.2f} um, "
                      f"theta {t['dtheta_deg']['three_sigma']:.4f} deg; max |dx| "
                      f"{t['dx_um']['max_abs']:.2f} um, |dy| {t['dy_um']['max_abs']:.2f} um")
            print(f"simulator profile: {args.profile}")
            print(f"report: {paths['markdown']}  {paths['json']}  {paths['plot']}")
            print(f"job {result.status}: {result.message}", flush=True)
            return 0 if result.status == "complete" else 1

        if args.serve:
            from controller.config import with_recipe_folder

            folder = Path(args.recipes) if args.recipes else default_recipes()
            try:
                config = with_recipe_folder(config, folder)
            except ValueError as exc:
                _say(f"chipcell demo: {exc}")
                return 2
            codes: list[int] = []

            def on_result(done: Any, result: Any) -> None:
                if not codes and done.job_id == job.job_id:
                    codes.append(finish(result))
                    _say(f"station up for the next recipe ({folder}): select and start one "
                         "in the HMI's Job page; Ctrl-C ends")

            try:
                serve_station(config, first=job, start=True, nominal=args.nominal,
                              time_scale=args.time_scale, observers=[injector],
                              on_ready=lambda sup: injector.attach(sup.sm),
                              progress=not args.no_progress, say=_say, on_result=on_result)
            except JobStartError as exc:
                _say(f"chipcell demo: {exc}")
                return 2
            return codes[0] if codes else 1
        try:
            result = run_job(config, job, nominal=args.nominal, time_scale=args.time_scale,
                             observers=[injector], on_ready=injector.attach,
                             progress=not args.no_progress, say=_say,
                             operator_timeout_s=60.0)
        except JobStartError as exc:
            _say(f"chipcell demo: {exc}")
            return 2
        return finish(result)
    finally:
        if injector is not None:
            injector.close()
        if control is not None:
            control.close()
        sim.close()


if __name__ == "__main__":
    raise SystemExit(main())
