"""The pure PackML mapping of the OPC UA server and the [opcua] config rules."""

from __future__ import annotations

import pytest

from controller.line.opcua_config import OpcUaConfig, OpcUaConfigError, OpcUaUser
from controller.line.opcua_model import (
    MODE_NUMBERS,
    STATE_NUMBERS,
    Counts,
    counts_of,
    mode_of_number,
    state_levels,
)
from controller.station.states import Mode, State


def test_tr88_state_numbers() -> None:
    assert sorted(STATE_NUMBERS.values()) == list(range(1, 18))
    assert STATE_NUMBERS[State.EXECUTE] == 6 and STATE_NUMBERS[State.HELD] == 11
    assert STATE_NUMBERS[State.STOPPED] == 2 and STATE_NUMBERS[State.COMPLETE] == 17


def test_state_levels_nest_as_opc_30050() -> None:
    assert state_levels(State.ABORTED) == state_levels(State.ABORTED).__class__(
        "Aborted", "", "", 9)
    lv = state_levels(State.STOPPED)
    assert (lv.base, lv.machine, lv.execute) == ("Cleared", "Stopped", "")
    lv = state_levels(State.HELD)
    assert (lv.base, lv.machine, lv.execute, lv.number) == ("Cleared", "Running", "Held", 11)


def test_modes() -> None:
    assert MODE_NUMBERS == {Mode.PRODUCE: 1, Mode.MAINTENANCE: 2, Mode.MANUAL: 3}
    assert mode_of_number(2) is Mode.MAINTENANCE
    with pytest.raises(ValueError, match="unknown unit mode 7; modes: 1 Produce"):
        mode_of_number(7)


def test_counts() -> None:
    status = {"counters": {"finished": 9, "failed_total": 2, "placed": 6}}
    now = counts_of(status)
    assert now == Counts(9, 2, 6)
    assert now.minus(Counts(4, 1, 3)) == Counts(5, 1, 3)
    assert counts_of({"counters": None}) == Counts(0, 0, 0)


def test_passwords_come_from_the_environment() -> None:
    cfg = OpcUaConfig(users=[OpcUaUser(name="a", password_env="PW_A")])
    assert cfg.passwords({"PW_A": "x"}) == {"a": "x"}
    with pytest.raises(OpcUaConfigError, match=r"^opcua\.users\[0\]\.password_env: .*PW_A"):
        cfg.passwords({})


def test_loopback_needs_nothing_and_pairs_are_checked() -> None:
    assert OpcUaConfig(enabled=True).loopback
    with pytest.raises(ValueError, match="private_key"):
        OpcUaConfig(certificate="c.der")
    with pytest.raises(ValueError, match="listed twice"):
        OpcUaConfig(users=[OpcUaUser(name="a", password_env="A"),
                           OpcUaUser(name="a", password_env="B")])
