"""Cut the first seconds out of a rosbag2 recording (the demo's ``--quick`` run).

Raw CDR bytes are copied with rosbags (never deserialised), with each connection's message
type, definition and offered QoS, so the trimmed bag replays exactly like the original.
"""
from __future__ import annotations

import shutil
from pathlib import Path

from rosbags.rosbag2 import Reader, Writer

from .bag_writer import BAG_VERSION


def trim_bag(src: str | Path, dst: str | Path, seconds: float) -> int:
    """Write the messages of ``src`` logged in its first ``seconds`` s into the new bag ``dst``
    (replaced if it is an older rosbag2 folder); returns the number of messages written."""
    src, dst = Path(src), Path(dst)
    if not seconds > 0:
        raise ValueError(f"trim length must be > 0 s, found {seconds!r}")
    if dst.exists():
        if not (dst / "metadata.yaml").is_file():
            raise FileExistsError(f"bag '{dst}': exists and is not a rosbag2 folder; not replacing it")
        shutil.rmtree(dst)
    count = 0
    with Reader(src) as reader:
        stop = reader.start_time + int(round(seconds * 1e9))
        writer = Writer(dst, version=BAG_VERSION)
        with writer:
            conns = {}
            for c in reader.connections:
                qos = getattr(c.ext, "offered_qos_profiles", None) or []
                conns[c.id] = writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data,
                                                    rihs01=c.digest, offered_qos_profiles=qos)
            for conn, stamp, raw in reader.messages(stop=stop):
                writer.write(conns[conn.id], stamp, raw)
                count += 1
    return count
