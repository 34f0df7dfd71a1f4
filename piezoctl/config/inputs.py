"""What a config *file* may hold, derived from the declarations in :mod:`piezoctl.config.schema`.

A file differs from the objects in three ways, each declared on a field:
provenance fields (``source``, ``text``) are not written; a
:class:`~piezoctl.config.fields.Required` key must be given when its section
is (``model: {a1: 1}`` lacks ``a2`` and ``b``); and a gain set holds only the
keys its controller :class:`~piezoctl.config.fields.Uses`.  :func:`input_type`
derives, for each schema class, the dataclass pydantic validates a file's
mapping against, which converts itself to the schema class as it validates.
:func:`adapter` is the validator of a whole config, :func:`json_schema` its
JSON Schema.  Both are built on first use (about 60 ms), not at import.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Annotated, Any

from pydantic import AfterValidator, Field, WrapValidator

from piezoctl.config import schema
from piezoctl.config.fields import FileRef, Required, Uses, refuse

#: Labels of a key a mapping does not declare, when "unknown key" would say less.
_UNKNOWN = {"Gains": "unknown controller"}


def _meta(hint: Any) -> tuple[Any, list[Any]]:
    """The type inside ``Annotated`` (flattened) and its metadata."""
    if typing.get_origin(hint) is Annotated:
        inner, *meta = typing.get_args(hint)
        base, more = _meta(inner)
        return base, more + list(meta)
    return hint, []


@functools.cache
def yaml_name(cls: type, name: str) -> str:
    """The key a field is written under (its alias: ``lambda`` for ``lam``)."""
    for m in _meta(hints(cls)[name])[1]:
        alias = getattr(m, "alias", None)
        if isinstance(alias, str):
            return alias
    return name


@functools.cache
def hints(cls: type) -> dict[str, Any]:
    """Resolved field annotations of a schema class, with their ``Annotated`` metadata."""
    return typing.get_type_hints(cls, include_extras=True)


@functools.cache
def file_fields(cls: type) -> tuple[dataclasses.Field, ...]:
    """The fields of ``cls`` a file may give, in order (provenance left out)."""
    return tuple(f for f in dataclasses.fields(cls)
                 if not f.metadata.get("provenance") and not (cls is schema.GainSet and f.name == "controller"))


@functools.cache
def file_keys(cls: type) -> tuple[tuple[str, str], ...]:
    """``(attribute, YAML key)`` of each of :func:`file_fields`, in order."""
    return tuple((f.name, yaml_name(cls, f.name)) for f in file_fields(cls))


@functools.cache
def gain_keys(controller: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The YAML keys a gain set of ``controller`` may have, and those it must have."""
    allowed, required = [], []
    for f in file_fields(schema.GainSet):
        uses = next(m for m in _meta(hints(schema.GainSet)[f.name])[1] if isinstance(m, Uses))
        if controller in uses.controllers:
            allowed.append(yaml_name(schema.GainSet, f.name))
        if controller in uses.required:
            required.append(yaml_name(schema.GainSet, f.name))
    return tuple(allowed), tuple(required)


def _default(f: dataclasses.Field) -> dict[str, Any]:
    if f.default is not dataclasses.MISSING:
        return {"default": f.default}
    if f.default_factory is not dataclasses.MISSING:
        return {"default_factory": f.default_factory}
    return {}


def _label(cls: Any, keys: dict[str, str], required: tuple[str, ...], children: dict[str, Any],
           unknown: str) -> None:
    """What a reader of errors needs to know of an input class."""
    cls.__keys__ = keys  # YAML name -> field name
    cls.__required__ = required
    cls.__children__ = children  # YAML name -> input class of a nested mapping
    cls.__unknown__ = unknown


def _field(spec: dict[str, Any]) -> Any:
    if "default" in spec:
        return dataclasses.field(default=spec["default"])
    if "default_factory" in spec:
        return dataclasses.field(default_factory=spec["default_factory"])
    return dataclasses.field()


def _annotated(*args: Any) -> Any:
    """``Annotated[args...]`` built at run time."""
    return Annotated.__class_getitem__(args)  # type: ignore[attr-defined]


def _make(name: str, target: Any, spec: list[tuple[str, Any, dict]], keys: dict[str, str],
          required: tuple[str, ...], children: dict[str, Any], doc: str | None) -> Any:
    """A frozen input dataclass named ``name`` that converts itself to ``target`` once valid."""
    cls = dataclasses.make_dataclass(
        name, [(n, t, _field(d)) for n, t, d in spec], frozen=True, kw_only=True,
        namespace={"__pydantic_config__": schema.STRICT, "__doc__": doc})
    _label(cls, keys, required, children, _UNKNOWN.get(name, "unknown key"))

    def convert(value: Any) -> Any:
        if not isinstance(value, cls):
            return value  # a default: already the schema object
        return target(**{f: getattr(value, f) for f in keys.values()})

    return Annotated[cls, AfterValidator(convert)]


def _field_type(hint: Any) -> tuple[Any, Any]:
    """The input type of one field and the input class a reader descends into (or None)."""
    base, meta = _meta(hint)
    if isinstance(base, type) and dataclasses.is_dataclass(base):
        sub = input_type(base)
        if any(isinstance(m, FileRef) for m in meta):
            typing.get_args(sub)[0].__fileref__ = True
        return (_annotated(sub, *meta) if meta else sub), typing.get_args(sub)[0]
    if typing.get_origin(base) is dict and any(isinstance(m, FileRef) for m in meta):
        sub = gains_type()
        return sub, typing.get_args(sub)[0]
    return hint, None


