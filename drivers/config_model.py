"""The base of every configuration model (station.toml, [drivers], [geometry], the sim's TOML).

:class:`ConfigModel` is a frozen, strict pydantic model that rejects unknown keys and
non-finite numbers. :func:`validate` checks a parsed TOML table against one and turns a
``pydantic.ValidationError`` into the caller's own ``ValueError`` subclass, chained with
``from``, whose message is ``"<dotted.key>: <message>"``::

    drivers.axes.x.scale: must be > 0, got 0
    cycle.timeouts.pick: must be > 0, got -1
    station.colour: unknown key (known: id)

The first problem is the message; others are named after it (``... (and 2 more: a.b, a.c)``).
Strict means what TOML says is what is checked: a number field takes an int or a float (not a
bool, not a string), an integer field only an int, a flag only ``true``/``false``. Validators
that check a rule across fields raise :class:`FieldError` naming the key at fault, relative
to the model that raised it.
"""

from __future__ import annotations

import types
from collections.abc import Callable, Mapping
from typing import Annotated, Any, Literal, TypeVar, Union, get_args, get_origin

import pydantic
from pydantic import AfterValidator, BeforeValidator, ConfigDict

__all__ = [
    "ConfigModel",
    "ErrorFactory",
    "FieldError",
    "FloatPair",
    "IntPair",
    "NonEmptyStr",
    "dotted_errors",
    "keyed",
    "validate",
]

M = TypeVar("M", bound=pydantic.BaseModel)

#: Builds the caller's exception from (dotted key, message), e.g. ``DriverConfigError``.
ErrorFactory = Callable[[str, str], ValueError]


class ConfigModel(pydantic.BaseModel):
    """Frozen, strict, unknown keys rejected, numbers finite."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class FieldError(ValueError):
    """Raised by a model validator: ``key`` (dotted, relative to the model; ``""`` = the model
    itself, ``"[2]"`` = an item) is wrong for the reason ``message``."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key
        self.message = message


def _nonblank(value: str) -> str:
    if not value.strip():
        raise ValueError("must not be empty")
    return value


#: A string that is not empty or blank.
NonEmptyStr = Annotated[str, AfterValidator(_nonblank)]


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _float_pair(value: Any) -> Any:
    if isinstance(value, list | tuple) and len(value) == 2 and all(map(_is_number, value)):
        return (float(value[0]), float(value[1]))
    raise ValueError(f"must be a pair [a, b] of numbers, got {value!r}")


def _int_pair(value: Any) -> Any:
    if isinstance(value, list | tuple) and len(value) == 2 and all(
        isinstance(v, int) and not isinstance(v, bool) for v in value
    ):
        return (value[0], value[1])
    raise ValueError(f"must be a pair [a, b] of integers, got {value!r}")


#: ``[a, b]`` of two finite numbers (a TOML array), held as a tuple of floats.
FloatPair = Annotated[tuple[float, float], BeforeValidator(_float_pair)]
#: ``[a, b]`` of two integers, held as a tuple.
IntPair = Annotated[tuple[int, int], BeforeValidator(_int_pair)]


def keyed(cls: type[ValueError]) -> ErrorFactory:
    """An :data:`ErrorFactory` for an exception that takes one message argument."""

    def make(key: str, message: str) -> ValueError:
        return cls(f"{key}: {message}" if key else message)

    return make


def validate(
    model: type[M],
    data: Any,
    *,
    error: ErrorFactory,
    prefix: str = "",
    context: Mapping[str, Any] | None = None,
) -> M:
    """``model`` checked from ``data`` (a parsed TOML table); on failure ``error(key, message)``
    for the first problem, ``key`` dotted under ``prefix`` (``""``: the table itself), chained
    from the pydantic error.
    ``context`` reaches the model's validators (``info.context``)."""
    try:
        return model.model_validate(data, context=dict(context) if context else None)
    except pydantic.ValidationError as exc:
        problems = dotted_errors(exc, model, prefix)
        key, message = problems[0]
        if len(problems) > 1:
            message += f" (and {len(problems) - 1} more: {', '.join(k for k, _ in problems[1:])})"
        raise error(key, message) from exc


def dotted_errors(
    exc: pydantic.ValidationError, model: type[pydantic.BaseModel], prefix: str = ""
) -> list[tuple[str, str]]:
    """Every problem of ``exc`` as (dotted key under ``prefix``, message), in pydantic's order
    (one per key)."""
    out: list[tuple[str, str]] = []
    seen: set[str] = set()
    for err in exc.errors():
        key, message = _explain(err, model, prefix)
        if key not in seen:
            seen.add(key)
            out.append((key, message))
    return out


# --- error translation --------------------------------------------------------------------------
def _explain(err: Any, model: type[pydantic.BaseModel], prefix: str) -> tuple[str, str]:
    parts, target, owner = _walk(model, err["loc"])
    kind: str = err["type"]
    ctx: Mapping[str, Any] = err.get("ctx") or {}
    got = err.get("input")
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        parts.append(str(ctx.get("discriminator", "kind")).strip("'"))
        if kind == "union_tag_not_found":
            return _join(prefix, parts), "missing"
        expected = str(ctx.get("expected_tags", "")).replace("'", "")
        return _join(prefix, parts), f"must be one of {expected}, got {ctx.get('tag')!r}"
    if kind in ("value_error", "assertion_error"):
        problem = ctx.get("error")
        if isinstance(problem, FieldError):
            if problem.key:
                parts.extend(_split(problem.key))
            return _join(prefix, parts), problem.message
        text = str(problem) if problem is not None else str(err["msg"])
        return _join(prefix, parts), text
    if kind == "extra_forbidden":
        known = sorted(owner.model_fields) if owner is not None else []
        return _join(prefix, parts), f"unknown key (known: {', '.join(known) or 'none'})"
    if kind == "literal_error":
        literals = [t for t in (target, *get_args(target)) if get_origin(t) is Literal]
        if literals:
            choices = ", ".join(str(c) for c in get_args(literals[0]))
            return _join(prefix, parts), f"must be one of {choices}, got {got!r}"
    return _join(prefix, parts), _MESSAGES.get(kind, _pydantic_message)(ctx, got, err)


