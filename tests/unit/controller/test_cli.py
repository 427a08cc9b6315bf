"""The chipcell CLI: API client commands against a real loopback API, delegation to the
run / demo / calibrate modules, and one-line user errors with exit code 2."""

from __future__ import annotations

import json
import sys
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.api import ControlApi
from controller.cli import main
from controller.config import default_station_text
from controller.job.recipe import default_job_path
from controller.station.states import State, StateMachine


@pytest.fixture
def served() -> Iterator[tuple[StateMachine, list[str]]]:
    machine = StateMachine()
    with ControlApi(machine) as api:
        yield machine, ["--host", "127.0.0.1", "--port", str(api.port)]


def test_status_prints_state(served: tuple[StateMachine, list[str]], capsys: Any) -> None:
    _, opts = served
    assert main(["status", *opts], environ={}) == 0
    out = capsys.readouterr().out
    assert "state: Stopped" in out and "commands: Reset, Abort" in out


def test_status_json(served: tuple[StateMachine, list[str]], capsys: Any) -> None:
    _, opts = served
    assert main(["status", "--json", *opts], environ={}) == 0
    assert '"state": "Stopped"' in capsys.readouterr().out


def test_commands_change_the_state(served: tuple[StateMachine, list[str]], capsys: Any) -> None:
    machine, opts = served
    assert main(["reset", *opts], environ={}) == 0
    assert machine.state == State.RESETTING
    assert "Reset accepted: state Resetting" in capsys.readouterr().out
    machine.complete_transition()
    assert main(["start", *opts], environ={}) == 0
    assert machine.state == State.STARTING


def test_refused_command_is_a_one_line_error(
    served: tuple[StateMachine, list[str]], capsys: Any
) -> None:
    machine, opts = served
    assert main(["unhold", *opts], environ={}) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("chipcell: error: Unhold refused in state Stopped")
    assert "\n" not in err and "Traceback" not in err
    assert machine.state == State.STOPPED


def test_status_watch_ends_in_a_final_state(capsys: Any) -> None:
    machine = StateMachine(initial=State.COMPLETE)
    with ControlApi(machine) as api:
        assert main(["status", "--watch", "--port", str(api.port)], environ={}) == 0
    assert capsys.readouterr().out.startswith("Complete | 0/0 units")


def test_port_from_environment(served: tuple[StateMachine, list[str]]) -> None:
    machine, opts = served
    env = {"CHIPCELL_API_HOST": "127.0.0.1", "CHIPCELL_API_PORT": opts[-1]}
    assert main(["abort"], environ=env) == 0
    assert machine.state == State.ABORTING


def test_api_from_station_config(served: tuple[StateMachine, list[str]], tmp_path: Path) -> None:
    machine, opts = served
    path = tmp_path / "station.toml"
    path.write_text(default_station_text().replace("port = 8765", f"port = {opts[-1]}"))
    assert main(["mode", "manual", "--config", str(path)], environ={}) == 0
    assert machine.mode.value == "Manual"


def test_token_is_sent(capsys: Any) -> None:
    machine = StateMachine()
    with ControlApi(machine, token="tok") as api:
        opts = ["--port", str(api.port)]
        assert main(["reset", *opts], environ={}) == 2
        assert "bearer token" in capsys.readouterr().err
        assert main(["reset", *opts], environ={"CHIPCELL_TOKEN": "tok"}) == 0
    assert machine.state == State.RESETTING


def test_unreachable_api(capsys: Any, unused_port: int) -> None:
    assert main(["status", "--port", str(unused_port), "--timeout", "2"], environ={}) == 2
    assert "no chipcell control API at http://127.0.0.1:" in capsys.readouterr().err


@pytest.fixture
def unused_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_bad_port_values(capsys: Any) -> None:
    assert main(["status", "--port", "0"], environ={}) == 2
    assert main(["status"], environ={"CHIPCELL_API_PORT": "http"}) == 2
    err = capsys.readouterr().err
    assert "--port: must be 1..65535" in err and "CHIPCELL_API_PORT" in err


def fake_module(monkeypatch: pytest.MonkeyPatch, name: str, **attrs: Any) -> types.ModuleType:
    module = types.ModuleType(name)
    for key, value in attrs.items():
        setattr(module, key, value)
    monkeypatch.setitem(sys.modules, name, module)
    return module


