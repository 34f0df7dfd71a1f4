"""YAML reading with line numbers, and with limits a hostile file cannot get past.

The loader validates plain data built from a *node tree* (:func:`yaml.compose`),
so that every problem can name the line it comes from: :func:`to_data` returns
the data and a :class:`Lines` map from each path to its file and line.  This
module owns everything YAML-specific: the number resolver, the limits,
turning nodes into Python values and showing values in messages.

PyYAML follows YAML 1.1, where a float needs a dot and a signed exponent:
``1.0e-4`` is a float but ``1e-4``, ``5e3`` and ``5.19e5`` are strings.
:class:`NumberLoader` adds an implicit resolver so that these forms, as people
write them, are floats too.

Limits (each refused with one line, before any work grows with it): a
document over :data:`MAX_BYTES`, nesting deeper than :data:`MAX_DEPTH`, and a
tree that expands (aliases counted as often as they are used) to more than
:data:`MAX_NODES` nodes; the expansion is counted on the node graph, so an
alias bomb is refused in milliseconds and never built.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from piezoctl.errors import ConfigError

#: Largest config or referred file read, bytes (the paper's config is 4 kB).
MAX_BYTES = 1 << 20
#: Deepest nesting of mappings and lists (a config needs 4).
MAX_DEPTH = 32
#: Most nodes a document may expand to, aliases counted at every use (the paper's: ~200).
MAX_NODES = 100_000

#: Floats in exponent notation that YAML 1.1 leaves as strings:
#: ``5e3``, ``1e-4``, ``+1E+3``, ``5.19e5``, ``1.e3``, ``.5e-2``.
_EXPONENT_FLOAT = re.compile(
    r"""^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"""
)
_MAP_TAG = "tag:yaml.org,2002:map"
_SEQ_TAG = "tag:yaml.org,2002:seq"


class NumberLoader(yaml.SafeLoader):
    """Safe YAML loader that also reads ``5e3``-style numbers as floats."""


NumberLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", _EXPONENT_FLOAT, list("-+0123456789.")
)


class _TooDeep(Exception):
    def __init__(self, line: int) -> None:
        self.line = line


class _DepthLoader(NumberLoader):
    """A NumberLoader that refuses nesting deeper than :data:`MAX_DEPTH` while composing."""

    _depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH + 1:
                raise _TooDeep(self.peek_event().start_mark.line + 1)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def read_text(path: str | os.PathLike) -> str:
    """Read a config file as UTF-8 text, refusing one over :data:`MAX_BYTES` unread.

    Raises
    ------
    ConfigError
        If the file cannot be read, is too large or is not UTF-8.
    """
    try:
        size = Path(path).stat().st_size
        if size > MAX_BYTES:
            raise ConfigError(f"{path}: file is {size} bytes; allowed: a config of at most {MAX_BYTES} bytes")
        with open(path, encoding="utf-8") as f:
            return f.read(MAX_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read file: {type(exc).__name__}") from None


def compose(text: str, source: str) -> yaml.Node | None:
    """Compose YAML text into a node tree, within the limits.

    Returns
    -------
    yaml.Node or None
        Root node, or None for an empty document (only comments/blank).

    Raises
    ------
    ConfigError
        One line ``<source>:<line>: ...`` on bad syntax or a broken limit.
    """
    if len(text) > MAX_BYTES:
        raise ConfigError(f"{source}:1: document is {len(text)} characters; allowed: at most {MAX_BYTES}")
    try:
        root = yaml.compose(text, Loader=_DepthLoader)
    except _TooDeep as exc:
        raise ConfigError(f"{source}:{exc.line}: nesting deeper than {MAX_DEPTH} levels; "
                          f"allowed: at most {MAX_DEPTH} nested mappings or lists") from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark is not None else 1
        what = " ".join(p for p in (exc.context, exc.problem) if p)
        if exc.context_mark is not None and exc.context_mark.line + 1 != line:
            what += f" (started on line {exc.context_mark.line + 1})"
        what = " ".join(what.split())
        raise ConfigError(f"{source}:{line}: YAML syntax error: {what}; allowed: valid YAML") from None
    except yaml.YAMLError as exc:
        what = " ".join(str(exc).split())
        raise ConfigError(f"{source}:1: YAML error: {what}; allowed: valid YAML") from None
    if root is not None:
        size = expanded_size(root)
        if size > MAX_NODES:
            raise ConfigError(f"{source}:{line_of(root)}: document expands to more than {MAX_NODES} "
                              "nodes (aliases counted at each use); allowed: a config of at most "
                              f"{MAX_NODES} values")
    return root


def expanded_size(root: yaml.Node) -> int:
    """Nodes the tree under ``root`` expands to, each alias counted at each use; stops past :data:`MAX_NODES`.

    Counted on the graph with one memo per node, so that the time taken grows
    with the text, not with the expansion.
    """
    memo: dict[int, int] = {}

    def size(node: yaml.Node) -> int:
        key = id(node)
        if key in memo:
            return memo[key]
        memo[key] = MAX_NODES + 1  # a cycle (not composable today) counts as too large
        total = 1
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                total += size(k) + size(v)
                if total > MAX_NODES:
                    break
        elif isinstance(node, yaml.SequenceNode):
            for item in node.value:
                total += size(item)
                if total > MAX_NODES:
                    break
        memo[key] = min(total, MAX_NODES + 1)
        return memo[key]

    return size(root)


def dotted(path: tuple) -> str:
    """``('gains', 'emk', 'lambda')`` -> ``'gains.emk.lambda'``; list indices as ``[i]``."""
    text = ""
    for part in path:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += f".{part}" if text else str(part)
    return text or "top level"


def line_of(node: yaml.Node) -> int:
    """1-based line where ``node`` starts."""
    return node.start_mark.line + 1


@dataclass
class Lines:
    """Where each value of the data came from: path -> (file, line), and the line of its key."""

    value: dict[tuple, tuple[str, int]] = field(default_factory=dict)
    key: dict[tuple, tuple[str, int]] = field(default_factory=dict)

    def of_value(self, path: tuple) -> tuple[str, int]:
        """File and line of the value at ``path`` (of its nearest given parent if absent)."""
        while path not in self.value and path:
            path = path[:-1]
        return self.value.get(path, ("<string>", 1))

    def of_key(self, path: tuple) -> tuple[str, int]:
        """File and line of the key at ``path``, else of its value."""
        return self.key.get(path) or self.of_value(path)


@dataclass
class Found:
    """A problem met while reading YAML: file, line, path and text (``problem; allowed: ...``)."""

    source: str
    line: int
    path: tuple
    text: str


class _Builder:
    def __init__(self, source: str, lines: Lines, problems: list[Found]) -> None:
        self.source = source
        self.lines = lines
        self.problems = problems
        self._loader = NumberLoader("")

    def scalar(self, node: yaml.Node, path: tuple) -> tuple[bool, Any]:
        try:
            return True, self._loader.construct_object(node, deep=False)
        except yaml.YAMLError as exc:
            what = " ".join(str(getattr(exc, "problem", None) or exc).split())
            self.problems.append(Found(self.source, line_of(node), path,
                                       f"{dotted(path)}: cannot be read: {what}; allowed: plain YAML values"))
            return False, None

    def build(self, node: yaml.Node, path: tuple) -> tuple[bool, Any]:
        self.lines.value[path] = (self.source, line_of(node))
        if isinstance(node, yaml.MappingNode):
            return self.mapping(node, path)
        if isinstance(node, yaml.SequenceNode):
            if node.tag != _SEQ_TAG:
                return self.scalar(node, path)
            items = []
            ok_all = True
            for i, item in enumerate(node.value):
                ok, value = self.build(item, path + (i,))
                ok_all &= ok
                items.append(value)
            return ok_all, items
        return self.scalar(node, path)

    def mapping(self, node: yaml.MappingNode, path: tuple) -> tuple[bool, Any]:
        if node.tag != _MAP_TAG:
            return self.scalar(node, path)
        own = {id(k) for k, _ in node.value if k.tag != "tag:yaml.org,2002:merge"}
        try:
            self._loader.flatten_mapping(node)
        except yaml.YAMLError as exc:
            what = getattr(exc, "problem", exc)
            self.problems.append(Found(self.source, line_of(node), path,
                                       f"{dotted(path)}: bad merge: {what}; allowed: plain mappings"))
            return False, None
        out: dict[str, Any] = {}
        given: set[str] = set()  # keys written in this mapping (a merged one may be overridden)
        ok_all = True
        for key_node, value_node in node.value:
            ok, key = (self.scalar(key_node, path) if isinstance(key_node, yaml.ScalarNode)
                       else (True, f"<{type(key_node).__name__}>"))
            if not ok:
                ok_all = False
                continue
            key = "null" if key is None else str(key).lower() if isinstance(key, bool) else str(key)
            sub = path + (key,)
            if key in given and id(key_node) in own:
                first = self.lines.key[sub][1]
                self.problems.append(Found(self.source, line_of(key_node), sub,
                                           f"{dotted(sub)}: duplicate key, first given on line {first}; "
                                           "allowed: each key once"))
                ok_all = False
                continue
            if id(key_node) in own:
                given.add(key)
            self.lines.key[sub] = (self.source, line_of(key_node))
            ok, value = self.build(value_node, sub)
            if ok:
                out[key] = value
            ok_all &= ok
        return ok_all, out


def to_data(root: yaml.Node, source: str, lines: Lines, problems: list[Found],
            prefix: tuple = ()) -> Any:
    """Plain data (dicts, lists, scalars) of a composed tree, recording lines under ``prefix``.

    A value that cannot be read (unknown tag, duplicate key) is reported into
    ``problems`` and left out of its mapping, so that it is not reported again.
    """
    return _Builder(source, lines, problems).build(root, prefix)[1]


def show(value: Any, limit: int = 60) -> str:
    """Show a value in a message, YAML-like and on one line."""
    if value is None:
        text = "null"
    elif isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, (list, tuple, dict)):
        text = _flow(value, limit)
    else:
        text = repr(value)
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _flow(value: Any, limit: int) -> str:
    """Flow-style text of a list or mapping, cut once past ``limit`` (never expands a big value)."""
    parts: list[str] = []
    size = 0
    items = value.items() if isinstance(value, dict) else value
    for item in items:
        text = f"{item[0]}: {show(item[1], limit)}" if isinstance(value, dict) else show(item, limit)
        parts.append(text)
        size += len(text) + 2
        if size > limit:
            parts.append("...")
            break
    body = ", ".join(parts)
    return "{" + body + "}" if isinstance(value, dict) else "[" + body + "]"