@functools.cache
def input_type(cls: type) -> Any:
    """The input dataclass of a schema class: its file keys, required keys and nested inputs."""
    spec, keys, children, required = [], {}, {}, []
    for f in file_fields(cls):
        hint = hints(cls)[f.name]
        typ, child = _field_type(hint)
        key = yaml_name(cls, f.name)
        keys[key] = f.name
        if child is not None:
            children[key] = child
        must = any(isinstance(m, Required) for m in _meta(hint)[1])
        if must:
            required.append(key)
        spec.append((f.name, typ, {} if must else _default(f)))
    return _make(f"{cls.__name__}File", cls, spec, keys, tuple(required), children, cls.__doc__)


@functools.cache
def gain_set_type(controller: str) -> Any:
    """The input dataclass of one controller's gain set: the keys it uses, required as declared."""
    allowed, required = gain_keys(controller)
    by_key = {yaml_name(schema.GainSet, f.name): f for f in file_fields(schema.GainSet)}
    spec, keys = [], {}
    for key in allowed:
        f = by_key[key]
        keys[key] = f.name
        spec.append((f.name, hints(schema.GainSet)[f.name], {} if key in required else _default(f)))
    name = f"{controller.capitalize()}Gains"
    made = _make(name, functools.partial(schema.GainSet, controller), spec, keys, required, {},
                f"Gain set of the {controller} controller (Table 1).\n\n"
                + (schema.GainSet.__doc__ or "").split("\n\n", 1)[-1])
    typing.get_args(made)[0].__fileref__ = True
    return Annotated[made, FileRef("gain set")]


@functools.cache
def gains_type() -> Any:
    """The input of ``gains:``: a mapping of controller names to their gain sets, in file order."""
    spec = [(c, gain_set_type(c) | None, {"default": None}) for c in schema.CONTROLLERS]
    children = {c: typing.get_args(gain_set_type(c))[0] for c in schema.CONTROLLERS}
    cls = dataclasses.make_dataclass("Gains", [(n, t, _field(d)) for n, t, d in spec],
                                     frozen=True, kw_only=True,
                                     namespace={"__pydantic_config__": schema.STRICT,
                                                "__doc__": "Gain sets keyed by controller (Table 1)."})
    _label(cls, {c: c for c in schema.CONTROLLERS}, (), children, "unknown controller")

    def in_file_order(value: Any, handler: Any) -> Any:
        if isinstance(value, dict) and not value:
            raise refuse("must list at least one gain set", ", ".join(schema.CONTROLLERS))
        got = handler(value)
        if not isinstance(got, cls):
            return got  # the default (Table 1)
        return {name: getattr(got, name) for name in value}

    return Annotated[cls, WrapValidator(in_file_order), Field(min_length=1)]


@functools.cache
def adapter() -> Any:
    """The pydantic validator of a whole config file's data, giving a :class:`~piezoctl.config.schema.Config`."""
    from pydantic import TypeAdapter

    return TypeAdapter(input_type(schema.Config))


@functools.cache
def model_file_adapter() -> Any:
    """Validator of the extra keys a model file may carry (:class:`~piezoctl.config.schema.ModelFileInfo`)."""
    from pydantic import TypeAdapter

    return TypeAdapter(input_type(schema.ModelFileInfo))


def config_class() -> Any:
    """The input class of a whole config, where a reader of errors starts."""
    return typing.get_args(input_type(schema.Config))[0]


def model_file_class() -> Any:
    """The input class of a model file's extra keys."""
    return typing.get_args(input_type(schema.ModelFileInfo))[0]


def model_file_keys() -> tuple[str, ...]:
    """Keys a model file may hold besides a1, a2, b."""
    return tuple(model_file_class().__keys__)


def json_schema() -> dict:
    """The JSON Schema (draft 2020-12) of a config file, generated from the declarations.

    Every section refuses unknown keys (``additionalProperties: false``), so a
    YAML language server fed it reports a misspelt key, completes keys and
    shows each field's bounds.
    """
    schema_ = adapter().json_schema(mode="validation")
    for definition in [schema_, *schema_.get("$defs", {}).values()]:
        _describe(definition)
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema_,
            "title": "piezoctl config",
            "description": "An experiment config of piezoctl (see configs/paper.yaml); every key is optional."}


def _attributes(doc: str) -> dict[str, str]:
    """``name -> description`` from a numpydoc ``Attributes`` section (``a, b : float`` names both)."""
    import re

    out: dict[str, str] = {}
    body = doc.split("Attributes\n----------\n", 1)[-1] if "Attributes\n" in doc else ""
    for block in re.split(r"\n(?=\S)", body):
        head, _, text = block.partition("\n")
        names = head.split(" : ")[0]
        text = " ".join(text.split())
        for name in names.split(","):
            if name.strip():
                out[name.strip()] = (head.split(" : ")[1] + ": " if " : " in head else "") + text
    return out


def _describe(definition: dict) -> None:
    """Give each property its line of the class docstring; keep the class's first paragraph."""
    doc = definition.get("description", "")
    if not doc:
        return
    attrs = _attributes(doc)
    definition["description"] = doc.split("\n\n", 1)[0]
    for key, prop in definition.get("properties", {}).items():
        name = "lam" if key == "lambda" else key
        if name in attrs and "description" not in prop:
            prop["description"] = attrs[name]


@functools.cache
def field_adapter(cls: type, name: str) -> Any:
    """A validator of one field of a schema class, by its declared rule."""
    from pydantic import TypeAdapter

    return TypeAdapter(hints(cls)[name])
