"""One schema layer for the configuration formats: scenarios, suites, sweep specs, hyperparameters, tuned policies.

Each format declares its structure as pydantic models built on :class:`Schema`: unknown keys are refused, scalars
are strictly typed (a boolean is not a number, a float is not an integer, a string is not a number; NaN and the
infinities are refused), ranges and list lengths are declared with the field. :func:`validate` turns a
:class:`pydantic.ValidationError` into one ``ValueError`` in the style of the format's messages: the file (the
``label``), the key path, the bad value and what is allowed (the field's ``description``), and for an unknown key a
"did you mean" hint and the valid keys. The domain checks that build what will run (the env of a scenario, the
controllers of a sweep, a suite's members) stay in the loaders, after this check.

The search-space vocabulary (:class:`Distribution`, :data:`DISTRIBUTIONS`) is the one of sweep specs' ``random``
axes, suites' ``ranges`` and tuning (the names of a controller's ``search_space``, ``policies.base.DISTRIBUTIONS``):
``uniform = [lo, hi]``, ``log_uniform = [lo, hi]``, ``int_uniform = [lo, hi]`` and ``choice = [v1, v2, ...]``;
``lo`` and ``hi`` of ``uniform`` and ``log_uniform`` may be lists of one length (each coordinate drawn in its
interval: a pair such as ``env.circle_center``). ``box = [[lo1, lo2], [hi1, hi2]]``, the suites' former spelling
of a uniform pair, still reads (as ``uniform``) in saved runs.
"""

from __future__ import annotations

import difflib
import json
import math
import re
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, ClassVar, Literal, TypeVar, Union, get_args, get_origin

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    create_model,
    model_validator,
)
from pydantic.fields import FieldInfo

__all__ = [
    "Schema",
    "table",
    "validate",
    "did_you_mean",
    "describe",
    "canonical",
    "plain",
    "Distribution",
    "DISTRIBUTIONS",
    "search_space",
    "Int",
    "Number",
    "Text",
    "Flag",
    "Value",
    "Values",
    "Tables",
]

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)


class Schema(BaseModel):
    """The base of every format's models: unknown keys refused, finite numbers only (scalars strictly typed through
    :data:`Int`, :data:`Number`, :data:`Text` and :data:`Flag`)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    #: What the keys of this table are called in messages ("unknown {what} 'x'").
    what: ClassVar[str] = "key"
    #: What a value of this table's type is, when it is not a table of these keys ("must be {allowed}").
    allowed: ClassVar[str | None] = None
    #: How a value error reads: "toml" (``[section] key must be ..., got VALUE``) or "dotted" (``a.b = VALUE:
    #: expected ...``), from the model validated.
    style: ClassVar[str] = "toml"

    @classmethod
    def item_label(cls, n: int, item: Any) -> str:
        """How an entry of a list of these tables is named in messages: ``#n`` and its name (or kind), if it has one."""
        name = item.get("name", item.get("kind")) if isinstance(item, Mapping) else None
        return f"#{n + 1}" + (f" ({name})" if isinstance(name, str) and name else "")


def table(name: str, base: type[Schema] = Schema, /, **fields: Any) -> type[Schema]:
    """A model built at run time (keys read from a signature): ``fields`` as in :func:`pydantic.create_model`."""
    out: type[Schema] = create_model(name, __base__=base, **fields)
    return out


# -- scalars and values -----------------------------------------------------------------------------------
Int = StrictInt
Number = StrictInt | StrictFloat  # an int stays an int (values are keyed as written); a bool is neither
Text = StrictStr
Flag = StrictBool


