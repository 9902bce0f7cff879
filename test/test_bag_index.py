"""Crash-safe sqlite3 recording (kf_estimator.tools.bag_index), without ROS: checkpoints, a writer
killed with SIGKILL in the middle of a transaction, and reindexing checked against rosbags' own
metadata.yaml. The recorder process itself is killed in test_bag_tools.py."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml
from conftest import JOINTS, REPO, TORQUE, short_arm_bag, simulate_linsys2, write_arm_bag

from kf_estimator.tools.bag_index import BagIndexError, reindex

PY = sys.executable


def _count(bag: Path) -> dict[str, int]:
    from rosbags.rosbag2 import Reader

    out: dict[str, int] = {}
    with Reader(bag) as r:
        for conn, _t, _raw in r.messages():
            out[conn.topic] = out.get(conn.topic, 0) + 1
        assert r.message_count == sum(out.values())          # the metadata agrees with the database
        assert {c.topic: c.msgcount for c in r.connections} == {t: out.get(t, 0) for t in out}
    return out


def test_reindex_rebuilds_the_metadata_rosbags_writes(tmp_path):
    """Oracle: the metadata.yaml rosbags' Writer.close() wrote for the same bag."""
    bag, _, _ = short_arm_bag(tmp_path, seed=3)
    expected = yaml.safe_load((bag / "metadata.yaml").read_text())
    (bag / "metadata.yaml").unlink()
    reindex(bag)
    assert yaml.safe_load((bag / "metadata.yaml").read_text()) == expected
    assert _count(bag) == {TORQUE: 200, JOINTS: 200}


KILLED_WRITER = textwrap.dedent("""
    import hashlib, os, signal, sys
    from rosbags.rosbag2 import Writer
    from kf_estimator.demo.bag_writer import TYPESTORE, joint_state
    from kf_estimator.tools.bag_index import Checkpoints

    w = Writer(sys.argv[1], version=8)
    w.open()
    checkpoints = Checkpoints(w)
    conn = w.add_connection("/joints", "sensor_msgs/msg/JointState", typestore=TYPESTORE)
    for k in range(400):
        if k == 100:
            assert checkpoints.commit() and not checkpoints.commit()   # the second: nothing new
            print(hashlib.sha256(w.storage.path.read_bytes()).hexdigest(), flush=True)
        msg = joint_state(10**9 + k * 10**7, "arm", ["motor"], [0.5] * 10000, [float(k)])   # 80 kB each
        w.write(conn, 10**9 + k * 10**7, TYPESTORE.serialize_cdr(msg, msg.__msgtype__))
    # 300 messages (24 MB, far more than sqlite's page cache) written after the checkpoint, uncommitted
    os.kill(os.getpid(), signal.SIGKILL)
""")


def test_writer_killed_mid_transaction_keeps_exactly_the_committed_messages(tmp_path):
    """The database file holds only committed transactions (byte for byte what the last checkpoint
    left, though 24 MB more were written), so a reader sees exactly the committed messages."""
    import hashlib

    bag = tmp_path / "killed"
    proc = subprocess.run([PY, "-c", KILLED_WRITER, str(bag)], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert hashlib.sha256((bag / "killed.db3").read_bytes()).hexdigest() == proc.stdout.strip()
    assert _count(bag) == {"/joints": 100}
    reindex(bag)          # opens the database read-write: sqlite rolls back the unfinished transaction
    assert _count(bag) == {"/joints": 100}


def test_reindex_refuses_what_it_cannot_rebuild(tmp_path, capfd):
    u, y, _ = simulate_linsys2(20, seed=1)
    write_arm_bag(tmp_path / "mcap", u, y, 0.005, storage="mcap")
    with pytest.raises(BagIndexError, match="mcap bags cannot be reindexed"):
        reindex(tmp_path / "mcap")
    with pytest.raises(BagIndexError, match="expected a rosbag2 folder, found nothing"):
        reindex(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagIndexError, match=r"expected one \.db3 database, found \[\]"):
        reindex(tmp_path / "empty")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "bad.db3").write_bytes(b"not a database" * 100)
    with pytest.raises(BagIndexError, match="bad.db3 cannot be read"):
        reindex(tmp_path / "bad")
    proc = subprocess.run([PY, "-m", "kf_estimator.tools.bag_recorder", "--reindex", str(tmp_path / "mcap")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith("bag_recorder: error: bag ") and "Traceback" not in proc.stderr


def test_reindex_reads_an_older_schema_without_qos_and_hash_columns(tmp_path):
    """A schema-2 style database (no type_description_hash, no offered_qos_profiles): rosbags reads the result."""
    import sqlite3

    bag, _, _ = short_arm_bag(tmp_path, seed=4)
    db = next(bag.glob("*.db3"))
    with sqlite3.connect(db) as conn:
        conn.execute("ALTER TABLE topics DROP COLUMN type_description_hash")
        conn.execute("ALTER TABLE topics DROP COLUMN offered_qos_profiles")
        conn.execute("DROP TABLE schema")
    (bag / "metadata.yaml").unlink()
    doc = reindex(bag)["rosbag2_bagfile_information"]
    assert [t["topic_metadata"]["type_description_hash"] for t in doc["topics_with_message_count"]] == ["", ""]
    assert _count(bag) == {TORQUE: 200, JOINTS: 200}
