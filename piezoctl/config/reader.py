"""Typed reading of YAML nodes with problem collection.

A :class:`Reader` checks nodes against simple rules (a finite number within
an interval, an integer, a boolean, one of some choices, a ``[lo, hi]`` pair,
a mapping with known keys) and *collects* every problem as one message line
instead of stopping at the first.  A getter that finds a problem records it
and returns the default, so that reading goes on; the caller raises one
:class:`~piezoctl.errors.ConfigError` at the end.

Every message has the form::

    <file>:<line>: <dotted.path> = <value> <problem>; allowed: <what>

(``<path>: <problem>`` when there is no value, e.g. a missing key).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass

import yaml

from piezoctl.config.yamlio import Constructor, kind, line_of, show

#: Returned by :meth:`Reader.value` when a node cannot be constructed (already reported).
NO_VALUE = object()


def _fmt(x: float) -> str:
    return f"{x:g}"


@dataclass(frozen=True)
class Interval:
    """Bounds on a number; None means unbounded on that side.

    Attributes
    ----------
    lo, hi : float or None
        Bounds.
    lo_open, hi_open : bool
        Whether the bound itself is excluded.
    """

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def violation(self, x: float) -> str | None:
        """Return the problem with ``x`` (``'must be > 0'``) or None."""
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return f"must be {'>' if self.lo_open else '>='} {_fmt(self.lo)}"
        if self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi):
            return f"must be {'<' if self.hi_open else '<='} {_fmt(self.hi)}"
        return None

    def allowed(self, name: str) -> str:
        """Describe the interval for ``name``, e.g. ``'0 < dt_s <= 0.01'``."""
        if self.lo is None and self.hi is None:
            return f"{name} any finite number"
        text = name
        if self.lo is not None:
            text = f"{_fmt(self.lo)} {'<' if self.lo_open else '<='} {text}"
        if self.hi is not None:
            text = f"{text} {'<' if self.hi_open else '<='} {_fmt(self.hi)}"
        return text


@dataclass(frozen=True)
class OffOrRange:
    """An integer that is either 0 (feature off) or within ``lo..hi``."""

    lo: int
    hi: int

    def violation(self, x: float) -> str | None:
        """Return the problem with ``x`` or None."""
        if x == 0 or self.lo <= x <= self.hi:
            return None
        return f"must be 0 (off) or {self.lo}..{self.hi}"

    def allowed(self, name: str) -> str:
        """Describe the rule for ``name``."""
        return f"{name} = 0 (off) or {self.lo} <= {name} <= {self.hi}"


ANY = Interval()
POSITIVE = Interval(lo=0, lo_open=True)
NON_NEGATIVE = Interval(lo=0)


class Problems:
    """Problem lines collected over one config and the files it refers to.

    :attr:`lines` lists them file by file (in the order the files were first
    met) and by line within a file, whatever order they were found in.
    """

    def __init__(self) -> None:
        self._entries: list[tuple[int, int, int, str]] = []
        self._files: dict[str, int] = {}
        self.failed: set[str] = set()
        """Dotted paths that had a problem, for cross-field checks to skip."""

    def add(self, source: str, line: int, text: str) -> None:
        """Record one problem line found at ``source:line``."""
        rank = self._files.setdefault(source, len(self._files))
        self._entries.append((rank, line, len(self._entries), text))

    @property
    def lines(self) -> list[str]:
        """The problem lines, sorted by file and line."""
        return [text for *_, text in sorted(self._entries)]

    def __bool__(self) -> bool:
        return bool(self._entries)


class Reader:
    """Reads nodes of one YAML file, collecting problems.

    Parameters
    ----------
    source : str
        File name shown in messages.
    problems : Problems, optional
        Collection shared with the readers of referred files.
    """

    def __init__(self, source: str, problems: Problems | None = None) -> None:
        self.source = source
        self.problems = Problems() if problems is None else problems
        self.failed = self.problems.failed
        self._constructor = Constructor()

    def sibling(self, source: str) -> Reader:
        """A reader for another file that shares this one's problems."""
        return Reader(source, self.problems)

    def report(self, line: int, path: str, problem: str, allowed: str,
               value=NO_VALUE) -> None:
        """Record one problem at ``line`` of this reader's file."""
        head = f"{path}: " if value is NO_VALUE else f"{path} = {show(value)} "
        self.problems.add(self.source, line,
                          f"{self.source}:{line}: {head}{problem}; allowed: {allowed}")
        self.failed.add(path)

    def value(self, node: yaml.Node, path: str):
        """Construct ``node``'s Python value; report and return NO_VALUE on failure."""
        try:
            return self._constructor.value(node)
        except yaml.YAMLError as exc:
            what = " ".join(str(getattr(exc, "problem", None) or exc).split())
            self.report(line_of(node), path, f"cannot be read: {what}", "plain YAML values")
            return NO_VALUE

    # -- scalars ---------------------------------------------------------

    def number(self, node: yaml.Node, path: str, rule=ANY,
               integer: bool = False) -> float | int | None:
        """Read a finite float obeying ``rule``; None after reporting.

        With ``integer``, the value must also be integral (``12`` or ``12.0``).
        """
        name = path.rsplit(".", 1)[-1]
        allowed = ("an integer, " if integer else "") + rule.allowed(name)
        value = self.value(node, path)
        if value is NO_VALUE:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            hint = ""
            if isinstance(value, str) and _looks_numeric(value):
                hint = " (write it without quotes)"
            self.report(line_of(node), path, f"expected a number, got {kind(value)}{hint}",
                        allowed, value)
            return None
        try:
            x = float(value)
        except OverflowError:
            x = math.inf
        if not math.isfinite(x):
            self.report(line_of(node), path, "must be finite", allowed, value)
            return None
        if integer and isinstance(value, int):
            x = value  # exact, even beyond 2**53
        elif integer and not x.is_integer():
            self.report(line_of(node), path, "must be an integer", allowed, x)
            return None
        problem = rule.violation(x)
        if problem:
            self.report(line_of(node), path, problem, allowed, int(x) if integer else x)
            return None
        return x

    def integer(self, node: yaml.Node, path: str, rule=ANY) -> int | None:
        """Read an int (an integral float such as 12.0 is accepted)."""
        x = self.number(node, path, rule, integer=True)
        return None if x is None else int(x)

    def boolean(self, node: yaml.Node, path: str) -> bool | None:
        """Read a YAML boolean (``true``/``false``)."""
        value = self.value(node, path)
        if value is NO_VALUE:
            return None
        if not isinstance(value, bool):
            self.report(line_of(node), path, f"expected a boolean, got {kind(value)}",
                        "true or false", value)
            return None
        return value

    def choice(self, node: yaml.Node, path: str, choices: tuple[str, ...]) -> str | None:
        """Read a string that is one of ``choices``."""
        value = self.value(node, path)
        if value is NO_VALUE:
            return None
        if not isinstance(value, str) or value not in choices:
            self.report(line_of(node), path, "is not a known choice" + suggest(value, choices),
                        ", ".join(choices), value)
            return None
        return value

    # -- sequences -------------------------------------------------------

    def numbers(self, node: yaml.Node, path: str, rule=ANY) -> tuple[float, ...] | None:
        """Read a number or a non-empty list of numbers as a tuple."""
        name = path.rsplit(".", 1)[-1]
        if not isinstance(node, yaml.SequenceNode):
            x = self.number(node, path, rule)
            return None if x is None else (x,)
        if not node.value:
            self.report(line_of(node), path, "must not be empty",
                        f"a number or a list of numbers, each {rule.allowed(name)}", [])
            return None
        items = [self.number(item, f"{path}[{i}]", rule) for i, item in enumerate(node.value)]
        if any(x is None for x in items):
            self.failed.add(path)
            return None
        return tuple(items)

    def pair(self, node: yaml.Node, path: str) -> tuple[float, float] | None:
        """Read a ``[lo, hi]`` list of two finite numbers with lo < hi."""
        allowed = "a list [lo, hi] of two numbers with lo < hi"
        if not isinstance(node, yaml.SequenceNode) or len(node.value) != 2:
            value = self.value(node, path)
            if value is not NO_VALUE:
                self.report(line_of(node), path, "expected a list of two numbers", allowed, value)
            return None
        lo, hi = (self.number(item, f"{path}[{i}]") for i, item in enumerate(node.value))
        if lo is None or hi is None:
            self.failed.add(path)
            return None
        if not lo < hi:
            self.report(line_of(node), path, "must have lo < hi", allowed, [lo, hi])
            return None
        return (lo, hi)

    # -- mappings --------------------------------------------------------

    def mapping(self, node: yaml.Node, path: str, allowed: tuple[str, ...],
                required: tuple[str, ...] = (), line: int | None = None,
                unknown: str = "unknown key") -> Section | None:
        """Check a mapping's keys and return a :class:`Section` over it.

        Parameters
        ----------
        node : yaml.Node
            The node expected to be a mapping.
        path : str
            Its dotted path (``''`` for the top level).
        allowed, required : tuple of str
            Keys allowed and keys that must be present.
        line : int, optional
            Line used for a missing key, default the line of ``node``.  Pass
            the line of the key that introduces the mapping.
        unknown : str
            How to name a key that is not allowed (``'unknown controller'``).

        Returns
        -------
        Section or None
            None (after reporting) if ``node`` is not a mapping.
        """
        where = path or "top level"
        if not isinstance(node, yaml.MappingNode):
            value = self.value(node, where)
            if value is not NO_VALUE:
                self.report(line_of(node), where, f"expected a mapping, got {kind(value)}",
                            "a mapping with keys " + ", ".join(allowed), value)
            return None
        try:
            self._constructor.flatten(node)
        except yaml.YAMLError as exc:
            self.report(line_of(node), where, f"bad merge: {getattr(exc, 'problem', exc)}",
                        "plain mappings")
            return None
        section = Section(self, path, line or line_of(node))
        for key_node, value_node in node.value:
            key = self.value(key_node, where)
            dotted = f"{path}.{key}" if path else str(key)
            if key is NO_VALUE:
                continue
            if not isinstance(key, str) or key not in allowed:
                self.report(line_of(key_node), dotted,
                            unknown + suggest(key, allowed), ", ".join(allowed))
            elif key in section.nodes:
                first = line_of(section.keys[key])
                self.report(line_of(key_node), dotted, f"duplicate key, first given on line "
                            f"{first}", "each key once")
            else:
                section.keys[key] = key_node
                section.nodes[key] = value_node
        for key in required:
            if key not in section.nodes:
                self.report(section.line, f"{path}.{key}" if path else key,
                            "missing required key", "a mapping with keys " + ", ".join(allowed)
                            + " (required: " + ", ".join(required) + ")")
        return section