def canonical(obj: Any) -> str:
    """Canonical JSON: sorted keys, no spaces, ASCII, floats as repr, no NaN."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def plain(v: Any) -> Any:
    """A plain, finite JSON-able copy of a TOML/JSON value (tuples become lists, keys strings)."""
    if v is None:
        raise ValueError("a value is null/None; give a TOML value")
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"{v!r} is not a finite number")
    if isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): plain(x) for k, x in v.items()}
    raise ValueError(f"{v!r} ({type(v).__name__}) is not a number, boolean, string, list or table")


def _distinct(values: list[Any]) -> list[Any]:
    seen: set[str] = set()
    for v in values:
        if canonical(v) in seen:
            raise ValueError(f"the value {v!r} is given twice (values must be distinct)")
        seen.add(canonical(v))
    return values


def _as_list(v: Any) -> Any:
    return [v] if isinstance(v, Mapping) else v


#: A TOML value: a number, boolean, string, list or table, finite, never null.
Value = Annotated[Any, AfterValidator(plain)]
#: A non-empty list of distinct values (a grid axis, a linked axis, a choice).
Values = Annotated[
    list[Value], Field(min_length=1, description="a non-empty list of values"), AfterValidator(_distinct)
]
#: A list of tables (``[[name]]``); a single table reads as a list of one.
Tables = Annotated[list[T], BeforeValidator(_as_list)]


# -- the search-space vocabulary --------------------------------------------------------------------------
#: The distributions and their value forms (the names are those of ``policies.base.DISTRIBUTIONS``).
DISTRIBUTIONS: dict[str, str] = {
    "uniform": "[lo, hi] with lo < hi (numbers, or lists of numbers of one length)",
    "log_uniform": "[lo, hi] with 0 < lo < hi (numbers, or lists of numbers of one length)",
    "int_uniform": "[lo, hi], integers with lo < hi",
    "choice": "a non-empty list [v, ...] of distinct values",
}
_Bounds = Annotated[list[Number | list[Number]], Field(min_length=2, max_length=2)]


class Distribution(Schema):
    """One random axis: exactly one of :data:`DISTRIBUTIONS`."""

    allowed: ClassVar[str | None] = (
        f"a distribution, a table with one of {', '.join(DISTRIBUTIONS)} (e.g. {{ uniform = [0, 1] }})"
    )
    what: ClassVar[str] = "distribution"

    uniform: Annotated[_Bounds, Field(description=DISTRIBUTIONS["uniform"])] | None = None
    log_uniform: Annotated[_Bounds, Field(description=DISTRIBUTIONS["log_uniform"])] | None = None
    int_uniform: (
        Annotated[list[Int], Field(min_length=2, max_length=2, description=DISTRIBUTIONS["int_uniform"])] | None
    ) = None
    choice: Annotated[Values, Field(description=DISTRIBUTIONS["choice"])] | None = None

    @model_validator(mode="before")
    @classmethod
    def _box(cls, data: Any) -> Any:
        return {"uniform": data["box"]} if isinstance(data, Mapping) and set(data) == {"box"} else data

    @model_validator(mode="after")
    def _one(self) -> Distribution:
        given = [k for k in DISTRIBUTIONS if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                f"a distribution is a table with exactly one of {', '.join(DISTRIBUTIONS)} (e.g. {{ uniform = [0, "
                f"1] }}), got {', '.join(given) or 'none'}"
            )
        kind, args = self.kind, list(self.args)
        if kind in ("uniform", "log_uniform"):
            lo, hi = ([x] if not isinstance(x, list) else x for x in args)
            if isinstance(args[0], list) != isinstance(args[1], list) or len(lo) != len(hi) or not lo:
                raise ValueError(f"{kind} needs [lo, hi] with lo and hi numbers or lists of one length, got {args!r}")
        else:
            lo, hi = [args[0]], [args[-1]]
        if kind != "choice" and not all(a < b for a, b in zip(lo, hi)):
            raise ValueError(f"{kind} needs lo < hi{' in each coordinate' * isinstance(args[0], list)}, got {args!r}")
        if kind == "log_uniform" and not all(a > 0 for a in lo):
            raise ValueError(f"log_uniform needs 0 < lo, got {args!r}")
        return self

    @property
    def kind(self) -> str:
        """The distribution's name."""
        return next(k for k in DISTRIBUTIONS if getattr(self, k) is not None)

    @property
    def args(self) -> tuple[Any, ...]:
        """``(lo, hi)``, or the choices."""
        return tuple(getattr(self, self.kind))

    def spec(self) -> dict[str, list[Any]]:
        """The distribution as data (``{"uniform": [lo, hi]}``)."""
        return {self.kind: list(self.args)}


def search_space(space: Any, label: str = "search_space") -> dict[str, Distribution]:
    """A search space (keyword -> distribution, e.g. a controller's ``search_space``) in this vocabulary.

    Raises:
        ValueError: naming the keyword and what is wrong, as :func:`validate` does.
    """
    return dict(validate(_SearchSpace, space, label).model_extra or {})


class _SearchSpace(Schema):
    model_config = ConfigDict(extra="allow")
    __pydantic_extra__: dict[str, Distribution]


