"""World physics on a manual clock: pick, carry, place, drop, crash, vacuum, index, truth."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest

from sim.config import load_config
from sim.config_errors import SimConfigError
from sim.faults import FaultCommandError
from sim.optics import CameraModel
from sim.world import World, WorldError
from sim.world_config import WorldConfig
from tests.unit.sim.world_fakes import FakeAxis, make_world, perfect


def _die(world: World, die_id: str) -> dict[str, Any]:
    return next(d for d in world.truth()["dies"] if d["id"] == die_id)


def _present_die(world: World) -> dict[str, Any]:
    return next(d for d in world.truth()["dies"] if not d["missing"])


def _put_tip_over(world: World, axes: dict[str, FakeAxis], x: float, y: float) -> None:
    """Move x, y so that the true tip lands on (x, y) (inverting skew and run-out)."""
    imp = world.imperfections
    a = math.radians(axes["theta"].value + imp.runout_phase_deg)
    hx, hy = x - imp.runout_radius * math.cos(a), y - imp.runout_radius * math.sin(a)
    axes["y"].value = hy
    axes["x"].value = hx - hy * math.tan(math.radians(imp.skew_deg))


def _pick(world: World, axes: dict[str, FakeAxis], die: dict[str, Any],
          dx: float = 0.0) -> None:
    axes["z"].value = 0.0
    _put_tip_over(world, axes, die["x"] + dx, die["y"])
    axes["z"].value = -8.0
    world.set_vacuum(True)


def test_pick_keeps_the_dies_pose_relative_to_the_nozzle_while_carried() -> None:
    world, axes, clock, _ = make_world(seed=3)
    die = _present_die(world)
    _pick(world, axes, die, dx=0.05)
    assert _die(world, die["id"])["state"] == "on_nozzle"
    head0 = world.head(clock.now())
    rel0 = (die["x"] - head0[0], die["y"] - head0[1])
    # carry: lift, move, turn theta by 90 deg
    axes["z"].value = 0.0
    axes["x"].value += 25.0
    axes["y"].value -= 10.0
    axes["theta"].value = 90.0
    world.tick()
    now = _die(world, die["id"])
    head = world.head(clock.now())
    rel = (now["x"] - head[0], now["y"] - head[1])
    assert rel[0] == pytest.approx(-rel0[1], abs=1e-9)  # turned 90 deg CCW about the axis
    assert rel[1] == pytest.approx(rel0[0], abs=1e-9)
    assert now["angle"] == pytest.approx(die["angle"] + 90.0, abs=1e-9)


def test_place_on_a_site_records_the_pose_on_die_and_site() -> None:
    world, axes, _, _ = make_world(seed=4)
    die = _present_die(world)
    _pick(world, axes, die)
    site = world.truth()["sites"][5]
    axes["z"].value = 0.0
    _put_tip_over(world, axes, site["x"] + 0.01, site["y"])
    axes["z"].value = -8.05
    world.set_vacuum(False)
    placed = _die(world, die["id"])
    assert placed["state"] == "placed"
    assert placed["site"] == site["id"]
    site_now = next(s for s in world.truth()["sites"] if s["id"] == site["id"])
    assert site_now["die"] == die["id"]
    assert site_now["die_pose"] == {"x": placed["x"], "y": placed["y"],
                                    "angle": placed["angle"]}
    assert placed["x"] == pytest.approx(site["x"] + 0.01, abs=1e-9)  # picked centred on the tip
    assert placed["y"] == pytest.approx(site["y"], abs=1e-9)


def test_vacuum_off_in_the_air_drops_the_die_and_records_it() -> None:
    world, axes, _, _ = make_world(seed=5)
    die = _present_die(world)
    _pick(world, axes, die)
    axes["z"].value = -3.0
    world.set_vacuum(False)
    assert _die(world, die["id"])["state"] == "dropped"
    kinds = [f["kind"] for f in world.truth()["faults"]]
    assert kinds == ["drop"]


def test_no_pick_outside_the_capture_radius_or_away_from_pick_height() -> None:
    world, axes, _, _ = make_world(seed=6)
    die = _present_die(world)
    _pick(world, axes, die, dx=0.16)
    assert _die(world, die["id"])["state"] == "on_wafer"
    world.set_vacuum(False)
    _put_tip_over(world, axes, die["x"], die["y"])
    axes["z"].value = -7.85
    world.set_vacuum(True)
    assert _die(world, die["id"])["state"] == "on_wafer"
    axes["z"].value = -7.95  # descending with vacuum already on picks at pick height
    world.tick()
    assert _die(world, die["id"])["state"] == "on_nozzle"


def test_a_die_the_board_lists_as_missing_is_not_picked() -> None:
    world, axes, _, faults = make_world(seed=7)
    die = _present_die(world)
    faults.apply({"kind": "die_missing", "die": die["id"]})
    _pick(world, axes, die)
    now = _die(world, die["id"])
    assert (now["state"], now["missing"]) == ("on_wafer", True)
    assert "die_missing" in [f["kind"] for f in world.truth()["faults"]]
    assert world.vacuum_kpa() < 20.0


def test_xy_motion_with_z_down_is_one_crash_per_episode() -> None:
    world, axes, clock, _ = make_world(seed=8)
    axes["x"].value, axes["y"].value = 100.0, 100.0
    world.tick()
    axes["z"].value = -5.0
    clock.advance(0.01)
    world.tick()  # z down, standing still: fine
    assert world.truth()["faults"] == []
    axes["x"].move_linear(clock.now(), 100.0, 110.0, 0.1)
    for _ in range(10):
        clock.advance(0.01)
        world.tick()
    crashes = [f for f in world.truth()["faults"] if f["kind"] == "crash"]
    assert len(crashes) == 1
    axes["z"].value = 0.0
    clock.advance(0.01)
    world.tick()
    axes["z"].value = -2.0
    axes["y"].value = 105.0  # a jump between ticks counts as motion too
    clock.advance(0.01)
    world.tick()
    clock.advance(0.01)
    axes["y"].value = 106.0
    world.tick()
    assert len([f for f in world.truth()["faults"] if f["kind"] == "crash"]) == 2


def test_ringing_inside_the_window_with_z_down_is_no_crash() -> None:
    """The frame still rings a few tenths of a um after a move the drive reported in
    position (realistic profile); the nozzle going down then moves no axis."""
    world, axes, clock, _ = make_world(seed=8)
    axes["x"].value = axes["y"].value = 100.0
    t0 = clock.now()
    axes["x"].path = lambda t: 100.0 + 0.0004 * math.sin(2 * math.pi * 40 * (t - t0))
    axes["x"].planned_position = lambda t: 100.0  # type: ignore[method-assign]
    axes["x"].velocity = lambda t: 0.0  # type: ignore[method-assign]  # planned: at rest
    world.tick()
    axes["z"].value = -5.0
    for _ in range(20):
        clock.advance(0.003)
        world.tick()
    assert [f for f in world.truth()["faults"] if f["kind"] == "crash"] == []


def test_xy_motion_above_safe_height_is_no_crash() -> None:
    world, axes, clock, _ = make_world(seed=8)
    axes["z"].value = -0.9
    axes["x"].move_linear(0.0, 0.0, 50.0, 0.1)
    for _ in range(12):
        clock.advance(0.01)
        world.tick()
    assert world.truth()["faults"] == []


def test_vacuum_sensor_open_sealed_off_and_leak() -> None:
    world, axes, clock, faults = make_world(seed=9)
    assert world.vacuum_kpa() < 1.5
    world.set_vacuum(True)
    clock.advance(0.2)
    open_kpa = world.vacuum_kpa()
    assert 13.0 < open_kpa < 17.0
    world.set_vacuum(False)
    die = _present_die(world)
    _pick(world, axes, die)
    clock.advance(0.005)
    rising = world.vacuum_kpa()
    clock.advance(0.2)
    sealed = world.vacuum_kpa()
    assert 58.0 < sealed < 62.0
    assert rising < sealed - 5.0  # it takes time to build up
    faults.apply({"kind": "vacuum_leak", "kpa": 20.0})
    world.tick()
    clock.advance(0.2)
    assert 38.0 < world.vacuum_kpa() < 42.0
    assert _die(world, die["id"])["state"] == "on_nozzle"
    faults.apply({"kind": "vacuum_leak", "kpa": 40.0})
    world.tick()  # 20 kPa cannot hold the die
    assert _die(world, die["id"])["state"] == "dropped"


def test_supply_reading_follows_the_fault_board() -> None:
    world, _, _, faults = make_world(seed=9)
    assert 78.0 < world.supply_kpa() < 82.0
    faults.apply({"kind": "vacuum_supply", "kpa": 30.0})
    assert 28.0 < world.supply_kpa() < 32.0


def test_index_brings_the_next_strip_after_the_index_time() -> None:
    world, _, clock, _ = make_world(seed=10)
    first = {s["id"] for s in world.truth()["sites"]}
    world.start_index()
    assert not world.index_done
    clock.advance(1.4)
    world.tick()
    assert not world.index_done
    clock.advance(0.2)
    world.tick()
    assert world.index_done
    sites = world.truth()["sites"]
    assert {s["id"] for s in sites if s["present"]} == {f"S2-{i:02d}" for i in range(12)}
    assert all(not s["present"] for s in sites if s["id"] in first)
    s1 = [s for s in sites if s["strip"] == 1]
    s2 = [s for s in sites if s["strip"] == 2]
    assert s1[0]["x"] != s2[0]["x"]  # each strip lies a little differently


def test_gantry_skew_and_runout_shape_the_true_tip() -> None:
    world, axes, clock, _ = make_world(config=WorldConfig.from_mapping({"imperfections": {
        "gantry_skew": 0.05, "runout_radius": 0.004, "runout_phase": 30.0}}))
    axes["x"].value, axes["y"].value, axes["theta"].value = 10.0, 100.0, 60.0
    hx, hy = world.head(clock.now())
    assert hx == pytest.approx(10.0 + 100.0 * math.tan(math.radians(0.05)), abs=1e-12)
    tx, ty = world.tip(clock.now())
    assert tx - hx == pytest.approx(0.004 * math.cos(math.radians(90.0)), abs=1e-12)
    assert ty - hy == pytest.approx(0.004, abs=1e-12)


def test_truth_file_is_written_on_die_state_changes(tmp_path: Any) -> None:
    path = tmp_path / "truth.json"
    world, axes, _, _ = make_world(seed=11, truth_out=str(path))
    first = json.loads(path.read_text())
    assert first["units"] == {"length": "mm", "angle": "deg", "time": "s (machine)"}
    assert {"dies", "sites", "imperfections", "faults"} <= set(first)
    die = _present_die(world)
    _pick(world, axes, die)
    after = json.loads(path.read_text())
    state = next(d for d in after["dies"] if d["id"] == die["id"])["state"]
    assert state == "on_nozzle"
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind
    world.close()


def test_seeded_wafer_has_inked_and_missing_dies_and_repeats() -> None:
    cfg = WorldConfig.from_mapping({"wafer": {"rows": 20, "cols": 20}})
    a, *_ = make_world(config=cfg, seed=12)
    b, *_ = make_world(config=cfg, seed=12)
    c, *_ = make_world(config=cfg, seed=13)
    dies = a.truth()["dies"]
    assert dies == b.truth()["dies"]
    assert dies != c.truth()["dies"]
    bad = sum(d["bad"] for d in dies)
    missing = sum(d["missing"] for d in dies)
    assert 5 <= bad <= 40 and 2 <= missing <= 30
    first = dies[0]
    assert first["id"] == "W1-R00C00"
    assert abs(first["x"] - 60.0) < 0.1 and abs(first["y"] - 140.0) < 0.1


def test_perfect_machine_has_nominal_geometry() -> None:
    world, axes, clock, _ = make_world(config=perfect())
    axes["x"].value, axes["y"].value = 100.0, 50.0
    assert world.top_camera_axis(clock.now()) == (60.0, 50.0)
    assert world.tip(clock.now()) == pytest.approx((100.0, 50.0))
    imp = world.truth()["imperfections"]
    assert imp["top_camera"]["rotation_deg"] == 0.0
    assert imp["runout"]["radius"] == 0.0


def test_bad_arguments_are_typed_errors() -> None:
    world, *_ = make_world()
    with pytest.raises(WorldError, match="light"):
        world.set_light("side", 10)
    with pytest.raises(WorldError, match=r"0\.\.255"):
        world.set_light("top", 300)
    with pytest.raises(WorldError, match="camera"):
        world.grab("left")


def test_truth_reports_the_exact_imperfections_in_force() -> None:
    cfg = WorldConfig.from_mapping({"imperfections": {"top_rotation": 0.25, "top_k1": -0.002,
                                                      "camera_offset_x": 0.1,
                                                      "bottom_scale_y": 0.004}})
    world, axes, clock, _ = make_world(config=cfg, seed=14)
    imp = world.truth()["imperfections"]
    top = imp["top_camera"]
    assert (top["rotation_deg"], top["k1"]) == (0.25, -0.002)
    assert imp["bottom_camera"]["pixel_size_y"] == pytest.approx(0.005 * 1.004, rel=1e-12)
    assert imp["camera_offset"]["x"] == pytest.approx(-40.0 + 0.1, abs=1e-12)
    rebuilt = CameraModel(top["width"], top["height"], top["pixel_size_x"], top["pixel_size_y"],
                          top["rotation_deg"], top["k1"], top["mirror"])
    assert rebuilt == world.imperfections.top
    axes["x"].value, axes["y"].value = 100.0, 100.0
    ox, oy = imp["camera_offset"]["x"], imp["camera_offset"]["y"]
    hx, hy = world.head(clock.now())
    assert world.top_camera_axis(clock.now()) == pytest.approx((hx + ox, hy + oy), abs=1e-12)
    other, *_ = make_world(config=cfg, seed=15)
    assert other.truth()["imperfections"]["top_camera"]["rotation_deg"] == 0.25  # fixed
    assert other.truth()["imperfections"]["gantry"] != imp["gantry"]  # drawn by the seed


# --- place faults: vacuum_stuck, place_slip -------------------------------------------------------
def _to_site(world: World, axes: dict[str, FakeAxis], site: dict[str, Any]) -> None:
    axes["z"].value = 0.0
    _put_tip_over(world, axes, site["x"], site["y"])
    axes["z"].value = -8.0


def _world_faults(world: World, kind: str) -> list[dict[str, Any]]:
    return [f for f in world.truth()["faults"] if f["kind"] == kind]


def test_vacuum_stuck_keeps_the_die_on_the_nozzle_and_the_vacuum_reading() -> None:
    world, axes, clock, faults = make_world(seed=4)
    die = _present_die(world)
    _pick(world, axes, die)
    clock.advance(0.2)
    faults.apply({"kind": "vacuum_stuck"})
    site = world.truth()["sites"][3]
    _to_site(world, axes, site)
    world.set_vacuum(False)
    clock.advance(0.2)  # ten time constants: a released nozzle would read ~0
    truth = world.truth()
    assert _die(world, die["id"])["state"] == "on_nozzle"
    assert truth["nozzle"]["carrying"] == die["id"] and truth["nozzle"]["valve_stuck"]
    assert not truth["nozzle"]["vacuum"]  # the output is off; the valve is not
    assert 58.0 < world.vacuum_kpa() < 62.0
    stuck = _world_faults(world, "vacuum_stuck")
    assert sorted(f["source"] for f in stuck) == ["injected", "world"]
    world.set_vacuum(False)  # off again: the stuck valve does not move
    assert _die(world, die["id"])["state"] == "on_nozzle"
    axes["z"].value = 0.0  # rising Z carries the stuck die up
    axes["x"].value += 5.0
    world.tick()
    carried = _die(world, die["id"])
    hx, hy = world.head(clock.now())
    assert math.hypot(carried["x"] - hx, carried["y"] - hy) < 0.2
    assert site["die"] is None and world.truth()["sites"][3]["die"] is None
    _to_site(world, axes, site)
    world.set_vacuum(True)  # on and off again: the valve works, the die is placed
    assert not world.truth()["nozzle"]["valve_stuck"]
    world.set_vacuum(False)
    placed = _die(world, die["id"])
    assert (placed["state"], placed["site"]) == ("placed", site["id"])
    clock.advance(0.2)
    assert world.vacuum_kpa() < 1.5


def test_vacuum_stuck_counts_releases_and_blow_releases_after() -> None:
    world, axes, _, faults = make_world(seed=4)
    die = _present_die(world)
    _pick(world, axes, die)
    faults.apply({"kind": "vacuum_stuck", "count": 2})
    _to_site(world, axes, world.truth()["sites"][0])
    world.set_vacuum(False)  # release 1: stuck
    world.set_blow(True)  # release 2: stuck
    assert _die(world, die["id"])["state"] == "on_nozzle"
    world.set_blow(True)  # still on: no new release
    assert _die(world, die["id"])["state"] == "on_nozzle"
    world.set_blow(False)
    world.set_blow(True)  # release 3: not stuck
    assert _die(world, die["id"])["state"] == "placed"
    assert faults.snapshot()["vacuum_stuck_left"] == 0


def test_vacuum_stuck_acts_only_at_place_height_and_clear_drops_it() -> None:
    world, axes, _, faults = make_world(seed=5)
    die = _present_die(world)
    _pick(world, axes, die)
    faults.apply({"kind": "vacuum_stuck"})
    axes["z"].value = -3.0
    world.set_vacuum(False)  # in the air: a normal drop, the count stays
    assert _die(world, die["id"])["state"] == "dropped"
    assert faults.snapshot()["vacuum_stuck_left"] == 1
    faults.apply({"kind": "clear"})
    assert faults.snapshot()["vacuum_stuck_left"] == 0


def test_place_slip_offsets_the_landing_pose_once() -> None:
    world, axes, _, faults = make_world(seed=4)
    dies = [d for d in world.truth()["dies"] if not d["missing"]][:2]
    sites = world.truth()["sites"][:2]
    faults.apply({"kind": "place_slip", "dx": 0.04, "dy": -0.03, "dtheta": 0.5})
    poses = []
    for die, site in zip(dies, sites, strict=True):
        _pick(world, axes, die)
        _to_site(world, axes, site)
        nominal = world.truth()["dies"]  # the carried pose just before release
        before = next(d for d in nominal if d["id"] == die["id"])
        world.set_vacuum(False)
        after = _die(world, die["id"])
        poses.append((before, after))
        assert (after["state"], after["site"]) == ("placed", site["id"])
    (b1, a1), (b2, a2) = poses
    assert a1["x"] == pytest.approx(b1["x"] + 0.04, abs=1e-9)
    assert a1["y"] == pytest.approx(b1["y"] - 0.03, abs=1e-9)
    assert a1["angle"] == pytest.approx(b1["angle"] + 0.5, abs=1e-9)
    site1 = next(s for s in world.truth()["sites"] if s["id"] == sites[0]["id"])
    assert site1["die_pose"] == {"x": a1["x"], "y": a1["y"], "angle": a1["angle"]}
    assert (a2["x"], a2["y"], a2["angle"]) == pytest.approx((b2["x"], b2["y"], b2["angle"]))
    slips = _world_faults(world, "place_slip")
    assert sorted(f["source"] for f in slips) == ["injected", "world"]
    (slip,) = [f for f in slips if f["source"] == "world"]
    assert dies[0]["id"] in slip["detail"]


def test_a_large_slip_misses_the_site() -> None:
    world, axes, _, faults = make_world(seed=4)
    die = _present_die(world)
    site = world.truth()["sites"][2]
    faults.apply({"kind": "place_slip", "dx": 3.0})
    _pick(world, axes, die)
    _to_site(world, axes, site)
    world.set_vacuum(False)
    landed = _die(world, die["id"])
    assert landed["state"] == "placed" and landed["site"] is None
    assert landed["x"] == pytest.approx(site["x"] + 3.0, abs=1e-6)


@pytest.mark.parametrize(("command", "word"), [
    ({"kind": "place_slip"}, "at least one"),
    ({"kind": "place_slip", "dx": "1"}, "place_slip.dx must be float"),
    ({"kind": "place_slip", "dy": math.nan}, "place_slip.dy must be a finite"),
    ({"kind": "place_slip", "dtheta": 1.0, "count": 0}, "place_slip.count must be >= 1"),
    ({"kind": "vacuum_stuck", "count": 0}, "vacuum_stuck.count must be >= 1"),
    ({"kind": "vacuum_stuck", "count": True}, "vacuum_stuck.count must be int"),
])
def test_bad_place_fault_commands_name_the_key(command: dict[str, Any], word: str) -> None:
    _, _, _, faults = make_world(seed=1)
    with pytest.raises(FaultCommandError, match=word):
        faults.apply(command)
    assert faults.log == []


def test_clear_drops_a_pending_place_slip() -> None:
    world, axes, _, faults = make_world(seed=4)
    faults.apply({"kind": "place_slip", "dx": 0.2, "count": 3})
    assert faults.snapshot()["place_slip"]["left"] == 3
    faults.apply({"kind": "clear"})
    assert faults.snapshot()["place_slip"] == {"dx": 0.0, "dy": 0.0, "dtheta": 0.0, "left": 0}
    die = _present_die(world)
    site = world.truth()["sites"][1]
    _pick(world, axes, die)
    _to_site(world, axes, site)
    before = _die(world, die["id"])
    world.set_vacuum(False)
    assert _die(world, die["id"])["x"] == pytest.approx(before["x"], abs=1e-9)


def test_place_faults_can_be_scheduled_from_the_sim_config(tmp_path: Any) -> None:
    path = tmp_path / "sim.toml"
    path.write_text('[[faults.scheduled]]\nat = 1.0\nkind = "vacuum_stuck"\ncount = 2\n'
                    '[[faults.scheduled]]\nat = 2.0\nkind = "place_slip"\ndx = 0.1\n')
    config = load_config(path)
    world, _, clock, faults = make_world(seed=4)
    faults.schedule(config.scheduled_faults)
    faults.poll()
    assert faults.snapshot()["vacuum_stuck_left"] == 0
    clock.advance(2.0)
    faults.poll()
    snap = faults.snapshot()
    assert snap["vacuum_stuck_left"] == 2 and snap["place_slip"]["dx"] == 0.1
    assert [f["kind"] for f in world.truth()["faults"]] == ["vacuum_stuck", "place_slip"]
    bad = tmp_path / "bad.toml"
    bad.write_text('[[faults.scheduled]]\nat = 1.0\nkind = "place_slip"\ncount = 1\n')
    with pytest.raises(SimConfigError, match=r"faults\.scheduled\[0\].*at least one"):
        load_config(bad)


def test_the_top_camera_sees_a_slipped_die_where_it_landed() -> None:
    def frame(slip: bool, release: bool = True) -> np.ndarray:
        world, axes, _, faults = make_world(perfect(), seed=4)
        die, site = _present_die(world), world.truth()["sites"][4]
        if slip:
            faults.apply({"kind": "place_slip", "dx": 0.05, "dy": -0.03})
        _pick(world, axes, die)
        _to_site(world, axes, site)
        if release:
            world.set_vacuum(False)
        axes["z"].value = 0.0
        ox, oy = world.imperfections.camera_offset  # camera axis over the site
        axes["x"].value, axes["y"].value = site["x"] - ox, site["y"] - oy
        image, _ = world.grab("top")
        return image.astype(np.float64)

    empty = frame(slip=False, release=False)  # the die still on the nozzle: not in view

    def die_centre(image: np.ndarray) -> np.ndarray:
        ys, xs = np.nonzero(np.abs(image - empty) > 20.0)  # same seed: same noise
        return np.array([xs.mean(), ys.mean()])

    shift = die_centre(frame(slip=True)) - die_centre(frame(slip=False))
    # 5 um/px, image y down = machine -y: (+0.05, -0.03) mm is (+10, +6) px
    assert shift == pytest.approx([10.0, 6.0], abs=0.5)
