"""One line per problem: pydantic's validation errors turned into piezoctl's messages.

Every message has the form::

    <file>:<line>: <dotted.path> = <value> <problem>; allowed: <what>

(``<path>: <problem>; allowed: <what>`` when there is no value, e.g. a
missing or unknown key).  The file and line come from the
:class:`~piezoctl.config.yamlio.Lines` map of the data that was validated;
what is allowed comes from the field's declaration (see
:mod:`piezoctl.config.fields`) or, for keys, from the input class of the
mapping (:mod:`piezoctl.config.inputs`).
"""

from __future__ import annotations

from typing import Any

from piezoctl.config.fields import kind, suggest
from piezoctl.config.yamlio import Found, Lines, dotted, show

__all__ = ["Problems", "dotted", "problems_of", "suggest"]

_REFERRED = "a mapping, or a path (relative to the config file) of a YAML file holding one"
_MISSING_TYPES = {"missing", "missing_argument", "missing_keyword_only_argument"}
_EXTRA_TYPES = {"extra_forbidden", "unexpected_keyword_argument"}
_MAPPING_TYPES = {"dataclass_type", "dataclass_args_type", "dataclass_exact_type", "model_type", "dict_type"}


def _class_at(root: Any, path: tuple) -> Any:
    """The input class of the mapping at ``path`` (None where it is not a declared section)."""
    cls = root
    for part in path:
        cls = getattr(cls, "__children__", {}).get(part)
        if cls is None:
            return None
    return cls


def _keys_of(cls: Any) -> str:
    return "a mapping with keys " + ", ".join(cls.__keys__)


def _mapping_allowed(cls: Any) -> str:
    return _REFERRED if getattr(cls, "__fileref__", False) else _keys_of(cls)


def _get(data: Any, path: tuple) -> tuple[bool, Any]:
    for part in path:
        try:
            data = data[part]
        except (KeyError, IndexError, TypeError):
            return False, None
    return True, data


def one_error(error: dict, lines: Lines, root: Any, data: Any, prefix: tuple = ()) -> Found:
    """The :class:`Found` problem of one pydantic error (an item of ``ValidationError.errors()``).

    ``root`` is the input class and ``data`` the data validated; ``prefix`` the
    path of that data in the config (for lines and messages).
    """
    of_key = "[key]" in error["loc"]  # the key of a free-form mapping is refused, not its value
    loc = tuple(p for p in error["loc"] if p != "[key]")
    full = prefix + loc
    path = dotted(full)
    kind_ = error["type"]
    ctx = error.get("ctx") or {}
    if kind_ in _EXTRA_TYPES:
        parent = _class_at(root, loc[:-1])
        source, line = lines.of_key(full)
        keys = list(parent.__keys__) if parent is not None else []
        label = parent.__unknown__ if parent is not None else "unknown key"
        return Found(source, line, full, f"{path}: {label}{suggest(loc[-1], keys)}; allowed: {', '.join(keys)}")
    if kind_ in _MISSING_TYPES:
        parent = _class_at(root, loc[:-1])
        source, line = lines.of_key(full[:-1]) if full[:-1] else lines.of_value(())
        allowed = _keys_of(parent) if parent is not None else "the key"
        if parent is not None and parent.__required__:
            allowed += " (required: " + ", ".join(parent.__required__) + ")"
        return Found(source, line, full, f"{path}: missing required key; allowed: {allowed}")
    given, value = (False, None) if of_key else _get(data, loc)
    if "value" in ctx and not of_key:
        given, value = True, ctx["value"]
    source, line = lines.of_value(full)
    head = f"{path} = {show(value)} " if given else f"{path}: "
    if kind_ == "piezoctl":
        name = next((p for p in reversed(full) if isinstance(p, str)), path)
        allowed = str(ctx["allowed"]).replace("{name}", name)
        return Found(source, line, full, f"{head}{ctx['problem']}; allowed: {allowed}")
    if kind_ in _MAPPING_TYPES:
        cls = _class_at(root, loc)
        allowed = _mapping_allowed(cls) if cls is not None else "a mapping"
        return Found(source, line, full, f"{head}expected a mapping, got {kind(value)}; allowed: {allowed}")
    message = " ".join(str(error.get("msg", kind_)).split())
    return Found(source, line, full, f"{head}{message}; allowed: see `piezoctl schema`")


def problems_of(exc: Any, lines: Lines, root: Any, data: Any, prefix: tuple = ()) -> list[Found]:
    """The problems of a pydantic ``ValidationError`` raised validating ``data`` (at ``prefix``)."""
    return [one_error(error, lines, root, data, prefix) for error in exc.errors(include_url=False)]


class Problems:
    """Problem lines collected over one config and the files it refers to.

    :attr:`lines` lists them file by file (in the order the files were first
    met) and by line within a file, whatever order they were found in.
    """

    def __init__(self, first_source: str) -> None:
        self._found: list[Found] = []
        self._files: dict[str, int] = {first_source: 0}

    def add(self, found: Found) -> None:
        self._files.setdefault(found.source, len(self._files))
        self._found.append(found)

    def extend(self, found: list[Found]) -> None:
        for item in found:
            self.add(item)

    def report(self, source: str, line: int, path: tuple, text: str) -> None:
        """Record one problem line found at ``source:line``."""
        self.add(Found(source, line, path, text))

    @property
    def lines(self) -> list[str]:
        """The problem lines, sorted by file and line, each with its file and line in front."""
        order = sorted(range(len(self._found)),
                       key=lambda i: (self._files[self._found[i].source], self._found[i].line, i))
        return [f"{self._found[i].source}:{self._found[i].line}: {self._found[i].text}" for i in order]

    @property
    def failed(self) -> set[tuple]:
        """Paths that had a problem."""
        return {f.path for f in self._found}

    def __bool__(self) -> bool:
        return bool(self._found)