def _pydantic_message(ctx: Mapping[str, Any], got: Any, err: Any) -> str:
    return f"{str(err['msg'])[:1].lower()}{str(err['msg'])[1:]}, got {got!r}"


_Msg = Callable[[Mapping[str, Any], Any, Any], str]
_MESSAGES: dict[str, _Msg] = {
    "missing": lambda c, g, e: "missing",
    "greater_than": lambda c, g, e: f"must be > {_num(c['gt'])}, got {g!r}",
    "greater_than_equal": lambda c, g, e: f"must be >= {_num(c['ge'])}, got {g!r}",
    "less_than": lambda c, g, e: f"must be < {_num(c['lt'])}, got {g!r}",
    "less_than_equal": lambda c, g, e: f"must be <= {_num(c['le'])}, got {g!r}",
    "float_type": lambda c, g, e: f"must be a number, got {g!r}",
    "finite_number": lambda c, g, e: f"must be finite, got {g!r}",
    "int_type": lambda c, g, e: f"must be an integer, got {g!r}",
    "bool_type": lambda c, g, e: f"must be true or false, got {g!r}",
    "string_type": lambda c, g, e: f"must be a string, got {g!r}",
    "string_too_short": lambda c, g, e: "must not be empty",
    "model_type": lambda c, g, e: f"must be a table, got {type(g).__name__}",
    "model_attributes_type": lambda c, g, e: f"must be a table, got {type(g).__name__}",
    "dict_type": lambda c, g, e: f"must be a table, got {type(g).__name__}",
    "list_type": lambda c, g, e: f"must be an array, got {type(g).__name__}",
    "tuple_type": lambda c, g, e: f"must be an array, got {type(g).__name__}",
}


def _num(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _join(prefix: str, parts: list[str]) -> str:
    out = prefix
    for part in parts:
        if part.startswith("["):
            out += part
        else:
            out = f"{out}.{part}" if out else part
    return out


def _split(key: str) -> list[str]:
    out: list[str] = []
    for piece in key.split("."):
        name, bracket, rest = piece.partition("[")
        if name:
            out.append(name)
        if bracket:
            out.extend(f"[{item}" for item in rest.split("[") if item)
    return out


def _walk(
    model: type[pydantic.BaseModel], loc: tuple[int | str, ...]
) -> tuple[list[str], Any, type[pydantic.BaseModel] | None]:
    """Follow ``loc`` through the types from ``model``: the TOML key parts (union tags
    dropped), the type at the end and the model holding the last key (for 'known:')."""
    parts: list[str] = []
    tp: Any = model
    tag_field: str | None = None
    owner: type[pydantic.BaseModel] | None = model
    for part in loc:
        tp, tag_field = _unwrap(tp, tag_field)
        if _is_union(tp):
            members = [m for m in get_args(tp) if m is not type(None)]
            chosen = next((m for m in members if _is_tag(m, tag_field, part)), None)
            if chosen is not None:
                tp = chosen  # this loc element was the union's tag, not a key
                continue
            if len(members) == 1:
                tp, tag_field = _unwrap(members[0], None)
        tag_field = None
        if isinstance(tp, type) and issubclass(tp, pydantic.BaseModel):
            owner = tp
            info = tp.model_fields.get(str(part))
            tp = info.annotation if info is not None else None
            tag_field = _tag_field(info.discriminator) if info is not None else None
            parts.append(str(part))
        elif get_origin(tp) in (dict, Mapping):
            owner = None
            tp = get_args(tp)[1]
            parts.append(str(part))
        elif get_origin(tp) in (list, tuple) and isinstance(part, int):
            args = [a for a in get_args(tp) if a is not Ellipsis]
            tp = args[min(part, len(args) - 1)] if args else None
            parts.append(f"[{part}]")
        else:
            tp = None
            parts.append(f"[{part}]" if isinstance(part, int) else str(part))
    return parts, _unwrap(tp, None)[0], owner


def _tag_field(discriminator: Any) -> str | None:
    return discriminator if isinstance(discriminator, str) else None


def _unwrap(tp: Any, tag_field: str | None) -> tuple[Any, str | None]:
    """``tp`` without ``Annotated``, and the discriminator field its metadata names."""
    while get_origin(tp) is Annotated:
        args = get_args(tp)
        for meta in args[1:]:
            tag_field = _tag_field(getattr(meta, "discriminator", None)) or tag_field
        tp = args[0]
    return tp, tag_field


def _is_union(tp: Any) -> bool:
    return get_origin(tp) in (Union, types.UnionType)


def _is_tag(member: Any, tag_field: str | None, part: int | str) -> bool:
    """Whether ``part`` is the tag pydantic put in the loc for ``member`` of a union: the
    value of its discriminator field, or (plain unions) the member's type name."""
    member, _ = _unwrap(member, None)
    if tag_field is None:
        return getattr(member, "__name__", None) == part
    if _is_union(member):
        return any(_is_tag(m, tag_field, part) for m in get_args(member))
    if isinstance(member, type) and issubclass(member, pydantic.BaseModel):
        info = member.model_fields.get(tag_field)
        if info is not None:
            ann, _ = _unwrap(info.annotation, None)
            return get_origin(ann) is Literal and part in get_args(ann)
    return False
