"""Message types by their definitions: any ROS message type, its field paths and its stamp.

A :class:`TypeCatalog` holds rosbags' type store of the latest ROS 2 distribution plus the
definitions registered into it: a bag's own (:meth:`TypeCatalog.register`) and, on demand,
those of the installed ROS interface packages (``share/PKG/msg/TYPE.msg`` of a package the
ament index lists under ``rosidl_interfaces``). On that store it checks a channel's field path
(nested fields, ``[i]`` into sequences and fixed arrays, a numeric leaf) and tells whether a
type carries a ``header.stamp``. Nothing here imports a Python module named after a type: a
type name read from a file selects definitions, never code.
"""
from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Any

from .channels import Channel, ChannelError
from .errors import DataError

#: rosbags' base type names that are numbers (a channel's leaf must be one)
NUMERIC = frozenset({"bool", "byte", "char", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32",
                     "uint64", "float32", "float64", "octet"})
_TYPE_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*/msg/[A-Za-z][A-Za-z0-9_]*$")


class MessageTypeError(DataError):
    """A message type that is malformed, unknown, or inconsistent with a topic (names type and topic)."""


def normalise_type(name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type``; raises MessageTypeError for anything else."""
    parts = str(name).strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    full = "/".join(parts)
    if not _TYPE_NAME.match(full):
        raise MessageTypeError(f"message type {name!r}: expected 'pkg/msg/Type' (or 'pkg/Type')")
    return full


def interface_prefixes() -> list[Path]:
    """The install prefixes whose ament index is searched: AMENT_PREFIX_PATH, then this Python's prefix
    (where ROS packages installed as Python wheels keep their ``share`` folder)."""
    out: list[Path] = []
    for entry in [*os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep), sys.prefix]:
        if entry and Path(entry) not in out:
            out.append(Path(entry))
    return out


def installed_definition(type_name: str) -> Path | None:
    """The ``.msg`` (else ``.idl``) file of ``pkg/msg/Type`` in an installed ROS interface package
    (one the ament index lists under ``rosidl_interfaces`` with that message), else None."""
    pkg, _, name = normalise_type(type_name).split("/")
    for prefix in interface_prefixes():
        index = prefix / "share/ament_index/resource_index/rosidl_interfaces" / pkg
        try:
            listed = set(index.read_text().split())
        except OSError:
            continue
        for ext in ("msg", "idl"):
            path = prefix / "share" / pkg / "msg" / f"{name}.{ext}"
            if f"msg/{name}.{ext}" in listed and path.is_file():
                return path
    return None


def is_installed_interface(type_name: str) -> bool:
    """True when ``type_name`` is a message of an installed ROS interface package (ament index)."""
    try:
        return installed_definition(type_name) is not None
    except MessageTypeError:
        return False


def _kind(node: tuple) -> str:
    return getattr(node[0], "name", str(node[0]))


class TypeCatalog:
    """rosbags' type store plus the definitions added to it (module docstring).

    Parameters
    ----------
    store
        a rosbags ``Typestore`` to extend (default: a fresh one of the latest ROS 2 distribution)
    installed
        look up types missing from the store in the installed ROS interface packages
    """

    def __init__(self, store: Any = None, installed: bool = True) -> None:
        if store is None:
            from rosbags.typesys import Stores, get_typestore

            store = get_typestore(Stores.LATEST)
        self.store = store
        self.installed = installed

    def register(self, typs: dict[str, Any]) -> None:
        """Add definitions (rosbags ``Typesdict``, e.g. a bag reader's ``typestore.fielddefs``) missing so far."""
        new = {k: v for k, v in typs.items() if k not in self.store.fielddefs}
        if new:
            self.store.register(new)

    def register_text(self, text: str, type_name: str, fmt: str = "msg") -> None:
        """Add the definition ``text`` of ``type_name`` (``fmt`` ``msg`` or ``idl``) and what it embeds."""
        from rosbags.typesys import get_types_from_idl, get_types_from_msg

        self.register(get_types_from_msg(text, type_name) if fmt == "msg" else get_types_from_idl(text))

    def knows(self, type_name: str) -> bool:
        """True when ``type_name`` is (now) in the store, looking it up in the installed packages if allowed."""
        try:
            self.ensure(type_name)
        except MessageTypeError:
            return False
        return True

    def ensure(self, type_name: str) -> str:
        """The normalised ``type_name`` once it and every type it embeds are in the store; raises
        MessageTypeError naming the type missing from both the store and the installed packages."""
        full = normalise_type(type_name)
        pending = [full]
        while pending:
            name = pending.pop()
            if name not in self.store.fielddefs:
                path = installed_definition(name) if self.installed else None
                if path is None:
                    raise MessageTypeError(f"message type {name!r} is unknown: no definition in rosbags' type store, "
                                           "the recording or an installed ROS interface package")
                self.register_text(path.read_text(), name, path.suffix[1:])
            for _, node in self.store.fielddefs[name][1]:
                sub = node[1][0] if _kind(node) in ("ARRAY", "SEQUENCE") else node
                if _kind(sub) == "NAME" and sub[1] not in self.store.fielddefs:
                    pending.append(sub[1])
        return full

    def fields(self, type_name: str) -> list[tuple[str, tuple]]:
        """(field name, rosbags field node) pairs of ``type_name``."""
        return list(self.store.fielddefs[self.ensure(type_name)][1])

    def has_header_stamp(self, type_name: str) -> bool:
        """True when ``type_name`` has a top-level ``header`` of type std_msgs/msg/Header (with its stamp)."""
        for name, node in self.fields(type_name):
            if name == "header":
                return _kind(node) == "NAME" and node[1] == "std_msgs/msg/Header"
        return False

    def check_path(self, type_name: str, channel: Channel) -> str:
        """The base type (e.g. ``float64``) of ``channel``'s field in ``type_name``; raises ChannelError
        naming the first part that is not a field, an index into a scalar, an index past a fixed
        array's end, or a leaf that is not a number."""
        node: tuple = ("NAME", type_name)
        where = type_name
        for part in channel.path:
            kind = _kind(node)
            if isinstance(part, int):
                if kind not in ("ARRAY", "SEQUENCE"):
                    raise ChannelError(f"channel {channel.text!r}: {where} is not an array; [{part}] cannot index it")
                sub, size = node[1]
                if kind == "ARRAY" and part >= size:
                    raise ChannelError(f"channel {channel.text!r}: {where} has {size} elements, "
                                       f"[{part}] is past its end")
                node, where = sub, f"{where}[{part}]"
                continue
            if kind != "NAME":
                raise ChannelError(f"channel {channel.text!r}: {where} is not a message; it has no field '{part}'")
            fields = dict(self.fields(node[1]))
            if part not in fields:
                raise ChannelError(f"channel {channel.text!r}: {node[1]} ({where}) has no field '{part}' "
                                   f"(fields: {', '.join(fields)})")
            node, where = fields[part], (part if where == type_name else f"{where}.{part}")
        kind = _kind(node)
        if kind == "BASE" and node[1][0] in NUMERIC:
            return str(node[1][0])
        found = node[1] if kind == "NAME" else (node[1][0] if kind == "BASE" else kind.lower())
        raise ChannelError(f"channel {channel.text!r}: {where} is not a number (it is {found}); "
                           "name a numeric field inside it")


_DEFAULT: list[TypeCatalog] = []


def default_catalog() -> TypeCatalog:
    """The process-wide catalog on rosbags' latest ROS 2 type store (made on first use)."""
    if not _DEFAULT:
        _DEFAULT.append(TypeCatalog())
    return _DEFAULT[0]


__all__ = ["MessageTypeError", "TypeCatalog", "default_catalog", "installed_definition", "interface_prefixes",
           "is_installed_interface", "normalise_type"]
