"""Journal: write-ahead steps, units, faults, events, site guard, resume, and SIGKILL safety."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from controller.journal import (
    Journal,
    JournalError,
    JournalMismatchError,
    SiteUsedError,
    StepStatus,
    UnitResult,
)


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def journal(tmp_path: Path, clock: Clock) -> Iterator[Journal]:
    j = Journal.open(tmp_path / "run" / "journal.sqlite", clock=clock)
    j.start_job("J1", "digest-a", station_id="sim-1", die_count=3)
    yield j
    j.close()


def test_open_uses_wal_and_full_sync(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite"
    Journal.open(path).close()
    conn = sqlite3.connect(path)
    try:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    finally:
        conn.close()
    with Journal.open(path) as j:
        assert j.settings() == {"journal_mode": "wal", "synchronous": 2}  # 2 = FULL


def test_a_non_journal_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "junk.sqlite"
    path.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(JournalError, match=r"junk\.sqlite"):
        Journal.open(path)


def test_other_schema_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "j.sqlite"
    Journal.open(path).close()
    conn = sqlite3.connect(path)
    conn.execute("UPDATE meta SET value='99' WHERE key='schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(JournalError, match="schema version 99"):
        Journal.open(path)


def test_no_current_job(tmp_path: Path) -> None:
    with Journal.open(tmp_path / "j.sqlite") as j:
        with pytest.raises(JournalError, match="no current job"):
            j.counters()
        with pytest.raises(JournalError, match="no job to resume"):
            j.resume_job()
        assert j.latest_job() is None


def test_start_job_is_idempotent_and_checks_the_digest(journal: Journal, tmp_path: Path) -> None:
    again = journal.start_job("J1", "digest-a")
    assert again.resumed and again.die_count == 3 and again.station_id == "sim-1"
    with pytest.raises(JournalMismatchError, match="recipe digest digest-a, got digest-b"):
        journal.start_job("J1", "digest-b")
    fresh = journal.start_job("J2", "digest-c", die_count=5)
    assert not fresh.resumed
    assert journal.job_id == "J2"
    assert journal.resume_job("J1").job_id == "J1"


def test_step_write_ahead_then_done_adds_step_time(journal: Journal, clock: Clock) -> None:
    unit = journal.record_unit(
        "W1-R00C00",
        wafer_id="W1",
        wafer_row=0,
        wafer_col=0,
        expected_x_mm=60.0,
        expected_y_mm=140.0,
    )
    step = journal.begin_step(unit, "pick", {"z": -8.0})
    # committed before the action: a second connection sees it
    other = Journal.open(journal.path)
    other.resume_job("J1")
    assert [s.step_id for s in other.pending_steps()] == [step]
    assert other.last_incomplete_step() is not None
    clock.t += 0.25
    journal.end_step(step, "done", {"vacuum_kpa": 61.0})
    rec = other.step(step)
    assert rec.status is StepStatus.DONE and rec.duration == pytest.approx(0.25)
    assert rec.data == {"z": -8.0} and rec.result_data == {"vacuum_kpa": 61.0}
    assert other.pending_steps() == [] and other.last_incomplete_step() is None
    clock.t += 1.0
    s2 = journal.begin_step(unit, "pick")
    clock.t += 0.5
    journal.end_step(s2, StepStatus.FAILED)
    assert other.unit(unit).step_times == {"pick": pytest.approx(0.75)}
    other.close()


def test_end_step_is_idempotent_but_not_contradictory(journal: Journal) -> None:
    unit = journal.record_unit("W1-R00C01")
    step = journal.begin_step(unit, "place", site_id="S1-00")
    journal.end_step(step, "done")
    journal.end_step(step, "done")
    with pytest.raises(JournalMismatchError, match="already done"):
        journal.end_step(step, "failed")
    with pytest.raises(JournalMismatchError, match="unknown"):
        journal.end_step(step, "maybe")
    with pytest.raises(JournalMismatchError, match="no such step"):
        journal.end_step(9999)
    with pytest.raises(JournalMismatchError, match="no such unit"):
        journal.begin_step(9999, "pick")


def test_units_upsert_by_die_and_reject_unknown_fields(journal: Journal) -> None:
    u1 = journal.record_unit("W1-R00C00", wafer_row=0, wafer_col=0)
    u2 = journal.record_unit("W1-R00C00", pick_x_mm=60.01, pick_theta_deg=1.5)
    assert u1 == u2
    rec = journal.unit(u1)
    assert rec.wafer_row == 0 and rec.pick_x_mm == pytest.approx(60.01)
    assert rec.result is UnitResult.PENDING and rec.finished is None
    with pytest.raises(JournalMismatchError, match="unknown unit field"):
        journal.record_unit("W1-R00C00", colour="red")
    with pytest.raises(JournalMismatchError, match="result: unknown 'great'"):
        journal.update_unit(u1, result="great")
    with pytest.raises(JournalMismatchError, match="must be finite"):
        journal.update_unit(u1, post_dx_mm=float("nan"))
    journal.update_unit(u1, result=UnitResult.PLACED, site_id="S1-00", post_dx_mm=0.004)
    assert journal.unit_for_die("W1-R00C00").result is UnitResult.PLACED  # type: ignore[union-attr]
    assert journal.unit_for_die("W1-R07C07") is None
    assert journal.unit(u1).finished is not None


def test_site_used_and_never_place_twice(journal: Journal) -> None:
    a = journal.record_unit("W1-R00C00")
    b = journal.record_unit("W1-R00C01")
    assert not journal.site_used("S1-00")
    s = journal.begin_step(a, "place", site_id="S1-00")
    assert journal.site_used("S1-00")  # unresolved: may hold a die
    with pytest.raises(SiteUsedError, match="S1-00"):
        journal.begin_step(b, "place", site_id="S1-00")
    journal.end_step(s, "failed")  # die not released: the site is free again
    assert not journal.site_used("S1-00")
    s = journal.begin_step(b, "place", site_id="S1-00")
    journal.end_step(s, "done")
    journal.update_unit(b, result="placed", site_id="S1-00")
    assert journal.sites_used() == {"S1-00"}
    with pytest.raises(SiteUsedError):
        journal.begin_step(a, "place", site_id="S1-00")
    # the refused step left no row behind
    assert [st.site_id for st in journal.steps(a)] == ["S1-00"]


def test_counters_faults_events_and_uph(journal: Journal, clock: Clock) -> None:
    results = ["placed", "placed", "skipped_bad", "missing", "dropped", "pick_failed", "pending"]
    for i, result in enumerate(results):
        clock.t += 10.0
        journal.record_unit(f"W1-R00C{i:02d}", result=result)
    c = journal.counters()
    assert (c.planned, c.placed, c.skipped_bad, c.missing, c.dropped, c.pick_failed) == (
        3,
        2,
        1,
        1,
        1,
        1,
    )
    assert c.pending == 1 and c.finished == 6 and c.skipped_total == 2 and c.failed_total == 2
    assert journal.uph() == pytest.approx(3600.0 * 2 / 20.0)
    for i in range(7):
        journal.record_fault(
            "vacuum_not_reached",
            f"no vacuum {i}",
            die_id="W1-R00C05",
            axis=None,
            site_id=None,
            action=f"retry {i}",
        )
    last = journal.faults(limit=2)
    assert [f.message for f in last] == ["no vacuum 5", "no vacuum 6"]
    assert journal.counters().faults == 7
    journal.record_event("strip_indexed", "S2", {"index_s": 1.5})
    journal.record_event("wafer_done", "W1")
    assert [e.kind for e in journal.events()] == ["strip_indexed", "wafer_done"]
    assert journal.events("strip_indexed")[0].data == {"index_s": 1.5}
    cur = journal.current_unit()
    assert cur is not None and cur.die_id == "W1-R00C06"


def test_finish_job_and_latest(journal: Journal) -> None:
    journal.finish_job("complete", {"uph": 300})
    assert journal.job.status == "complete" and journal.job.data == {"uph": 300}
    with pytest.raises(JournalMismatchError):
        journal.finish_job("exploded")
    assert journal.latest_job().job_id == "J1"  # type: ignore[union-attr]


def test_find_job_reads_another_job_without_making_it_current(journal: Journal) -> None:
    journal.finish_job("complete")
    journal.start_job("J2", "digest-2")
    found = journal.find_job("J1")
    assert found is not None and found.job_id == "J1" and found.status == "complete"
    assert journal.job_id == "J2"
    assert journal.find_job("nope") is None


def test_concurrent_reader_thread_sees_consistent_counters(journal: Journal) -> None:
    import threading

    errors: list[BaseException] = []
    stop = threading.Event()

    def reader() -> None:
        try:
            while not stop.is_set():
                c = journal.counters()
                assert c.placed + c.pending <= 50
        except BaseException as exc:
            errors.append(exc)

    t = threading.Thread(target=reader)
    t.start()
    try:
        for i in range(50):
            u = journal.record_unit(f"W1-R{i:02d}C00")
            s = journal.begin_step(u, "pick")
            journal.end_step(s)
            journal.update_unit(u, result="placed")
    finally:
        stop.set()
        t.join()
    assert errors == []
    assert journal.counters().placed == 50


WRITER = textwrap.dedent(
    """
    import sys
    from controller.journal import Journal
    j = Journal.open(sys.argv[1])
    j.start_job("K", "d", die_count=100000)
    i = 0
    while True:
        u = j.record_unit(f"D{i:06d}", wafer_row=i, expected_x_mm=float(i))
        s = j.begin_step(u, "pick", {"i": i})
        print(f"begun {i} {s}", flush=True)
        j.end_step(s, "done")
        s = j.begin_step(u, "place", {"i": i}, site_id=f"S{i}")
        j.end_step(s, "done")
        j.update_unit(u, result="placed", site_id=f"S{i}")
        print(f"placed {i}", flush=True)
        i += 1
    """
)


@pytest.mark.parametrize("kill_after", [1, 7, 40])
def test_sigkill_at_any_instant_leaves_a_sound_journal(tmp_path: Path, kill_after: int) -> None:
    path = tmp_path / "killed.sqlite"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    committed: list[str] = []
    try:
        assert proc.stdout is not None
        while len(committed) < 2 * kill_after:
            line = proc.stdout.readline()
            if not line:
                break
            committed.append(line.split()[0] + " " + line.split()[1])
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
        if proc.stdout is not None:
            proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    assert len(committed) == 2 * kill_after, "writer died early"
    with Journal.open(path) as j:
        assert j.integrity_check() == "ok"
        job = j.resume_job()
        assert job.job_id == "K"
        units = j.units()
        placed = {u.die_id for u in j.units("placed")}
        # everything the writer reported as committed is there
        for entry in committed:
            kind, i = entry.split()
            assert j.unit_for_die(f"D{int(i):06d}") is not None
            if kind == "placed":
                assert f"D{int(i):06d}" in placed
        # at most one step open (the one in flight), and only steps of the last unit
        pending = j.pending_steps()
        assert len(pending) <= 1
        last = units[-1]
        assert all(s.unit_id == last.unit_id for s in pending)
        # no site twice, every placed unit has a done place step
        assert len(j.sites_used()) == len(set(j.sites_used()))
        for u in j.units("placed"):
            assert any(
                s.step == "place" and s.status is StepStatus.DONE for s in j.steps(u.unit_id)
            )
        # resume continues: resolve the open step, write on
        for s in pending:
            j.end_step(s.step_id, "abandoned")
        new_unit = j.record_unit("after-resume")
        j.end_step(j.begin_step(new_unit, "pick"))
        assert j.pending_steps() == []
