"""The place faults of a running ``chipcell-sim`` (``vacuum_stuck``, ``place_slip``), made by a
real pick and place over the wires (X/Y over pymodbus, Z by raw CANopen SDO frames, the
vacuum by a pyserial IO board client) and judged on the truth file and the IO board."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
import serial

from tests.integration.test_sim_world_faults_wire import (
    KPA_TOLERANCE,
    READ_TIMEOUT,
    SEALED_KPA,
    Gantry,
    IoClient,
    _die,
    _pick_at,
)
from tests.support.simproc import SimProcess

SETTLE_S = 0.05  # wall: 0.5 s machine at 10x, 25 vacuum time constants


@pytest.fixture(scope="module")
def station() -> Iterator[tuple[SimProcess, Gantry, IoClient]]:
    with SimProcess("--time-scale", "10", "--seed", "5", truth=True) as sim:
        gantry = Gantry(sim.ready)
        ep = sim.ready["io"]
        try:
            with serial.Serial(ep["port"], ep["baudrate"], timeout=READ_TIMEOUT) as port:
                gantry.home_xy()
                gantry.enable_and_home_z()
                yield sim, gantry, IoClient(port)
        finally:
            gantry.close()


def _fault(sim: SimProcess, **command: Any) -> dict[str, Any]:
    reply = sim.control({"cmd": "fault", **command})
    assert reply["ok"], reply
    entry: dict[str, Any] = reply["entry"]
    return entry


def _free_dies(truth: dict[str, Any]) -> list[dict[str, Any]]:
    return [d for d in truth["dies"] if d["state"] == "on_wafer" and not d["missing"]
            and not d["bad"]]


def _over_site(gantry: Gantry, site: dict[str, Any]) -> None:
    gantry.move_z(0.0)
    gantry.move_xy(site["x"], site["y"])
    gantry.move_z(-8.0)  # place height


def _picked(sim: SimProcess, gantry: Gantry, board: IoClient, index: int) -> dict[str, Any]:
    die = _free_dies(sim.truth())[index]
    kpa = _pick_at(gantry, board, die)
    assert abs(kpa - SEALED_KPA) <= KPA_TOLERANCE, f"VAC_KPA {kpa}: the pick did not seal"
    assert sim.truth()["nozzle"]["carrying"] == die["id"]
    return die


def _world_events(truth: dict[str, Any], kind: str) -> list[dict[str, Any]]:
    return [f for f in truth["faults"] if f["kind"] == kind and f.get("source") == "world"]


def test_vacuum_stuck_keeps_the_die_on_the_nozzle_over_the_wire(
        station: tuple[SimProcess, Gantry, IoClient]) -> None:
    sim, gantry, board = station
    die = _picked(sim, gantry, board, 0)
    site = sim.truth()["sites"][0]
    _over_site(gantry, site)
    entry = _fault(sim, kind="vacuum_stuck")
    assert entry["t"] > 0.0 and entry["kind"] == "vacuum_stuck"
    assert board.set("VAC", 0).values == {"VAC": "0"}
    time.sleep(SETTLE_S)
    kpa = board.kpa("VAC_KPA")
    assert abs(kpa - SEALED_KPA) <= KPA_TOLERANCE, f"VAC_KPA {kpa}: the stuck valve let go"
    truth = sim.truth()
    assert _die(truth, die["id"])["state"] == "on_nozzle"
    assert truth["nozzle"]["carrying"] == die["id"] and truth["nozzle"]["valve_stuck"]
    assert any(die["id"] in e["detail"] for e in _world_events(truth, "vacuum_stuck"))
    assert {f["source"] for f in truth["faults"] if f["kind"] == "vacuum_stuck"} == {
        "injected", "world"}
    assert sim.control({"cmd": "status"})["faults"]["vacuum_stuck_left"] == 0

    gantry.move_z(0.0)  # rising Z carries the stuck die up
    up = sim.truth()
    assert _die(up, die["id"])["state"] == "on_nozzle"
    assert up["sites"][0]["die"] is None

    _over_site(gantry, site)  # vacuum on and off again: the valve works, the die is placed
    assert board.set("VAC", 1).ok
    assert board.set("VAC", 0).ok
    time.sleep(SETTLE_S)
    placed = _die(sim.truth(), die["id"])
    assert (placed["state"], placed["site"]) == ("placed", site["id"])
    assert board.kpa("VAC_KPA") <= KPA_TOLERANCE
    gantry.move_z(0.0)


def _landing_without_slip(at_pick: dict[str, Any], at_place: dict[str, Any],
                          die_id: str) -> tuple[float, float, float]:
    """Where the die would have landed: its pose relative to the nozzle axis at the pick
    (truth written then), carried to the axis position at the place (theta never turns)."""
    die = _die(at_pick, die_id)
    (ax0, ay0), (ax1, ay1) = at_pick["nozzle"]["axis"], at_place["nozzle"]["axis"]
    return ax1 + die["x"] - ax0, ay1 + die["y"] - ay0, die["angle"]


def test_place_slip_lands_the_die_offset_over_the_wire(
        station: tuple[SimProcess, Gantry, IoClient]) -> None:
    sim, gantry, board = station
    die = _picked(sim, gantry, board, 1)
    at_pick = sim.truth()
    site = at_pick["sites"][1]
    _over_site(gantry, site)
    _fault(sim, kind="place_slip", dx=0.05, dy=-0.04, dtheta=0.7)
    assert board.set("VAC", 0).ok
    truth = sim.truth()
    landed = _die(truth, die["id"])
    assert landed["state"] == "placed" and landed["site"] == site["id"]
    x, y, angle = _landing_without_slip(at_pick, truth, die["id"])
    assert landed["x"] == pytest.approx(x + 0.05, abs=1e-6)
    assert landed["y"] == pytest.approx(y - 0.04, abs=1e-6)
    assert landed["angle"] == pytest.approx(angle + 0.7, abs=1e-6)
    site_now = next(s for s in truth["sites"] if s["id"] == site["id"])
    assert site_now["die_pose"] == {"x": landed["x"], "y": landed["y"],
                                    "angle": landed["angle"]}
    assert any(die["id"] in e["detail"] for e in _world_events(truth, "place_slip"))
    gantry.move_z(0.0)

    # count 1: the next place lands where the nozzle puts it
    other = _picked(sim, gantry, board, 2)
    at_pick = sim.truth()
    _over_site(gantry, at_pick["sites"][2])
    assert board.set("VAC", 0).ok
    at_place = sim.truth()
    after = _die(at_place, other["id"])
    assert after["state"] == "placed"
    assert (after["x"], after["y"], after["angle"]) == pytest.approx(
        _landing_without_slip(at_pick, at_place, other["id"]), abs=1e-6)
    gantry.move_z(0.0)
    assert not any(f["kind"] == "crash" for f in sim.truth()["faults"])