class Section:
    """The checked keys of one mapping node, with typed getters.

    Each getter takes the key and a default, returns the default when the key
    is absent or its value has a problem, and reports that problem.
    """

    def __init__(self, reader: Reader, path: str, line: int) -> None:
        self.reader = reader
        self.path = path
        self.line = line
        self.keys: dict[str, yaml.Node] = {}
        self.nodes: dict[str, yaml.Node] = {}

    def sub(self, key: str) -> str:
        """Dotted path of ``key`` inside this section."""
        return f"{self.path}.{key}" if self.path else key

    def key_line(self, key: str) -> int:
        """Line of ``key`` if present, else of the section."""
        return line_of(self.keys[key]) if key in self.keys else self.line

    def _get(self, method, key, default, *args):
        if key not in self.nodes:
            return default
        got = method(self.nodes[key], self.sub(key), *args)
        return default if got is None else got

    def number(self, key: str, default: float, rule=ANY) -> float:
        """Finite float, see :meth:`Reader.number`."""
        return self._get(self.reader.number, key, default, rule)

    def integer(self, key: str, default: int, rule=ANY) -> int:
        """Integer, see :meth:`Reader.integer`."""
        return self._get(self.reader.integer, key, default, rule)

    def boolean(self, key: str, default: bool) -> bool:
        """YAML boolean, see :meth:`Reader.boolean`."""
        return self._get(self.reader.boolean, key, default)

    def choice(self, key: str, default: str, choices: tuple[str, ...]) -> str:
        """One of ``choices``, see :meth:`Reader.choice`."""
        return self._get(self.reader.choice, key, default, choices)

    def numbers(self, key: str, default: tuple[float, ...], rule=ANY) -> tuple[float, ...]:
        """Number or list of numbers, see :meth:`Reader.numbers`."""
        return self._get(self.reader.numbers, key, default, rule)

    def pair(self, key: str, default: tuple[float, float]) -> tuple[float, float]:
        """``[lo, hi]`` pair, see :meth:`Reader.pair`."""
        return self._get(self.reader.pair, key, default)

    def section(self, key: str, allowed: tuple[str, ...],
                required: tuple[str, ...] = (), unknown: str = "unknown key") -> Section | None:
        """Nested mapping under ``key``; None if absent or not a mapping."""
        if key not in self.nodes:
            return None
        return self.reader.mapping(self.nodes[key], self.sub(key), allowed, required,
                                   line=self.key_line(key), unknown=unknown)


def suggest(word, choices) -> str:
    """``'; did you mean kp?'`` for a close match of ``word``, else ``''``."""
    if not isinstance(word, str):
        return ""
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f"; did you mean {close[0]}?" if close else ""


def _looks_numeric(text: str) -> bool:
    try:
        float(text.replace("_", ""))
    except ValueError:
        return False
    return True
