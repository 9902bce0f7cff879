"""What a data path holds, told by its content (never by its name), and opening the recordings.

=========  ==============================================================================
kind       content
=========  ==============================================================================
rosbag2    a folder with ``metadata.yaml`` (sqlite3 or mcap storage), or the ``.db3`` /
           ``.mcap`` file inside one (``SQLite format 3`` / mcap magic, ``metadata.yaml`` beside)
mcap       a lone mcap file (magic ``\\x89MCAP0\\r\\n``), read through its own summary
ros1       a ROS 1 bag (``#ROSBAG V2.0``)
csv        text (UTF-8, no NUL byte) that is none of the above
=========  ==============================================================================

:func:`open_reader` opens any recording with rosbags' AnyReader (ROS 1 bags are read with
their own message definitions, their type names in ROS 2 form ``pkg/msg/Type``).
"""
from __future__ import annotations

import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator

from .errors import DataError

ROS1_MAGIC = b"#ROSBAG V2.0"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
KINDS = ("csv", "rosbag2", "ros1", "mcap")
_HEAD = 4096   # bytes read to tell text from binary


def _head(path: Path) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(_HEAD)
    except OSError as err:
        raise DataError(f"data '{path}': cannot be read ({err.strerror or err})") from None


def _is_text(head: bytes) -> bool:
    if b"\x00" in head:
        return False
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as err:
        return err.start >= len(head) - 3   # a character cut at the end of the sample
    return True


def detect(path: str | os.PathLike) -> str:
    """``'csv'``, ``'rosbag2'``, ``'ros1'`` or ``'mcap'`` (module table); raises DataError naming what
    the path holds when it is none of them (or cannot be read)."""
    p = Path(path)
    if not p.exists():
        raise DataError(f"data '{p}': no such file or folder")
    if p.is_dir():
        if (p / "metadata.yaml").is_file():
            return "rosbag2"
        found = ", ".join(sorted(x.name for x in p.iterdir())[:8]) or "nothing"
        raise DataError(f"data '{p}': a folder missing metadata.yaml is no rosbag2 recording (found: {found})")
    head = _head(p)
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    if head.startswith(b"#ROSBAG"):
        version = head.split(b"\n", 1)[0].decode("ascii", "replace")
        raise DataError(f"data '{p}': a ROS 1 bag of format '{version}'; only '#ROSBAG V2.0' is read")
    if head.startswith(SQLITE_MAGIC):
        if (p.parent / "metadata.yaml").is_file():
            return "rosbag2"
        raise DataError(f"data '{p}': an SQLite database without the metadata.yaml of a rosbag2 folder beside it")
    if head.startswith(MCAP_MAGIC):
        return "rosbag2" if (p.parent / "metadata.yaml").is_file() else "mcap"
    if not head:
        raise DataError(f"data '{p}': an empty file (expected a CSV file, a rosbag2 folder, a ROS 1 bag or mcap)")
    if _is_text(head):
        return "csv"
    if b"\x00" not in head:
        raise DataError(f"data '{p}': not UTF-8 text, and no rosbag2 folder, ROS 1 bag or mcap file either "
                        f"(a CSV file must be UTF-8; it starts with {head[:16]!r})")
    raise DataError(f"data '{p}': not a CSV file, rosbag2 folder, ROS 1 bag or mcap file (it starts with "
                    f"{head[:16]!r})")


def is_recording(path: str | os.PathLike) -> bool:
    """True when ``path`` holds a recording (rosbag2, ROS 1 bag or mcap), False for CSV text;
    DataError for anything else."""
    return detect(path) != "csv"


#: the file name ending rosbags selects its reader by, per kind
_SUFFIX = {"ros1": ".bag", "mcap": ".mcap"}


@contextmanager
def reader_path(path: str | os.PathLike) -> Iterator[Path]:
    """The path to hand rosbags for the recording at ``path``: the rosbag2 folder (of a ``.db3`` /
    ``.mcap`` inside it), or the file, seen through a link with the suffix rosbags selects its
    reader by when the file's own name lacks it (the kind is the content's)."""
    p = Path(path)
    kind = detect(p)
    if kind == "csv":
        raise DataError(f"data '{p}': a CSV text file, not a recording")
    if kind == "rosbag2":
        yield p if p.is_dir() else p.parent
        return
    if p.suffix == _SUFFIX[kind]:
        yield p
        return
    tmp = Path(tempfile.mkdtemp(prefix="kf_estimator_bag_"))
    try:
        link = tmp / (p.name + _SUFFIX[kind])
        link.symlink_to(p.resolve())
        yield link
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextmanager
def open_reader(path: str | os.PathLike, default_typestore: Any = None) -> Iterator[Any]:
    """An open rosbags ``AnyReader`` on the recording at ``path`` (any kind but CSV).

    ``default_typestore`` types the connections of a rosbag2 recording without its own
    definitions (default: rosbags' latest ROS 2 store). Opening errors propagate as rosbags
    raises them (the caller names the file)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with reader_path(path) as where:
        reader = AnyReader([where], default_typestore=default_typestore or get_typestore(Stores.LATEST))
        reader.open()
        try:
            yield reader
        finally:
            reader.close()


def ros2_cdr(reader: Any, msgtype: str) -> Callable[[Any], bytes]:
    """raw message of ``reader``'s recording (an open AnyReader) -> ROS 2 CDR bytes of ``msgtype``: the
    bytes themselves for a ROS 2 recording; for a ROS 1 bag rosbags' byte-level ROS 1 -> CDR
    conversion, or its migration where the ROS 2 definition differs (e.g. Header without seq).
    The ROS 2 definitions are the process-wide catalog's (installed packages included)."""
    if reader.is2:
        return bytes
    from rosbags.convert.converter import generate_message_converter

    from .msgtypes import default_catalog

    catalog = default_catalog()
    catalog.ensure(msgtype)
    convert = generate_message_converter(reader.typestore, catalog.store, msgtype, msgtype, {},
                                         src_is2=False, dst_is2=True)
    return lambda raw: bytes(convert(raw))


__all__ = ["KINDS", "detect", "is_recording", "open_reader", "reader_path", "ros2_cdr"]
