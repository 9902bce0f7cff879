"""A rosbag2 sqlite3 recording that a killed process leaves readable: checkpoints and reindexing.

rosbags' :class:`~rosbags.rosbag2.Writer` commits the sqlite3 database and writes
``metadata.yaml`` only in ``close()``: a recorder killed with SIGKILL leaves an empty database and
no metadata, which no reader opens. :class:`Checkpoints` commits what was written so far and
writes a ``metadata.yaml`` describing exactly that, so a kill loses at most the messages since
the last checkpoint; :func:`reindex` rebuilds ``metadata.yaml`` from the database alone (after a
kill between a commit and its metadata, or for a bag whose metadata was lost).

Only sqlite3 is crash-safe: rosbags' mcap writer keeps its chunk index in memory until close,
so a killed mcap recording cannot be read.
"""
from __future__ import annotations

import os
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import yaml

from ..errors import KfEstimatorError

METADATA = "metadata.yaml"
#: rosbag2 metadata version written (the recorder's Writer uses the same)
VERSION = 8
#: rosbags' start time of a bag without messages
NO_START = 2**63 - 1
_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


class BagIndexError(KfEstimatorError):
    """A bag folder that cannot be reindexed (missing, not sqlite3, damaged database)."""


@dataclass(frozen=True)
class TopicCount:
    """One topic of a bag with its message count (``qos`` is the offered-QoS text of the topics table)."""

    name: str
    type: str
    serialization_format: str
    qos: str
    digest: str
    count: int


def metadata_document(db_name: str, topics: Sequence[TopicCount], start_ns: int, end_ns: int) -> dict[str, Any]:
    """The ``metadata.yaml`` document (version 8, sqlite3, uncompressed) of one database file.

    ``start_ns`` / ``end_ns`` are the first and last message timestamps (ns); without messages
    the start is :data:`NO_START` and the duration 0, as rosbags writes them.
    """
    count = sum(t.count for t in topics)
    start = start_ns if count else NO_START
    duration = max(0, end_ns - start_ns) if count else 0
    return {"rosbag2_bagfile_information": {
        "version": VERSION, "storage_identifier": "sqlite3", "relative_file_paths": [db_name],
        "duration": {"nanoseconds": duration}, "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {"topic_metadata": {"name": t.name, "type": t.type, "serialization_format": t.serialization_format,
                                "offered_qos_profiles": t.qos, "type_description_hash": t.digest},
             "message_count": t.count} for t in topics],
        "compression_format": "", "compression_mode": "",
        "files": [{"path": db_name, "starting_time": {"nanoseconds_since_epoch": start},
                   "duration": {"nanoseconds": duration}, "message_count": count}],
        "custom_data": None, "ros_distro": "rosbags",
    }}


def write_metadata(bag: Path, document: dict[str, Any]) -> None:
    """Write ``bag/metadata.yaml`` atomically (a reader never sees half a file)."""
    tmp = bag / (METADATA + ".tmp")
    tmp.write_text(yaml.dump(document, Dumper=_DUMPER, sort_keys=False), encoding="utf-8")
    os.replace(tmp, bag / METADATA)


class Checkpoints:
    """Checkpoints of an open rosbags sqlite3 Writer: :meth:`commit` commits what was written and
    writes the metadata of exactly that (nothing when nothing was written since the last one).

    Uses the Writer's public state (connections, counts, first/last timestamps) and its sqlite3
    connection; call :meth:`commit` from the thread that writes. Pages of an uncommitted
    transaction stay in memory (``cache_spill`` off), so the database file only ever holds
    committed transactions, whatever moment the process dies.
    """

    def __init__(self, writer: Any) -> None:
        self.writer = writer
        self._qos: dict[int, str] = {}
        self._state: tuple[int, int] | None = None
        writer.storage.conn.execute("PRAGMA cache_spill = OFF")
        self.commit()

    def commit(self) -> bool:
        """Commit and rewrite metadata.yaml if messages or topics were added; True when it did."""
        from rosbags.rosbag2.metadata import dump_qos_v8

        w = self.writer
        state = (sum(w.counts.values()), len(w.connections))
        if state == self._state:
            return False
        w.storage.conn.commit()
        for c in w.connections:
            if c.id not in self._qos:
                self._qos[c.id] = dump_qos_v8(c.ext.offered_qos_profiles)
        topics = [TopicCount(c.topic, c.msgtype, c.ext.serialization_format, self._qos[c.id], c.digest, w.counts[c.id])
                  for c in w.connections]
        write_metadata(w.path, metadata_document(w.storage.path.name, topics, w.min_timestamp, w.max_timestamp))
        self._state = state
        return True


def reindex(bag: str | os.PathLike) -> dict[str, Any]:
    """Rebuild ``bag/metadata.yaml`` from the bag's sqlite3 database; returns the document written.

    Opening the database read-write lets sqlite roll back a transaction a killed writer left
    unfinished. Raises :class:`BagIndexError` naming the bag.
    """
    bag = Path(bag)
    if not bag.is_dir():
        raise BagIndexError(f"bag '{bag}': expected a rosbag2 folder, found {'a file' if bag.exists() else 'nothing'}")
    dbs = sorted(bag.glob("*.db3"))
    if len(dbs) != 1:
        other = sorted(p.name for p in bag.iterdir() if p.suffix == ".mcap")
        why = ("mcap bags cannot be reindexed (rosbags writes their index only on close; record with sqlite3 "
               "to survive a kill)" if other else "expected one .db3 database")
        raise BagIndexError(f"bag '{bag}': {why}, found {[p.name for p in dbs] + other}")
    try:
        conn = sqlite3.connect(f"file:{dbs[0]}?mode=rw", uri=True)
        try:
            # older rosbag2 schemas lack these columns: their metadata holds empty strings instead
            have = {row[1] for row in conn.execute("PRAGMA table_info(topics)")}
            qos, digest = (f"topics.{c}" if c in have else "''" for c in ("offered_qos_profiles",
                                                                           "type_description_hash"))
            rows = conn.execute(
                f"SELECT topics.name, topics.type, topics.serialization_format, {qos}, {digest}, "
                "COUNT(messages.id) FROM topics LEFT JOIN messages ON topics.id = messages.topic_id "
                "GROUP BY topics.id ORDER BY topics.id").fetchall()
            start, end = conn.execute("SELECT MIN(timestamp), MAX(timestamp) FROM messages").fetchone()
        finally:
            conn.close()
    except sqlite3.Error as exc:
        raise BagIndexError(f"bag '{bag}': database {dbs[0].name} cannot be read: {exc}") from None
    topics = [TopicCount(*row) for row in rows]
    document = metadata_document(dbs[0].name, topics, start or 0, end or 0)
    write_metadata(bag, document)
    return document
