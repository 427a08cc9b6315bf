"""Fault policy: defaults, overrides from [faults], decisions, and errors naming the key."""

from __future__ import annotations

import pytest

from controller.fault_policy import (
    DEFAULT_RULES,
    Fallback,
    FaultClass,
    FaultPolicy,
    FaultPolicyError,
    FaultRule,
)


def test_defaults_follow_the_issue() -> None:
    p = FaultPolicy()
    # no vacuum after pick: retry twice, then mark the die and move on
    assert [str(p.decide("vacuum_not_reached", n)) for n in (1, 2, 3)] == [
        "retry 1/2",
        "retry 2/2",
        "skip_unit after 2 retries",
    ]
    assert p.decide(FaultClass.DRIVE_ALARM, 1).action == "abort"
    assert p.decide("crash", 1).action == "abort"
    assert p.decide("interlock", 1).action == "hold"
    assert set(DEFAULT_RULES) == set(FaultClass)


def test_one_vocabulary_no_aliases() -> None:
    with pytest.raises(FaultPolicyError, match=r"faults\.no_vacuum: unknown fault class .*"
                       r"vacuum_not_reached"):
        FaultPolicy.from_mapping({"no_vacuum": "retry 1 then hold"})
    p = FaultPolicy.from_mapping({"vacuum_not_reached": "retry 1 then hold"})
    assert p.rule("vacuum_not_reached") == FaultRule(1, Fallback.HOLD)


def test_overrides_in_both_forms_and_the_default_rule() -> None:
    p = FaultPolicy.from_mapping(
        {
            "drive_alarm": {"retries": 1, "then": "stop"},
            "camera_frame": "retry 5 then abort",
            "default": "abort",
        }
    )
    assert p.decide("drive_alarm", 1).retry
    assert p.decide("drive_alarm", 2).action == "stop"
    assert p.rule("camera_frame") == FaultRule(5, Fallback.ABORT)
    assert p.decide("something_new", 1).action == "abort"
    assert p.rule("vacuum_lost") == DEFAULT_RULES[FaultClass.VACUUM_LOST]
    assert p.to_mapping()["camera_frame"] == "retry 5 then abort"
    assert FaultPolicy.from_mapping(p.to_mapping()).to_mapping() == p.to_mapping()


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"vaccum_lost": "hold"}, "faults.vaccum_lost: unknown fault class"),
        ({"crash": "explode"}, "faults.crash.then: unknown fallback 'explode'"),
        ({"crash": "retry two then hold"}, "faults.crash: expected"),
        ({"crash": {"retries": 2}}, "faults.crash.then: missing"),
        ({"crash": {"retries": -1, "then": "hold"}}, "faults.crash.retries: must be 0..20"),
        ({"crash": {"retries": 1.5, "then": "hold"}}, "faults.crash.retries: must be an integer"),
        ({"crash": {"then": "hold", "after": 3}}, "faults.crash.after: unknown key"),
        ({"crash": 3}, "faults.crash: must be a string or a table"),
    ],
)
def test_bad_entries_name_the_key(table: dict[str, object], key: str) -> None:
    with pytest.raises(FaultPolicyError) as info:
        FaultPolicy.from_mapping(table)
    assert str(info.value).startswith(key)


def test_attempt_must_be_positive() -> None:
    with pytest.raises(ValueError, match="attempt"):
        FaultPolicy().decide("crash", 0)
