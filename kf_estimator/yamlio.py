"""Bounded YAML reading: the one way the package parses YAML a user gives (model files, params
files, command-line values).

PyYAML's ``safe_load`` expands aliases into shared objects that formatting or copying turns into
gigabytes (a ~1 kB "billion laughs" file), recurses without bound on deep nesting, and reports
errors over several lines. :func:`load_yaml_file` and :func:`load_yaml_text` instead

- refuse anchors and aliases (``&name`` / ``*name``): no file of the package needs them;
- refuse nesting deeper than :data:`MAX_DEPTH` levels;
- refuse files over :data:`MAX_BYTES` bytes (before reading them) and text that is not UTF-8;
- refuse duplicate mapping keys (PyYAML would keep the last one silently);
- refuse a number that overflows a 64-bit float (``1.0e+400`` would become ``inf``) and an integer
  over :data:`MAX_INT_DIGITS` digits;

each with one :class:`YamlFileError` line naming the file, line and column. Parsing uses libyaml
when PyYAML has it (the composition, where the checks sit, stays in Python).
"""
from __future__ import annotations

import math
import os
from typing import Any

import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.events import AliasEvent, CollectionStartEvent, ScalarEvent
from yaml.resolver import Resolver

from .errors import KfEstimatorError
from .found import found_repr

#: largest YAML file read, in bytes: a model at the state bound (100) with dense A, Q and P0 is about
#: 0.8 MB, and parsing runs at about 1 MB/s
MAX_BYTES = 4 * 2**20
#: deepest nesting of sequences/mappings accepted (model files need 3, params files about 4)
MAX_DEPTH = 100
#: longest integer literal read, in digits (Python parses long integers in quadratic time)
MAX_INT_DIGITS = 1000

_INF_WORDS = frozenset((".inf", "+.inf", "-.inf"))

try:
    from yaml._yaml import CParser

    _PARSING: tuple[type, ...] = (CParser,)
except ImportError:  # PyYAML without libyaml: the pure-Python reader, scanner and parser
    from yaml.parser import Parser
    from yaml.reader import Reader
    from yaml.scanner import Scanner

    _PARSING = (Reader, Scanner, Parser)


class YamlFileError(KfEstimatorError):
    """A YAML file or text that cannot be read within the bounds; the message is one line."""


class _Refused(Exception):
    """Raised inside the loader: the mark (line/column) and the reason; turned into YamlFileError."""

    def __init__(self, mark: Any, reason: str) -> None:
        super().__init__(reason)
        self.mark, self.reason = mark, reason


def _at(mark: Any) -> str:
    return "" if mark is None else f"line {mark.line + 1}, column {mark.column + 1}: "


class _BoundedLoader(Composer, *_PARSING, SafeConstructor, Resolver):  # type: ignore[misc]
    """SafeLoader with the checks above; Composer comes first so that its Python composition
    (not libyaml's) builds the nodes and :meth:`compose_node` sees every event."""

    def __init__(self, stream: str) -> None:
        _PARSING[0].__init__(self, stream)   # CParser, or the pure-Python Reader
        for base in _PARSING[1:]:             # the pure-Python Scanner and Parser
            base.__init__(self)
        Composer.__init__(self)
        SafeConstructor.__init__(self)
        Resolver.__init__(self)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, AliasEvent):
            raise _Refused(event.start_mark, f"alias '*{event.anchor}': YAML aliases are not accepted "
                                             "(write the value out)")
        if isinstance(event, (ScalarEvent, CollectionStartEvent)) and event.anchor is not None:
            raise _Refused(event.start_mark, f"anchor '&{event.anchor}': YAML anchors and aliases are not "
                                             "accepted (write the value out)")
        if isinstance(event, CollectionStartEvent):
            if self._depth >= MAX_DEPTH:
                raise _Refused(event.start_mark, f"nesting deeper than {MAX_DEPTH} levels")
            self._depth += 1
            try:
                return super().compose_node(parent, index)
            finally:
                self._depth -= 1
        return super().compose_node(parent, index)

    def construct_mapping(self, node: Any, deep: bool = False) -> dict:
        mapping = super().construct_mapping(node, deep=deep)
        if len(mapping) != len(node.value):
            seen: set = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=deep)
                if key in seen:
                    raise _Refused(key_node.start_mark, f"duplicate key {found_repr(key)} in a mapping")
                seen.add(key)
        return mapping

    def construct_yaml_int(self, node: Any) -> int:
        digits = sum(c.isdigit() for c in node.value)
        if digits > MAX_INT_DIGITS:
            raise _Refused(node.start_mark, f"an integer of {digits} digits (at most {MAX_INT_DIGITS} are read)")
        return super().construct_yaml_int(node)

    def construct_yaml_float(self, node: Any) -> float:
        value = super().construct_yaml_float(node)
        if math.isinf(value) and node.value.lower() not in _INF_WORDS:
            raise _Refused(node.start_mark, f"number {found_repr(node.value)} overflows a 64-bit float "
                                            "(|x| > 1.8e308)")
        return value

    def construct_object(self, node: Any, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep=deep)
        except (ValueError, OverflowError) as exc:  # e.g. a timestamp with month 13
            raise _Refused(node.start_mark, f"cannot read the value {found_repr(node.value)}: {exc}") from None