#: the ready line of `chipcell-sim --config controller/defaults/sim_fixed_ports.toml`
READY_LINE = (
    '{"event": "ready", "pid": 27987, "time_scale": 1.0, "seed": 0, "modbus": {"tcp": {"host": '
    '"127.0.0.1", "port": 41502}, "rtu": {"port": "/tmp/chipcell-sim/modbus-rtu", "baudrate": 1'
    '15200}, "devices": {"x": 1, "y": 2}}, "can": {"socketcand": {"host": "127.0.0.1", "port": '
    '41529, "channel": "can0"}, "slcan": {"port": "/tmp/chipcell-sim/slcan"}, "bitrate": 500000'
    ', "nodes": {"z": 3, "theta": 4}, "eds": "/work/main/drivers/protocol/cia402_axis.eds"}, "i'
    'o": {"port": "/tmp/chipcell-sim/io", "baudrate": 115200}, "camera": {"host": "127.0.0.1", '
    '"port": 41530}, "control": {"host": "127.0.0.1", "port": 41531}}'
)


def _ready() -> dict[str, Any]:
    from drivers.canopen_axis import default_eds

    ready = json.loads(READY_LINE)
    ready["can"]["eds"] = str(default_eds())  # where this checkout keeps it
    return ready


def test_run_checks_both_files_then_delegates(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    calls: list[dict[str, Any]] = []

    def run_job(config: Any, job: Any, **kw: Any) -> Any:
        calls.append({"config": config, "job": job, **kw})
        return types.SimpleNamespace(status="complete", exit_code=0, message="24 placed")

    fake_module(monkeypatch, "controller.job.run", run_job=run_job)
    station = tmp_path / "station.toml"
    station.write_text(default_station_text())
    args = ["run", "--config", str(station), "--job", str(default_job_path())]
    assert main([*args, "--resume"], environ={}) == 0
    (kw,) = calls
    assert kw["resume"] is True and kw["time_scale"] == 1.0 and kw["api"] is True
    assert kw["config"].station_id == "sim-1" and kw["job"].job_id == "demo-24"
    assert kw["config"].drivers is None  # the packaged station.toml has no [drivers]


def test_run_ready_takes_the_simulators_endpoints_and_time_scale(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    calls: list[dict[str, Any]] = []
    fake_module(monkeypatch, "controller.job.run",
                run_job=lambda config, job, **kw: calls.append({"config": config, **kw}))
    station = tmp_path / "station.toml"
    station.write_text(default_station_text())
    ready = _ready()
    ready["time_scale"] = 10.0
    (tmp_path / "ready.json").write_text(json.dumps(ready) + "\n")
    args = ["run", "--config", str(station), "--job", str(default_job_path()),
            "--ready", str(tmp_path / "ready.json")]
    assert main(args, environ={}) == 0
    (kw,) = calls
    assert kw["time_scale"] == 10.0
    assert kw["config"].drivers.axes["x"].modbus.port == 41502
    assert kw["config"].drivers.can.port == 41529


@pytest.mark.parametrize("text, why", [
    ("", "the file is empty"), ("not json\n", "first line is not JSON"),
    ('{"event": "log"}\n', "not the simulator's ready line"),
])
def test_run_ready_bad_file_is_a_user_error_naming_it(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: Any, text: str, why: str
) -> None:
    calls: list[Any] = []
    fake_module(monkeypatch, "controller.job.run", run_job=lambda *a, **kw: calls.append(kw))
    station = tmp_path / "station.toml"
    station.write_text(default_station_text())
    (tmp_path / "ready.json").write_text(text)
    args = ["run", "--config", str(station), "--job", str(default_job_path()),
            "--ready", str(tmp_path / "ready.json")]
    assert main(args, environ={}) == 2
    assert why in capsys.readouterr().err and calls == []


def test_shipped_sim_station_toml_matches_the_fixed_port_simulator() -> None:
    """controller/defaults/station_sim.toml's [drivers] is what --ready builds for a simulator
    started with controller/defaults/sim_fixed_ports.toml."""
    import tomllib

    from controller.config import load_station_config
    from controller.demo.ready import sim_drivers

    defaults = Path(default_job_path()).parent
    shipped = load_station_config(defaults / "station_sim.toml").drivers
    sim_cfg = tomllib.loads((defaults / "sim_fixed_ports.toml").read_text())["endpoints"]
    ready = _ready()
    assert ready["modbus"]["tcp"]["port"] == sim_cfg["modbus_tcp_port"]
    assert ready["can"]["socketcand"]["port"] == sim_cfg["socketcand_port"]
    assert ready["camera"]["port"] == sim_cfg["camera_port"]
    assert ready["io"]["port"] == sim_cfg["pty_dir"] + "/io"
    built = sim_drivers(ready)
    assert shipped is not None
    assert shipped.axes.keys() == built.axes.keys()
    for name in built.axes:
        a, b = shipped.axes[name], built.axes[name]
        assert (a.kind, a.scale, a.default_velocity, a.watchdog_s, a.modbus) == (
            b.kind, b.scale, b.default_velocity, b.watchdog_s, b.modbus)
    assert (shipped.can, shipped.io, shipped.cameras, shipped.safety) == (
        built.can, built.io, built.cameras, built.safety)


def test_run_start_error_is_a_user_error(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: Any
) -> None:
    class JobStartError(RuntimeError):
        pass

    def run_job(config: Any, job: Any, **kw: Any) -> Any:
        raise JobStartError("station not connected; unreachable parts:\n  x: timeout")

    fake_module(monkeypatch, "controller.job.run", run_job=run_job, JobStartError=JobStartError)
    station = tmp_path / "station.toml"
    station.write_text(default_station_text())
    args = ["run", "--config", str(station), "--job", str(default_job_path())]
    assert main(args, environ={}) == 2
    assert capsys.readouterr().err.strip() == (
        "chipcell: error: station not connected; unreachable parts: x: timeout"
    )


def test_run_with_a_bad_recipe_never_reaches_the_station(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: Any
) -> None:
    calls: list[Any] = []
    fake_module(monkeypatch, "controller.job.run", run_job=lambda *a, **kw: calls.append(kw))
    station = tmp_path / "station.toml"
    station.write_text(default_station_text())
    job = tmp_path / "job.toml"
    job.write_text(default_job_path().read_text().replace("rows = 8", "rows = 0", 1))
    assert main(["run", "--config", str(station), "--job", str(job)], environ={}) == 2
    assert capsys.readouterr().err.strip() == "chipcell: error: wafer.rows: must be >= 1, got 0"
    assert calls == []


def test_demo_and_calibrate_get_their_own_arguments(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: dict[str, list[str]] = {}
    fake_module(monkeypatch, "controller.demo.command",
                main=lambda argv: seen.setdefault("demo", argv))
    fake_module(
        monkeypatch, "controller.calibration", main=lambda argv: seen.setdefault("cal", argv) and 3
    )
    assert main(["demo", "--dies", "12", "--seed", "4"], environ={}) == 0
    assert main(["calibrate", "--config", "x.toml"], environ={}) == 3
    assert seen == {"demo": ["--dies", "12", "--seed", "4"], "cal": ["--config", "x.toml"]}


def test_missing_module_gives_a_clear_message(monkeypatch: pytest.MonkeyPatch, capsys: Any) -> None:
    monkeypatch.setitem(sys.modules, "controller.demo.command", None)
    assert main(["demo"], environ={}) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "chipcell: error: chipcell demo is not available in this installation "
        "(controller.demo.command missing)"
    )


def test_internal_error_is_one_line_without_traceback(
    monkeypatch: pytest.MonkeyPatch, capsys: Any
) -> None:
    def broken(argv: list[str]) -> int:
        raise KeyError("bug")

    fake_module(monkeypatch, "controller.demo.command", main=broken)
    assert main(["demo"], environ={}) == 1
    err = capsys.readouterr().err
    assert "internal error: KeyError" in err and "Traceback" not in err
    with pytest.raises(KeyError):
        main(["--debug", "demo"], environ={})


def test_version_and_no_command(capsys: Any) -> None:
    assert main(["version"], environ={}) == 0
    assert capsys.readouterr().out.strip()
    assert main([], environ={}) == 2


# ---- progress display (used by run / demo and `status --watch`) ------------------------------


def _snap(**kw: Any) -> Any:
    from controller.progress import ProgressSnapshot

    base: dict[str, Any] = {"state": "Execute", "done": 3, "total": 24, "uph": 312.4}
    base.update(kw)
    return ProgressSnapshot(**base)


def test_progress_line_text() -> None:
    from controller.progress import format_line

    line = format_line(_snap(placed=2, skipped=1, failed=0, last_fault="no_vacuum W1-R00C02"))
    assert line == (
        "Execute | 3/24 units | 312 UPH | placed 2, skipped 1, failed 0 | "
        "last fault: no_vacuum W1-R00C02"
    )
    assert len(format_line(_snap(last_fault="x" * 200), width=40)) == 40


def test_progress_on_a_tty_rewrites_one_line_rate_limited() -> None:
    import io

    from controller.progress import Progress

    now = [0.0]
    out = io.StringIO()
    p = Progress(out, tty=True, min_interval_s=0.5, clock=lambda: now[0])
    assert p.update(_snap(done=1))
    now[0] = 0.1
    assert not p.update(_snap(done=2))  # too soon, same state: deferred
    now[0] = 0.2
    assert p.update(_snap(state="Held", done=2))  # a state change shows at once
    now[0] = 0.3
    assert not p.update(_snap(state="Held", done=3))  # deferred ...
    p.close()  # ... and flushed on close
    text = out.getvalue()
    assert "\n" not in text[:-1] and text.endswith("\n")
    assert text.count("\r") == 3
    assert "Held | 2/24" in text and text.rstrip().endswith("Held | 3/24 units | 312 UPH")


def test_progress_without_tty_prints_lines_on_change_only() -> None:
    import io

    from controller.progress import Progress

    out = io.StringIO()
    p = Progress(out, tty=False)
    p.update(_snap(done=1))
    p.update(_snap(done=1, uph=500.0))  # only UPH changed: no new line
    p.update(_snap(done=2))
    p.message("fault: vacuum_lost W1-R00C03")
    p.close()
    lines = out.getvalue().splitlines()
    assert [ln.split(" | ")[1] for ln in lines[:2]] == ["1/24 units", "2/24 units"]
    assert lines[2] == "fault: vacuum_lost W1-R00C03" and "\r" not in out.getvalue()


def test_progress_snapshot_from_api_status() -> None:
    from controller.progress import snapshot_from_status

    snap = snapshot_from_status(
        {
            "state": "Execute",
            "uph": 250.0,
            "counters": {
                "planned": 24,
                "finished": 5,
                "placed": 4,
                "skipped_total": 1,
                "failed_total": 0,
            },
            "current_unit": {"die_id": "W1-R00C05"},
            "last_faults": [
                {"fault_class": "die_not_found", "die_id": "W1-R00C04", "action": "skip_unit"}
            ],
        }
    )
    assert (snap.done, snap.total, snap.placed, snap.unit) == (5, 24, 4, "W1-R00C05")
    assert snap.last_fault == "die_not_found W1-R00C04 (skip_unit)"


def test_serve_takes_recipes_job_start_nominal_and_ready(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    calls: list[dict[str, Any]] = []

    class StartError(RuntimeError):
        pass

    fake_module(monkeypatch, "controller.job.run", JobStartError=StartError,
                serve_station=lambda config, **kw: calls.append({"config": config, **kw}))
    station = tmp_path / "station.toml"
    station.write_text(default_station_text())
    recipes = tmp_path / "recipes"
    recipes.mkdir()
    ready = _ready()
    ready["time_scale"] = 10.0
    (tmp_path / "ready.json").write_text(json.dumps(ready) + "\n")
    args = ["serve", "--config", str(station)]
    assert main(args, environ={}) == 0
    assert calls[-1]["first"] is None and calls[-1]["start"] is False
    assert calls[-1]["config"].api.recipe_folder is None and calls[-1]["time_scale"] == 1.0
    assert main([*args, "--recipes", str(recipes), "--job", str(default_job_path()),
                 "--start", "--nominal", "--no-progress", "--ready",
                 str(tmp_path / "ready.json")], environ={}) == 0
    kw = calls[-1]
    assert kw["config"].api.recipe_folder == recipes.resolve()
    assert kw["config"].secs.recipes == str(recipes.resolve())  # unset in station.toml
    assert kw["first"].job_id == "demo-24" and kw["start"] is True and kw["nominal"] is True
    assert kw["progress"] is False and kw["time_scale"] == 10.0
    assert kw["config"].drivers is not None


def test_serve_refuses_bad_options_before_anything_starts(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    calls: list[Any] = []

    class StartError(RuntimeError):
        pass

    def serve_station(config: Any, **kw: Any) -> None:
        calls.append(kw)
        raise StartError("station not connected; unreachable parts: x")

    fake_module(monkeypatch, "controller.job.run", JobStartError=StartError,
                serve_station=serve_station)
    station = tmp_path / "station.toml"
    station.write_text(default_station_text())
    args = ["serve", "--config", str(station)]
    assert main([*args, "--recipes", str(tmp_path / "nowhere")], environ={}) == 2
    assert "--recipes: recipes: no such folder" in capsys.readouterr().err
    assert main([*args, "--start"], environ={}) == 2
    assert "--start: needs --job" in capsys.readouterr().err
    assert calls == []
    assert main(args, environ={}) == 2
    assert "station not connected" in capsys.readouterr().err
