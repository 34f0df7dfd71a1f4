"""The vocabulary config fields are declared in: numbers with bounds, integers, choices, pairs.

Each helper returns a :class:`Rule`, ``Annotated`` metadata that carries, in one place, what a
YAML value must be: pydantic validates with it, the JSON Schema of
``piezoctl schema`` is generated from it, and a refused value is reported
with what it allows.  A field is then declared once, in
:mod:`piezoctl.config.schema`::

    dt_s: Annotated[float, number(ge=1e-6, le=0.01)] = 1.0e-4

Every refusal is a :class:`pydantic_core.PydanticCustomError` whose context
holds ``problem`` (``'must be > 0'``) and ``allowed`` (``'0 < {name}'``, where
``{name}`` is the key); :mod:`piezoctl.config.reader` turns it into the
one-line message.  YAML values are taken as written: ``'5e3'`` (quoted) is a
string, not a number; ``true`` is not 1; ``12.0`` is an integer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Field, GetCoreSchemaHandler, GetJsonSchemaHandler, WithJsonSchema
from pydantic_core import PydanticCustomError, core_schema


def _fmt(x: float) -> str:
    return f"{x:g}"


def refuse(problem: str, allowed: str, **value: Any) -> PydanticCustomError:
    """The error a field validator raises: ``problem`` and ``allowed`` go into the message.

    ``value=x`` shows ``x`` (the value as read, e.g. ``-3.0`` for ``-3``) instead of the input.
    """
    return PydanticCustomError("piezoctl", "{problem}; allowed: {allowed}",
                               {"problem": problem, "allowed": allowed, **value})


def kind(value: Any) -> str:
    """Name the YAML kind of a value, for 'got ...' messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, (list, tuple)):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return f"a {type(value).__name__}"


def _looks_numeric(text: str) -> bool:
    try:
        float(text.replace("_", ""))
    except ValueError:
        return False
    return True


@dataclass(frozen=True)
class Bounds:
    """Bounds on a number or integer, declared on the field; None: unbounded on that side.

    Validates (after the value is a finite number), describes itself for
    messages (:meth:`allowed`) and adds ``minimum``/``exclusiveMaximum``...
    to the JSON Schema.
    """

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    integer: bool = False

    def _fmt(self, x: float) -> str:
        return str(int(x)) if self.integer and float(x).is_integer() else _fmt(x)

    def allowed(self) -> str:
        """``'0 < {name} <= 0.01'``; ``{name}`` is filled in with the key."""
        text = "{name}"
        lo = ("<", self.gt) if self.gt is not None else ("<=", self.ge)
        hi = ("<", self.lt) if self.lt is not None else ("<=", self.le)
        if lo[1] is None and hi[1] is None:
            text = "{name} any finite number"
        if lo[1] is not None:
            text = f"{self._fmt(lo[1])} {lo[0]} {text}"
        if hi[1] is not None:
            text = f"{text} {hi[0]} {self._fmt(hi[1])}"
        return ("an integer, " if self.integer else "") + text

    def problem(self, x: float) -> str | None:
        """``'must be > 0'`` if ``x`` breaks a bound, else None."""
        for bound, bad, sign in ((self.gt, x <= (self.gt or 0), ">"), (self.ge, x < (self.ge or 0), ">="),
                                 (self.lt, x >= (self.lt or 0), "<"), (self.le, x > (self.le or 0), "<=")):
            if bound is not None and bad:
                return f"must be {sign} {self._fmt(bound)}"
        return None

    def check(self, x: Any) -> Any:
        if x is None:
            return x
        problem = self.problem(x)
        if problem:
            raise refuse(problem, self.allowed(), value=x)
        return x

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        return core_schema.no_info_after_validator_function(self.check, handler(source))

    def __get_pydantic_json_schema__(self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler) -> dict:
        js = handler(schema)
        for key, value in (("exclusiveMinimum", self.gt), ("minimum", self.ge),
                           ("exclusiveMaximum", self.lt), ("maximum", self.le)):
            if value is not None:
                js[key] = value
        return js


@dataclass(frozen=True)
class Rule:
    """``Annotated`` metadata that validates a field as ``annotated`` (the rule built by a helper below).

    Declared as ``dt_s: Annotated[float, number(ge=1e-6, le=0.01)] = 1.0e-4``, so that the
    field's static type stays ``float`` for mypy and readers, and pydantic sees the rule.
    """

    annotated: Any

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        return handler.generate_schema(self.annotated)


