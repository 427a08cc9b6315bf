"""Resume after a kill: the interrupted unit is settled by asking the (fake) hardware, against
a real journal; nothing physical is replayed and a site is never used twice."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.cycle import DieTarget, Pose, SiteTarget, UnitState
from controller.job.resume import recover_unit
from controller.journal import Journal, SiteUsedError, StepStatus


class FakeHw:
    def __init__(self, valve: bool, kpa: float, seen: dict[tuple[float, float], Pose]) -> None:
        self.valve, self.kpa, self.seen = valve, kpa, seen
        self.log: list[str] = []

    def raise_z(self) -> None:
        self.log.append("raise_z")

    def vacuum_valve(self) -> bool:
        return self.valve

    def vacuum_kpa(self) -> float:
        return self.kpa

    def set_vacuum(self, on: bool) -> None:
        self.log.append(f"vacuum {int(on)}")
        self.valve = on

    def look_for_die(self, x: float, y: float) -> Pose | None:
        self.log.append(f"look {x:.3f} {y:.3f}")
        return self.seen.get((round(x, 3), round(y, 3)))


DIE = Pose(60.01, 139.99, 0.5)
SITE = Pose(200.02, 119.98, 0.3)


def journal_with(tmp_path: Path, steps: list[tuple[str, str]]) -> tuple[Journal, UnitState]:
    """A journal holding one pending unit whose steps ended as given ('done' or 'begun')."""
    j = Journal.open(tmp_path / "j.sqlite")
    j.start_job("job", "digest", die_count=3)
    uid = j.record_unit("W1-R00C01", wafer_row=0, wafer_col=1, result="pending",
                        pick_x_mm=DIE.x, pick_y_mm=DIE.y, pick_theta_deg=DIE.angle,
                        site_id="S1-01", target_x_mm=SITE.x, target_y_mm=SITE.y,
                        target_theta_deg=SITE.angle)
    for name, status in steps:
        sid = j.begin_step(uid, name, {}, site_id="S1-01" if name == "place" else None)
        if status == "done":
            j.end_step(sid, StepStatus.DONE)
    unit = UnitState(DieTarget("W1-R00C01", 0, 1, 61.2, 140.0),
                     SiteTarget("S1-01", 1, 1, 204.0, 120.0), unit_id=uid, die_pose=DIE,
                     site_pose=SITE)
    return j, unit


CYCLE = ["move_to_die", "locate_die", "move_to_pick", "pick", "measure_on_nozzle",
         "move_to_site", "locate_site", "move_to_place", "place", "verify"]


def upto(step: str, last: str = "begun") -> list[tuple[str, str]]:
    i = CYCLE.index(step)
    return [(s, "done") for s in CYCLE[:i]] + [(step, last)]


def test_die_on_the_nozzle_during_the_release_frees_the_site_and_places_again(tmp_path: Path
                                                                              ) -> None:
    j, unit = journal_with(tmp_path, upto("place"))
    assert j.site_used("S1-01")
    hw = FakeHw(valve=True, kpa=60.0, seen={})
    rec = recover_unit(j, unit, hw, 40.0)
    # measured on the nozzle again before it goes to a site (a nearly released die may move)
    assert rec.start_at == "measure_on_nozzle" and rec.result is None
    assert not j.site_used("S1-01")  # the release did not happen
    assert j.pending_steps() == []
    assert hw.log == ["raise_z"]  # nothing else moved, vacuum untouched
    j.close()


def test_released_die_found_on_its_site_is_placed_and_the_site_stays_used(tmp_path: Path
                                                                          ) -> None:
    j, unit = journal_with(tmp_path, upto("place"))
    placed = Pose(SITE.x + 0.0012, SITE.y - 0.0008, SITE.angle + 0.01)
    hw = FakeHw(valve=False, kpa=0.0, seen={(SITE.x, SITE.y): placed})
    rec = recover_unit(j, unit, hw, 40.0)
    assert rec.result == "placed"
    assert unit.post_place == pytest.approx((1.2, -0.8, 0.01), abs=1e-6)
    assert j.site_used("S1-01")
    with pytest.raises(SiteUsedError):
        j.begin_step(unit.unit_id, "place", {}, site_id="S1-01")
    j.close()


def test_released_die_nowhere_to_be_seen_is_dropped(tmp_path: Path) -> None:
    j, unit = journal_with(tmp_path, [*upto("place", "done"), ("verify", "begun")])
    rec = recover_unit(j, unit, FakeHw(valve=False, kpa=0.0, seen={}), 40.0)
    assert rec.result == "dropped"
    j.close()


def test_interrupted_pick_with_the_die_still_on_the_wafer_starts_the_unit_again(
        tmp_path: Path) -> None:
    j, unit = journal_with(tmp_path, upto("pick"))
    hw = FakeHw(valve=True, kpa=15.0, seen={(DIE.x, DIE.y): DIE})
    rec = recover_unit(j, unit, hw, 40.0)
    assert rec.start_at == "move_to_die" and unit.die_pose is None
    assert "vacuum 0" in hw.log  # an open nozzle is switched off before anything moves
    assert [s.status for s in j.steps(unit.unit_id)][-1] is StepStatus.ABANDONED
    j.close()


@pytest.mark.parametrize(("pick_status", "result"), [("done", "dropped"), ("begun", "missing")])
def test_die_gone_from_nozzle_and_wafer(tmp_path: Path, pick_status: str, result: str) -> None:
    steps = upto("pick", pick_status)
    if pick_status == "done":
        steps.append(("measure_on_nozzle", "begun"))
    j, unit = journal_with(tmp_path, steps)
    rec = recover_unit(j, unit, FakeHw(valve=False, kpa=0.0, seen={}), 40.0)
    assert rec.result == result
    j.close()


def test_only_moves_and_looks_begun_restart_the_unit_without_looking(tmp_path: Path) -> None:
    j, unit = journal_with(tmp_path, upto("locate_die"))
    hw = FakeHw(valve=False, kpa=0.0, seen={})
    rec = recover_unit(j, unit, hw, 40.0)
    assert rec.start_at == "move_to_die"
    assert hw.log == ["raise_z"]
    j.close()
