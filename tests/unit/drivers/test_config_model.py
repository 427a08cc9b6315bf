"""drivers.config_model: strict TOML types, and pydantic errors turned into the caller's own
'<dotted.key>: <message>' error."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import pydantic
import pytest
from pydantic import Field, model_validator

from drivers.config_model import (
    ConfigModel,
    FieldError,
    FloatPair,
    NonEmptyStr,
    keyed,
    validate,
)


class ExampleError(ValueError):
    """The caller's own error."""


class Tcp(ConfigModel):
    kind: Literal["link"]
    transport: Literal["tcp"]
    port: Annotated[int, Field(ge=1, le=65535)]


class Rtu(ConfigModel):
    kind: Literal["link"]
    transport: Literal["rtu"]
    device: NonEmptyStr


class Node(ConfigModel):
    kind: Literal["node"]
    node_id: Annotated[int, Field(ge=1, le=127)]
    mode: Literal["a", "b"] | None = None
    source: int | str = 0


Links = Annotated[Tcp | Rtu, Field(discriminator="transport")]
Parts = Annotated[Links | Node, Field(discriminator="kind")]


class Root(ConfigModel):
    parts: dict[str, Parts] = Field(default_factory=dict)
    rate: float = 1.0
    count: int = 1
    flag: bool = False
    origin: FloatPair = (0.0, 0.0)
    items: list[dict[str, Any]] = Field(default_factory=list)

    @model_validator(mode="after")
    def _rule(self) -> Root:
        for i, item in enumerate(self.items):
            if "at" not in item:
                raise FieldError(f"items[{i}]", "needs at")
        if self.rate > 10:
            raise FieldError("rate", f"must be <= 10 with count {self.count}, got {self.rate:g}")
        return self


def check(data: Any) -> str:
    with pytest.raises(ExampleError) as info:
        validate(Root, data, error=keyed(ExampleError), prefix="top")
    assert isinstance(info.value.__cause__, pydantic.ValidationError)
    return str(info.value)


def test_numbers_as_toml_writes_them() -> None:
    r = validate(Root, {"rate": 3, "count": 2, "origin": [1, 2.5]}, error=keyed(ExampleError))
    assert r.rate == 3.0 and isinstance(r.rate, float) and r.origin == (1.0, 2.5)
    assert check({"rate": True}) == "top.rate: must be a number, got True"
    assert check({"rate": "3"}) == "top.rate: must be a number, got '3'"
    assert check({"rate": float("nan")}) == "top.rate: must be finite, got nan"
    assert check({"count": 2.0}) == "top.count: must be an integer, got 2.0"
    assert check({"flag": 1}) == "top.flag: must be true or false, got 1"
    assert check({"origin": [1]}) == "top.origin: must be a pair [a, b] of numbers, got [1]"


def test_models_are_frozen() -> None:
    r = validate(Root, {}, error=keyed(ExampleError))
    with pytest.raises(pydantic.ValidationError):
        r.rate = 2.0  # type: ignore[misc]


def test_union_tags_are_not_keys() -> None:
    assert check({"parts": {"a": {"kind": "link", "transport": "tcp", "port": 0}}}) == \
        "top.parts.a.port: must be >= 1, got 0"
    assert check({"parts": {"a": {"kind": "link", "transport": "rtu", "device": ""}}}) == \
        "top.parts.a.device: must not be empty"
    assert check({"parts": {"a": {"kind": "link", "transport": "udp"}}}) == \
        "top.parts.a.transport: must be one of tcp, rtu, got 'udp'"
    assert check({"parts": {"a": {"kind": "link"}}}) == "top.parts.a.transport: missing"
    assert check({"parts": {"a": {"kind": "bus"}}}) == \
        "top.parts.a.kind: must be one of link, node, got 'bus'"
    assert check({"parts": {"a": {"kind": "node", "node_id": 1, "mode": "c"}}}) == \
        "top.parts.a.mode: must be one of a, b, got 'c'"
    assert check({"parts": {"a": {"kind": "node", "node_id": 1, "source": 1.5}}}) == \
        "top.parts.a.source: must be an integer, got 1.5"


def test_unknown_keys_list_the_known_ones() -> None:
    assert check({"parts": {"a": {"kind": "link", "transport": "tcp", "port": 1, "device": "d"}}}
                 ) == "top.parts.a.device: unknown key (known: kind, port, transport)"
    assert check({"colour": 1}) == \
        "top.colour: unknown key (known: count, flag, items, origin, parts, rate)"


def test_rules_across_fields_name_their_key() -> None:
    assert check({"rate": 11}) == "top.rate: must be <= 10 with count 1, got 11"
    assert check({"items": [{"at": 1}, {"kind": "x"}]}) == "top.items[1]: needs at"
    assert check({"items": [3]}) == "top.items[0]: must be a table, got int"
    assert check(3) == "top: must be a table, got int"


def test_several_problems_one_message_and_a_two_argument_error() -> None:
    from drivers.errors import DriverConfigError

    with pytest.raises(DriverConfigError) as info:
        validate(Root, {"rate": "x", "count": "y"}, error=DriverConfigError, prefix="drivers")
    assert str(info.value) == "drivers.rate: must be a number, got 'x' (and 1 more: drivers.count)"
    assert info.value.key == "drivers.rate"