def _tuple_of(*items: Any) -> Any:
    """``tuple[items...]`` built at run time (item types are rules, not static types)."""
    return tuple.__class_getitem__(items)


def _finite(value: Any, allowed: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        hint = " (write it without quotes)" if isinstance(value, str) and _looks_numeric(value) else ""
        raise refuse(f"expected a number, got {kind(value)}{hint}", allowed)
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise refuse("must be finite", allowed)
    return x


def _as_float(bounds: Bounds):
    def convert(value: Any) -> float:
        return _finite(value, bounds.allowed())
    return convert


def _as_int(bounds: Bounds):
    def convert(value: Any) -> int:
        x = _finite(value, bounds.allowed())
        if isinstance(value, int):
            return value  # exact, even beyond 2**53
        if not x.is_integer():
            raise refuse("must be an integer", bounds.allowed(), value=x)
        return int(x)
    return convert


def _nullable(convert):
    def check(value: Any) -> Any:
        return None if value is None else convert(value)
    return check


def number(*, gt: float | None = None, ge: float | None = None, lt: float | None = None,
           le: float | None = None, null: bool = False) -> Rule:
    """A finite float within the bounds (``null``: or YAML null)."""
    bounds = Bounds(gt, ge, lt, le)
    convert = _nullable(_as_float(bounds)) if null else _as_float(bounds)
    base: Any = float | None if null else float
    return Rule(Annotated[base, BeforeValidator(convert), bounds])


def integer(*, ge: float | None = None, le: float | None = None, null: bool = False) -> Rule:
    """An integer within the bounds; an integral float (``12.0``, ``1e3``) is accepted."""
    bounds = Bounds(ge=ge, le=le, integer=True)
    convert = _nullable(_as_int(bounds)) if null else _as_int(bounds)
    base: Any = int | None if null else int
    return Rule(Annotated[base, BeforeValidator(convert), bounds])


def _bits_check(value: Any) -> int:
    allowed = "{name} = 0 (off) or 8 <= {name} <= 24"
    x = _as_int(Bounds(integer=True))(value)
    if x != 0 and not 8 <= x <= 24:
        raise refuse("must be 0 (off) or 8..24", allowed)
    return x


#: A converter resolution in bits; 0 disables quantization.
Bits = Annotated[int, BeforeValidator(_bits_check),
                 Field(json_schema_extra={"anyOf": [{"const": 0}, {"minimum": 8, "maximum": 24}]})]


def _bool_check(value: Any) -> bool:
    if not isinstance(value, bool):
        raise refuse(f"expected a boolean, got {kind(value)}", "true or false")
    return value


#: A YAML boolean, ``true`` or ``false`` (not 1, not ``'yes'``).
Boolean = Annotated[bool, BeforeValidator(_bool_check)]


def _string_check(value: Any) -> str:
    if not isinstance(value, str):
        raise refuse(f"expected a string, got {kind(value)}", "a string")
    return value


#: A string (a number is not turned into one).
String = Annotated[str, BeforeValidator(_string_check)]


def _feedforward_check(value: Any) -> str:
    if value is False:  # YAML 1.1 reads a bare `off` as false: it means the choice
        return "off"
    if not isinstance(value, str) or not value:
        raise refuse(f"expected calibrated, off or a file path, got {kind(value)}",
                     "calibrated, off, or the path (relative to the config) of a hysteresis.h5")
    return value


#: ``calibration.feedforward``: ``calibrated``, ``off`` (YAML 1.1's bare ``off`` is false), or a file.
Feedforward = Annotated[str, BeforeValidator(_feedforward_check),
                        WithJsonSchema({"anyOf": [{"type": "string", "minLength": 1}, {"const": False}],
                                        "examples": ["calibrated", "off", "hysteresis.h5"]})]


def suggest(word: Any, choices: Any) -> str:
    """``'; did you mean kp?'`` for a close match of ``word``, else ``''``."""
    import difflib

    if not isinstance(word, str):
        return ""
    close = difflib.get_close_matches(word, [str(c) for c in choices], n=1)
    return f"; did you mean {close[0]}?" if close else ""


def choice(*choices: str) -> Rule:
    """One of ``choices`` (a ``Literal``, an ``enum`` in the JSON Schema)."""
    def check(value: Any) -> str:
        if not isinstance(value, str) or value not in choices:
            raise refuse("is not a known choice" + suggest(value, choices), ", ".join(choices))
        return value
    return Rule(Annotated[Literal[choices], BeforeValidator(check)])


def pair(*, gt: float | None = None, ge: float | None = None, le: float | None = None) -> Rule:
    """A ``[lo, hi]`` list of two finite numbers with lo < hi, each within the bounds."""
    allowed = "a list [lo, hi] of two numbers with lo < hi"
    element = number(gt=gt, ge=ge, le=le).annotated

    def shape(value: Any) -> Any:
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise refuse("expected a list of two numbers", allowed)
        return value

    def order(value: tuple[float, float]) -> tuple[float, float]:
        if not value[0] < value[1]:
            raise refuse("must have lo < hi", allowed, value=list(value))
        return value

    from pydantic import AfterValidator

    return Rule(Annotated[_tuple_of(element, element), BeforeValidator(shape), AfterValidator(order)])


@dataclass(frozen=True)
class ScalarOrList:
    """JSON Schema of a field that takes one item or a non-empty list of them."""

    def __get_pydantic_json_schema__(self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler) -> dict:
        array = handler(schema)
        item = array.get("items", {})
        return {"anyOf": [item, {**array, "minItems": 1}]}


def numbers(*, gt: float | None = None, ge: float | None = None, le: float | None = None) -> Rule:
    """A number or a non-empty list of numbers, each within the bounds; read as a tuple."""
    bounds = Bounds(gt, ge, None, le)

    def listed(value: Any) -> Any:
        if isinstance(value, (list, tuple)):
            if not value:
                raise refuse("must not be empty", "a number or a list of numbers, each " + bounds.allowed())
            return value
        return [value]

    element = number(gt=gt, ge=ge, le=le).annotated
    return Rule(Annotated[_tuple_of(element, ...), BeforeValidator(listed), ScalarOrList()])


def choices(*allowed: str) -> Rule:
    """One of ``allowed`` or a list of them (duplicates dropped), read as a tuple."""
    def listed(value: Any) -> Any:
        return value if isinstance(value, (list, tuple)) else [value]

    def unique(value: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(dict.fromkeys(value))

    from pydantic import AfterValidator

    element = choice(*allowed).annotated
    return Rule(Annotated[_tuple_of(element, ...), BeforeValidator(listed), AfterValidator(unique), ScalarOrList()])


def pattern(regex: str, problem: str, allowed: str) -> Rule:
    """A string matching ``regex`` (whole), refused with ``problem``; a pattern in the JSON Schema."""
    import re

    compiled = re.compile(regex)

    def check(value: Any) -> str:
        if not isinstance(value, str) or not compiled.fullmatch(value):
            raise refuse(problem, allowed)
        return value
    return Rule(Annotated[str, BeforeValidator(check), Field(pattern=f"^(?:{regex})$")])


def sweep_values() -> Rule:
    """A non-empty list of values (a sweep axis); what each must be is checked when the sweep is planned."""
    def check(value: Any) -> Any:
        if not isinstance(value, (list, tuple)) or not value:
            raise refuse("expected a non-empty list of values", "a list such as [3000, 6000, 12000]")
        return value
    return Rule(Annotated[tuple[Any, ...], BeforeValidator(check), Field(min_length=1)])


@dataclass(frozen=True)
class Uses:
    """On a :class:`~piezoctl.config.schema.GainSet` field: the controllers whose gain set has this key.

    ``required``: those of them that must give it.
    """

    controllers: tuple[str, ...]
    required: tuple[str, ...] = ()


@dataclass(frozen=True)
class FileRef:
    """On a section field: the section may be a path to a YAML file holding it (relative to the config)."""

    what: str

    def __get_pydantic_json_schema__(self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler) -> dict:
        path = {"type": "string", "description": f"path of a YAML file holding the {self.what}, "
                "relative to the config's folder"}
        return {"anyOf": [handler(schema), path]}


@dataclass(frozen=True)
class Required:
    """On a field: a section that is given must give this key (its default serves only when the section is omitted)."""
