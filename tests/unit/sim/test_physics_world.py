"""World error models on a manual clock and fixed seeds: thermal drift and its sensor, pick
and place errors, tilt, tape stretch, defocus and vignetting, the wafer magazine over the IO
board; each off = the old world exactly."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from drivers.protocol import ioboard as proto
from sim.config import load_config
from sim.ioboard import IoBoardServer
from sim.physics.optics import vignette
from sim.physics.slip import DieHandling, PickConfig, PlaceConfig
from sim.pty_bridge import PtyEndpoint
from sim.world import WorldError, WorldInterlockError
from sim.world_config import WorldConfig
from tests.unit.sim.world_fakes import make_world

REALISTIC = load_config(None, "realistic").world


def _with(base: WorldConfig, **sections: dict[str, Any]) -> WorldConfig:
    data = base.to_dict()
    for name, values in sections.items():
        data[name] = {**data[name], **values}
    return WorldConfig.from_mapping(data)


# --- thermal ----------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [1, 2, 3, 7, 11])
def test_realistic_warm_up_drifts_the_camera_offset_20_to_30_um_in_the_first_hour(
        seed: int) -> None:
    world, _axes, clock, _ = make_world(REALISTIC, seed=seed)
    start = world.top_camera_axis(0.0)
    t0 = world.temperature_c()
    clock.advance(3600.0)
    end = world.top_camera_axis(3600.0)
    drift = math.hypot(end[0] - start[0], end[1] - start[1])
    assert 0.020 <= drift <= 0.030
    assert world.temperature_c() - t0 == pytest.approx(world.thermal.delta(3600.0), abs=0.2)
    imp = world.truth()["imperfections"]["thermal"]
    # the truth holds enough to rebuild the curve at any time
    c = world.config.thermal
    s = 1800.0
    rebuilt = (imp["ambient_c"] + imp["ambient_swing_k"] * math.sin(
        2 * math.pi * s / imp["ambient_period_s"] + math.radians(imp["phase_deg"]))
        + imp["warmup_k"] * (1 - math.exp(-s / imp["warmup_tau_s"])))
    assert rebuilt == pytest.approx(world.thermal.temperature(imp["t0"] + s), abs=1e-12)
    assert imp["enabled"] is c.enabled is True


def test_thermal_scales_the_axes_and_moves_the_bottom_camera() -> None:
    world, axes, clock, _ = make_world(REALISTIC, seed=4)
    axes["x"].value, axes["y"].value = 200.0, 100.0
    h0, b0 = world.head(0.0), world.bottom_camera_position(0.0)
    clock.advance(3600.0)
    h1, b1 = world.head(3600.0), world.bottom_camera_position(3600.0)
    dk = world.thermal.delta(3600.0)
    assert h1[1] - h0[1] == pytest.approx(100.0 * 11.5e-6 * dk, rel=1e-9)
    assert b1[0] - b0[0] == pytest.approx(1.5e-3 * dk, rel=1e-9)


def test_thermal_off_reads_the_ambient_and_moves_nothing() -> None:
    world, _axes, clock, _ = make_world(seed=4)
    clock.advance(3600.0)
    assert world.temperature_c() == 22.0
    assert world.top_camera_axis(3600.0) == world.top_camera_axis(0.0)


# --- pick and place -------------------------------------------------------------------------
def _pick_first_die(world: Any, axes: dict[str, Any], clock: Any) -> Any:
    die = next(d for d in world._dies if not d.missing and d.wafer == "W1")
    tip_minus_axis = np.subtract(world.tip(clock.now()), world.head(clock.now()))
    axes["x"].value = die.x - float(tip_minus_axis[0])
    axes["y"].value = die.y - float(tip_minus_axis[1])
    axes["z"].value = world.config.nozzle.pick_z
    world.set_vacuum(True)
    clock.advance(0.1)
    world.tick()
    return die


def test_pick_error_shifts_and_turns_the_die_on_the_nozzle_and_is_recorded() -> None:
    cfg = _with(REALISTIC, pick={"shift_sigma": 0.0, "rotation_sigma": 0.0, "tilt_sigma": 0.0},
                tape={"enabled": False}, thermal={"enabled": False},
                magazine={"offset_sigma": 0.0, "rotation_sigma": 0.0})
    world, axes, clock, _ = make_world(cfg, seed=3)
    die = next(d for d in world._dies if not d.missing)
    before = (die.x, die.y, die.angle)
    picked = _pick_first_die(world, axes, clock)
    assert picked is die and die.state == "on_nozzle"
    entry = next(d for d in world.truth()["dies"] if d["id"] == die.id)
    assert entry["x"] - before[0] == pytest.approx(0.006, abs=1e-9)  # the ejector's bias
    assert entry["y"] - before[1] == pytest.approx(-0.004, abs=1e-9)
    assert entry["angle"] - before[2] == pytest.approx(0.1, abs=1e-9)
    draws = world.truth()["imperfections"]["pick"]["draws"]
    assert draws[die.id]["dx"] == pytest.approx(0.006)


def test_place_bias_grows_with_z_approach_speed() -> None:
    handling = DieHandling(PickConfig(), PlaceConfig(enabled=True, shift_sigma=0.002,
                                                     speed_bias=(4e-5, 3e-5)),
                           np.random.default_rng(5))
    for speed, expect in ((20.0, 0.0008), (100.0, 0.004)):
        dx = [handling.place(f"d{i}", speed)[0] for i in range(4000)]  # type: ignore[index]
        assert float(np.mean(dx)) == pytest.approx(expect, abs=3 * 0.002 / math.sqrt(4000))
    assert handling.pick("d") is None  # pick model off


def test_tilt_foreshortens_the_die_in_the_bottom_camera() -> None:
    cfg = _with(REALISTIC, pick={"tilt_sigma": 0.0}, thermal={"enabled": False},
                optics={"enabled": False})
    world, axes, clock, _ = make_world(cfg, seed=3)
    die = _pick_first_die(world, axes, clock)
    axes["z"].value = 0.0
    bx, by = world.config.bottom_camera.position
    tip = np.subtract(world.tip(clock.now()), world.head(clock.now()))
    axes["x"].value, axes["y"].value = bx - float(tip[0]), by - float(tip[1])
    flat, _ = world.grab("bottom")
    die.tilt = (20.0, 0.0)  # a large tilt, to see it plainly
    tilted, _ = world.grab("bottom")
    bright_flat = int((flat > 150).sum())
    bright_tilted = int((tilted > 150).sum())
    assert bright_tilted == pytest.approx(bright_flat * math.cos(math.radians(20.0)), rel=0.03)


# --- tape stretch -----------------------------------------------------------------------------
def _affine_residual_um(world: Any) -> float:
    w = world.config.wafer
    from sim.wafer import nominal_centre
    nominal = np.array([nominal_centre(w, d.row, d.col) for d in world._dies if d.wafer == "W1"])
    actual = np.array([[d.x, d.y] for d in world._dies if d.wafer == "W1"])
    design = np.hstack([nominal, np.ones((len(nominal), 1))])
    fit, *_ = np.linalg.lstsq(design, actual, rcond=None)
    return float(np.abs(design @ fit - actual).max() * 1000.0)


def test_tape_stretch_leaves_no_affine_map_within_a_few_um() -> None:
    still = {"offset_sigma": 0.0, "angle_sigma": 0.0}
    flat = make_world(_with(REALISTIC, wafer=still, tape={"enabled": False}), seed=6)[0]
    assert _affine_residual_um(flat) < 0.01
    stretched = make_world(_with(REALISTIC, wafer=still), seed=6)[0]
    assert _affine_residual_um(stretched) > 4.0
    angles = [d.angle for d in stretched._dies]
    assert max(abs(a) for a in angles) <= 1.5 + 0.5 + 1e-9  # rotation_max + the wafer's turn
    assert stretched.truth()["imperfections"]["tape"]["wafers"]["W1"]["rotation_max"] == 1.5


# --- optics -------------------------------------------------------------------------------------
def test_vignette_gives_the_corners_one_minus_the_falloff() -> None:
    gain = vignette((101, 201), 0.25)
    assert gain is not None
    assert gain[50, 100] == pytest.approx(1.0)
    assert gain[0, 0] == pytest.approx(0.75, abs=1e-6) and gain[100, 200] == pytest.approx(0.75)
    assert vignette((10, 10), 0.0) is None


def _sharpness(image: np.ndarray) -> float:
    return float(np.abs(np.diff(image.astype(np.float64), axis=1)).max())


def test_defocus_blurs_the_bottom_view_away_from_its_focal_plane() -> None:
    cfg = _with(REALISTIC, optics={"bottom_falloff": 0.0, "blur_px_per_mm": 3.0},
                thermal={"enabled": False})
    world, axes, _clock, _ = make_world(cfg, seed=3)
    bx, by = world.config.bottom_camera.position
    axes["x"].value, axes["y"].value = bx, by
    axes["z"].value = 0.0  # bottom_focus_z
    sharp = _sharpness(world.grab("bottom")[0])
    axes["z"].value = -2.0  # 6 px of extra blur
    blurred = _sharpness(world.grab("bottom")[0])
    assert blurred < 0.5 * sharp


# --- magazine -------------------------------------------------------------------------------
def test_magazine_exchange_takes_its_time_and_changes_the_wafer() -> None:
    world, axes, clock, _ = make_world(REALISTIC, seed=2)
    ids = {d.wafer for d in world._dies}
    assert ids == {"W1", "W2", "W3", "W4"}
    assert world.wafer_slot == 1 and world.wafer_done
    axes["z"].value = world.config.nozzle.pick_z
    with pytest.raises(WorldInterlockError, match="nozzle"):
        world.start_wafer_exchange(2)
    axes["z"].value = 0.0
    with pytest.raises(WorldError, match=r"WAFER slot must be 0\.\.4"):
        world.start_wafer_exchange(5)
    world.start_wafer_exchange(2)
    with pytest.raises(WorldInterlockError, match="already running"):
        world.start_wafer_exchange(3)
    assert not world.wafer_done and world.wafer_slot == 2
    assert world._face_up().on_tape.sum() == 0  # nothing on the chuck meanwhile
    clock.advance(6.0 + 8.0 - 0.01)
    world.tick()
    assert not world.wafer_done
    clock.advance(0.02)
    world.tick()
    assert world.wafer_done and world.truth()["wafer"]["loaded"] == 2
    face_up = world._face_up()
    on_w2 = [d for d in world._dies if d.wafer == "W2" and not d.missing]
    assert int(face_up.on_tape.sum()) == len(on_w2)
    die = on_w2[0]
    tip = np.subtract(world.tip(clock.now()), world.head(clock.now()))
    axes["x"].value, axes["y"].value = die.x - float(tip[0]), die.y - float(tip[1])
    axes["z"].value = world.config.nozzle.pick_z
    world.set_vacuum(True)
    world.tick()
    assert die.state == "on_nozzle"
    entry = next(d for d in world.truth()["dies"] if d["id"] == die.id)
    assert entry["wafer"] == "W2" and die.id.startswith("W2-")


def test_wafer_and_temperature_over_the_io_board() -> None:
    world, _axes, clock, faults = make_world(REALISTIC, seed=2)
    endpoint = PtyEndpoint()
    board = IoBoardServer(world, faults, endpoint)
    try:
        def ask(seq: int, command: str, *args: str) -> proto.Reply:
            return proto.decode_reply(board.answer(proto.Request(seq, command, args).encode()))

        assert float(ask(1, "GET", "TEMP_C").values["TEMP_C"]) == pytest.approx(
            world.thermal.temperature(0.0), abs=0.1)
        assert ask(2, "SET", "WAFER", "3").values == {"WAFER": "3"}
        assert ask(3, "GET", "WAFER_DONE").values == {"WAFER_DONE": "0"}
        refused = ask(4, "SET", "WAFER", "2")
        assert (refused.ok, refused.code) == (False, proto.ERR_INTERLOCK)
        clock.advance(14.5)
        world.tick()
        status = ask(5, "STATUS").values
        assert status["WAFER"] == "3" and status["WAFER_DONE"] == "1"
        assert len(board.answer(proto.Request(255, "STATUS").encode())) <= proto.MAX_LINE
        bad = ask(6, "SET", "WAFER", "9")
        assert (bad.ok, bad.code) == (False, proto.ERR_ARGUMENT) and "0..4" in bad.text
        faults.apply({"kind": "door", "open": True})
        door = ask(7, "SET", "WAFER", "1")
        assert (door.ok, door.code, door.text) == (False, proto.ERR_INTERLOCK,
                                                   "WAFER refused: door open")
    finally:
        board.close()
        endpoint.close()


# --- all off ----------------------------------------------------------------------------------
def test_ideal_world_has_every_new_model_off_and_the_old_dies() -> None:
    ideal = load_config(None, "ideal").world
    assert ideal == WorldConfig.default()
    world = make_world(ideal, seed=9)[0]
    imp = world.truth()["imperfections"]
    for name in ("thermal", "pick", "place", "tape", "optics"):
        assert imp[name]["enabled"] is False
    assert imp["magazine"]["wafers"] == 1 and {d.wafer for d in world._dies} == {"W1"}
    from sim.wafer import make_dies
    old = make_dies(ideal.wafer, np.random.default_rng([9, 1]))
    assert [(d.id, d.x, d.y, d.angle, d.bad, d.missing) for d in world._dies] == [
        (d.id, d.x, d.y, d.angle, d.bad, d.missing) for d in old]
