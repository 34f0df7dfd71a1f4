"""YAML reading with line numbers.

The loader validates a *node tree* (:func:`yaml.compose`) rather than plain
Python objects, so that every problem can name the line it comes from.  This
module owns everything YAML-specific: the number resolver, composing text
into nodes, turning scalar nodes into Python values and showing values in
messages.

PyYAML follows YAML 1.1, where a float needs a dot and a signed exponent:
``1.0e-4`` is a float but ``1e-4``, ``5e3`` and ``5.19e5`` are strings.
:class:`NumberLoader` adds an implicit resolver so that these forms, as people
write them, are floats too.
"""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from piezoctl.errors import ConfigError

#: Floats in exponent notation that YAML 1.1 leaves as strings:
#: ``5e3``, ``1e-4``, ``+1E+3``, ``5.19e5``, ``1.e3``, ``.5e-2``.
_EXPONENT_FLOAT = re.compile(
    r"""^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"""
)


class NumberLoader(yaml.SafeLoader):
    """Safe YAML loader that also reads ``5e3``-style numbers as floats."""


NumberLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", _EXPONENT_FLOAT, list("-+0123456789.")
)


def read_text(path: str | Path) -> str:
    """Read a config file as UTF-8 text.

    Parameters
    ----------
    path : str or Path
        File to read.

    Returns
    -------
    str
        The file's text.

    Raises
    ------
    ConfigError
        If the file cannot be read or is not UTF-8.
    """
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read file: {exc}") from None


def compose(text: str, source: str) -> yaml.Node | None:
    """Compose YAML text into a node tree.

    Parameters
    ----------
    text : str
        YAML text holding one document.
    source : str
        File name used in messages.

    Returns
    -------
    yaml.Node or None
        Root node, or None for an empty document (only comments/blank).

    Raises
    ------
    ConfigError
        One line ``<source>:<line>: YAML syntax error: ...`` on bad syntax.
    """
    try:
        return yaml.compose(text, Loader=NumberLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark is not None else 1
        what = " ".join(p for p in (exc.context, exc.problem) if p)
        if exc.context_mark is not None and exc.context_mark.line + 1 != line:
            what += f" (started on line {exc.context_mark.line + 1})"
        what = " ".join(what.split())
        raise ConfigError(
            f"{source}:{line}: YAML syntax error: {what}; allowed: valid YAML"
        ) from None
    except yaml.YAMLError as exc:
        what = " ".join(str(exc).split())
        raise ConfigError(f"{source}:1: YAML error: {what}; allowed: valid YAML") from None


def line_of(node: yaml.Node) -> int:
    """1-based line where ``node`` starts."""
    return node.start_mark.line + 1


class Constructor:
    """Turns nodes into Python values with the :class:`NumberLoader` rules."""

    def __init__(self) -> None:
        self._loader = NumberLoader("")

    def value(self, node: yaml.Node):
        """Construct the Python value of ``node`` (deep).

        Raises
        ------
        yaml.YAMLError
            For nodes that cannot be constructed (unknown tag, bad merge).
        """
        return self._loader.construct_object(node, deep=True)

    def flatten(self, node: yaml.MappingNode) -> None:
        """Resolve ``<<`` merge keys of a mapping node in place."""
        self._loader.flatten_mapping(node)


def kind(value) -> str:
    """Name the YAML kind of a constructed value, for 'got ...' messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return f"a {type(value).__name__}"


def show(value, limit: int = 60) -> str:
    """Show a constructed value in a message, YAML-like and on one line."""
    if value is None:
        text = "null"
    elif isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, (list, dict)):
        text = yaml.safe_dump(value, default_flow_style=True, width=10**6).strip()
    else:
        text = repr(value)
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