# -- validation and messages ------------------------------------------------------------------------------
def validate(model: type[M], data: Any, label: str = "") -> M:
    """``model`` validated from ``data``; every problem in one ``ValueError`` (``"{label}: {problem}"``, or a list of
    the problems, one a line)."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        problems = explain(exc, model, data)
        text = problems[0] if len(problems) == 1 else f"{len(problems)} problems:\n  " + "\n  ".join(problems)
        raise ValueError(f"{label}: {text}" if label else text) from None


def explain(exc: ValidationError, model: type[BaseModel], data: Any) -> list[str]:
    """The problems of ``exc`` as messages (see :func:`validate`), each said once.

    An error at a key with an error deeper under it is left out: it is a member of a union that did not fit (e.g.
    ``seeds = [1.5]`` is not a count: the list's message is the one that helps)."""
    errors = exc.errors()
    steps = [_steps(model, e["loc"], data) for e in errors]
    keys = [tuple(s.key for s in st if not s.tag) for st in steps]
    out: list[str] = []
    for err, st, path in zip(errors, steps, keys):
        if not any(len(o) > len(path) and o[: len(path)] == path for o in keys):
            text = _message(err, st, model, getattr(model, "style", "toml"))
            out += [text] if text not in out else []
    return out


def did_you_mean(key: Any, valid: Sequence[str]) -> str:
    """``" (did you mean 'x'?)"`` for the closest of ``valid``, or nothing."""
    close = difflib.get_close_matches(str(key), list(valid), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def is_model(tp: Any) -> bool:
    """Whether a type is a model (a table of declared keys)."""
    return isinstance(tp, type) and issubclass(tp, BaseModel)


def unwrap(tp: Any) -> tuple[Any, str | None]:
    """A type without Annotated and Optional, and the description found on the way."""
    desc = None
    while True:
        if get_origin(tp) is Annotated:
            tp, *meta = get_args(tp)
            desc = desc or next((m.description for m in meta if isinstance(m, FieldInfo) and m.description), None)
        elif _is_union(tp) and len(members := [a for a in get_args(tp) if a is not type(None)]) == 1:
            tp = members[0]
        else:
            return tp, desc


_MISSING = object()
_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


class _Step(typing.NamedTuple):
    key: Any
    tp: Any  # the type at this key (Annotated and Optional stripped)
    allowed: str | None  # what a value here may be: the field's description, a table's ``allowed``
    value: Any  # the input at this key, or _MISSING
    tag: bool = False  # a union member's tag in the error's location, not a key


def _is_union(tp: Any) -> bool:
    return get_origin(tp) in (Union, types.UnionType)


def _is_table(tp: Any) -> bool:
    if _is_union(tp):
        return all(_is_table(unwrap(a)[0]) for a in get_args(tp))
    return is_model(tp) or (get_origin(tp) or tp) in (dict, Mapping)


def _tags(tp: Any, field: str | None = None) -> list[str]:
    """The values of the Literal fields (or of ``field``) of a model, or of a union's member models."""
    models = [unwrap(m)[0] for m in get_args(tp)] if _is_union(tp) else [tp]
    fields = [f for m in models if is_model(m) for k, f in m.model_fields.items() if field in (None, k)]
    return [str(a) for f in fields if get_origin(f.annotation) is Literal for a in get_args(f.annotation)]


def _member(tp: Any, tag: Any) -> Any:
    """The member of union ``tp`` that pydantic's location tag ``tag`` names (``Any`` if none is recognised)."""
    tag = str(tag)
    while tag.startswith("function-") and "[" in tag:  # a member with validators or constraints: its inner type
        tag = tag[tag.index("[") + 1 : -1].rsplit(", ", 1)[-1]
    for m in get_args(tp):
        base = unwrap(m)[0]
        if is_model(base) and (tag == base.__name__ or tag in _tags(base)):
            return m
        origin = get_origin(base) or base
        name = "union" if _is_union(base) else "literal" if origin is Literal else getattr(origin, "__name__", "")
        if name and tag.split("[")[0].lower() == name.lower():
            return m
    return Any


def _child(tp: Any, key: Any) -> tuple[Any, str | None]:
    """The type under ``key`` of a value of type ``tp``, and the field's description."""
    if is_model(tp):
        if key in tp.model_fields:
            return tp.model_fields[key].annotation, tp.model_fields[key].description
        try:
            extra = get_args(typing.get_type_hints(tp).get("__pydantic_extra__"))  # the type of the extra keys
        except Exception:
            extra = ()
        return (extra[1] if len(extra) == 2 else Any), None
    args = get_args(tp)
    if get_origin(tp) in (list, dict) and args:
        return args[-1], None
    return Any, None


def _get(value: Any, key: Any) -> Any:
    """The input under ``key`` (a dotted key also through nested tables), or _MISSING."""
    if isinstance(value, Mapping) and isinstance(key, str) and key not in value:
        for part in key.split("."):
            value = value.get(part, _MISSING) if isinstance(value, Mapping) else _MISSING
        return value
    try:
        return value[key]
    except (KeyError, IndexError, TypeError):
        return _MISSING


def _steps(model: Any, loc: Sequence[Any], data: Any) -> list[_Step]:
    """The location of an error walked through the types: every key with its type, description and input."""
    steps: list[_Step] = []
    tp, value = model, data
    for key in loc:
        tp = unwrap(tp)[0]
        if _is_union(tp):
            tp = _member(tp, key)
            steps.append(_Step(key, unwrap(tp)[0], None, value, True))
            continue
        tp, desc = _child(tp, key)
        base, inner = unwrap(tp)
        value = _get(value, key)
        allowed = desc or inner or (getattr(base, "allowed", None) if is_model(base) else None)
        steps.append(_Step(key, base, allowed, value))
    return steps


def _bare(key: Any) -> str:
    return str(key) if _BARE.match(str(key)) else json.dumps(str(key))


def _key(key: Any) -> str:
    return str(key) if _BARE.match(str(key)) else repr(key)


def _label(step: _Step) -> str:
    owner = step.tp if is_model(step.tp) and issubclass(step.tp, Schema) else Schema
    return owner.item_label(step.key, step.value if step.value is not _MISSING else None)


def _path(steps: Sequence[_Step]) -> str:
    """A key's path as in TOML: ``[env.arm]`` (a table), ``[nominal.relative_error] m2``, ``[[policies]] #1 (rfac)
    random kp`` (a table in a list of tables, and keys under it)."""
    out: str | None = None
    header: list[Any] = []
    for s in steps:
        if isinstance(s.key, int):
            head = out if out is not None else ("[[{}]]" if _is_table(s.tp) else "{}").format(".".join(header))
            out = f"{head} {_label(s)}".strip()
        elif out is not None:
            out += " " + _key(s.key)
        else:
            header.append(s.key)
    if out is not None or not header:
        return out or ""
    if _is_table(steps[-1].tp) and all(_BARE.match(str(k)) for k in header):
        return f"[{'.'.join(header)}]"
    *parents, last = header
    return f"[{'.'.join(map(_bare, parents))}] {_key(last)}" if parents else _key(last)


def describe(tp: Any) -> str | None:
    """What a TOML value of type ``tp`` is (``"an integer or a list [integer, string]"``); None: not written in TOML
    (None, callables, classes)."""
    tp = unwrap(tp)[0]
    if _is_union(tp):
        parts = {p: None for p in (describe(a) for a in get_args(tp) if a is not type(None)) if p}
        return "a number" if set(parts) == {"an integer", "a number"} else " or ".join(parts) or None
    if get_origin(tp) is Literal:
        return "one of " + ", ".join(str(a) for a in get_args(tp))
    if get_origin(tp) is tuple:
        return f"a list [{', '.join((describe(a) or '?').split(' ', 1)[-1] for a in get_args(tp))}]"
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string", list: "a list"}
    return "a table" if _is_table(tp) else names.get(get_origin(tp) or tp)


def _message(err: Any, steps: list[_Step], root: Any, style: str) -> str:
    kind, ctx = err["type"], err.get("ctx") or {}
    keys = [s for s in steps if not s.tag]
    leaf = keys[-1] if keys else _Step(None, root, None, _MISSING)
    if kind == "extra_forbidden":
        owner = unwrap(steps[-2].tp if len(steps) > 1 else root)[0]
        word, valid = getattr(owner, "what", "key"), list(owner.model_fields) if is_model(owner) else []
        hint = did_you_mean(leaf.key, valid)
        return f"unknown {word} {leaf.key!r} in {_path(keys[:-1]) or 'the top level'}{hint}; valid {word}s: {', '.join(valid)}"
    if kind == "missing":
        return f"{_path(keys[:-1])} needs {leaf.key}{f' ({leaf.allowed})' if leaf.allowed else ''}".strip()
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        disc = str(ctx.get("discriminator", "kind")).strip("'")
        tags, tag = _tags(leaf.tp, disc), ctx.get("tag")
        if kind == "union_tag_not_found":
            return f"{_path(keys)} needs {disc} (one of {', '.join(tags)})"
        return f"unknown {disc} {tag!r} in {_path(keys)}{did_you_mean(tag, tags)}; valid {disc}s: {', '.join(tags)}"
    if kind in ("value_error", "assertion_error"):
        return f"{_path(keys)}: {ctx.get('error', err['msg'])}" if keys else str(ctx.get("error", err["msg"]))
    # a type or a constraint, said of the deepest key (not of a list position: a list is one value)
    at = max((i for i, s in enumerate(keys) if not isinstance(s.key, int)), default=len(keys) - 1)
    target = keys[: at + 1]
    step = target[-1] if target else leaf
    value = err["input"] if at == len(keys) - 1 else step.value
    allowed = step.allowed or describe(step.tp) or str(err["msg"]).lower()
    if style == "dotted":
        path = ".".join(str(s.key) for s in target)
        return f"{path}: expected {allowed}" if value is _MISSING else f"{path} = {value!r}: expected {allowed}"
    return f"{_path(target) or 'the top level'} must be {allowed}{'' if value is _MISSING else f', got {value!r}'}"