_BoundedLoader.add_constructor("tag:yaml.org,2002:int", _BoundedLoader.construct_yaml_int)
_BoundedLoader.add_constructor("tag:yaml.org,2002:float", _BoundedLoader.construct_yaml_float)


def _one_line(exc: yaml.YAMLError) -> str:
    """A PyYAML error (problem, context, marks over several lines) as one line."""
    if isinstance(exc, yaml.MarkedYAMLError):
        parts = []
        if exc.context:
            parts.append(f"{exc.context} ({_at(exc.context_mark).rstrip(': ')})" if exc.context_mark
                         else str(exc.context))
        if exc.problem:
            parts.append(f"{exc.problem} ({_at(exc.problem_mark).rstrip(': ')})" if exc.problem_mark
                         else str(exc.problem))
        text = ": ".join(parts) or str(exc)
    else:
        text = str(exc)
    return " ".join(text.split())


def load_yaml_text(text: str, where: str) -> Any:
    """Parse YAML ``text`` within the bounds; ``where`` (e.g. ``"params file x.yaml"``) starts
    every error message. Raises :class:`YamlFileError`."""
    if len(text) > MAX_BYTES:
        raise YamlFileError(f"{where}: {len(text)} characters, over the bound of {MAX_BYTES}")
    loader = _BoundedLoader(text)
    try:
        return loader.get_single_data()
    except _Refused as exc:
        raise YamlFileError(f"{where}: {_at(exc.mark)}{exc.reason}") from None
    except yaml.YAMLError as exc:
        raise YamlFileError(f"{where}: not valid YAML: {_one_line(exc)}") from None
    except RecursionError:  # a bound above is missing; still one line, never a traceback
        raise YamlFileError(f"{where}: nested too deeply to read") from None
    finally:
        loader.dispose()


def read_text_file(path: str | os.PathLike, what: str, max_bytes: int = MAX_BYTES) -> str:
    """The UTF-8 text of ``path`` (a leading BOM dropped), refused over ``max_bytes`` bytes.

    ``what`` names the kind of file in messages (``"model file"``). Raises :class:`YamlFileError`
    for a missing, unreadable, oversized or non-UTF-8 file.
    """
    where = f"{what} {os.fspath(path)}"
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size > max_bytes:
                raise YamlFileError(f"{where}: {size} bytes, over the bound of {max_bytes} bytes")
            data = fh.read(max_bytes + 1)   # bounded also for pipes and devices (size 0)
    except FileNotFoundError:
        raise YamlFileError(f"{where}: no such file") from None
    except IsADirectoryError:
        raise YamlFileError(f"{where}: is a directory, expected a file") from None
    except OSError as exc:
        raise YamlFileError(f"{where}: cannot be read: {exc.strerror or exc}") from None
    if len(data) > max_bytes:
        raise YamlFileError(f"{where}: more than {max_bytes} bytes, over the bound")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise YamlFileError(f"{where}: not UTF-8 text: byte 0x{data[exc.start]:02x} at line {line}, "
                            f"column {column}") from None
    return text[1:] if text.startswith("\ufeff") else text


def load_yaml_file(path: str | os.PathLike, what: str = "YAML file") -> Any:
    """The parsed document of YAML file ``path`` within the bounds (see the module docstring).

    ``what`` names the kind of file in messages (``"model file"``, ``"params file"``). Raises
    :class:`YamlFileError` with one line naming the file (and line and column when known).
    """
    return load_yaml_text(read_text_file(path, what), f"{what} {os.fspath(path)}")
