"""McapLog: Foxglove-schema channels readable by the mcap library, and readable after SIGKILL."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from lapclip.systems.logger.fixtures import fake_localize, fake_segment, make_cloud, make_plan
from lapclip.systems.logger.mcap_log import (
    LogReadResult,
    McapLog,
    decode_point_cloud,
    iter_log,
    point_cloud_message,
    seconds_to_ns,
)


@pytest.fixture
def full_log(tmp_path):
    """A log with every channel kind; returns (path, the clouds written, the McapLog's counts)."""
    path = tmp_path / "run" / "log.mcap"
    clouds = [make_cloud(i) for i in range(3)]
    with McapLog(path, chunk_size=32768) as mlog:
        mlog.log_scenario(0.0, "simulation_duration: 10\n")
        for i, cloud in enumerate(clouds):
            t = 0.5 * i
            mlog.log_cloud(t, cloud)
            seg = fake_segment(cloud.points, cloud.capture_id)
            mlog.log_segmentation(t + 0.1, seg)
            mlog.log_localization(t + 0.2, fake_localize(seg))
            mlog.log_transforms(t, [("world", "camera", cloud.X_WC)])
            mlog.log_joint_states(t, np.linspace(0, 0.6, 7), np.full(7, 0.01))
            mlog.log_joint_states(t, np.linspace(0, 0.6, 7), None, topic="/panda/command")
            mlog.log_status(t, "gate", "holding: waiting for approval")
            mlog.log_status(t, "controller", {"phase": "hold", "rcm_error_m": 1e-4})
        mlog.log_plan(1.5, make_plan("plan-7"))
        mlog.log_event(1.6, {"kind": "approve", "plan_id": "plan-7"})
        mlog.log_clips(2.0, [RigidTransform([0.6, 0.0, 0.04])])
        counts = dict(mlog.message_counts)
    return path, clouds, counts


def test_summary_has_foxglove_schemas_channels_and_counts(full_log):
    path, _, counts = full_log
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None  # closed properly: the summary is there
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        for name in ("foxglove.PointCloud", "foxglove.SceneUpdate", "foxglove.FrameTransform",
                     "foxglove.JointStates", "foxglove.Log"):
            assert schemas[name] == "protobuf"
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/scenario", "/camera/points", "/camera/capture", "/perception/segmentation",
                               "/perception/segmentation_info", "/perception/localization", "/perception/scene",
                               "/tf", "/panda/joint_states", "/panda/command", "/status/gate",
                               "/status/controller", "/plan", "/operator/events"}
        assert topics["/camera/points"].message_encoding == "protobuf"
        assert topics["/operator/events"].message_encoding == "json"
        by_topic = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        assert by_topic == counts
        assert by_topic["/camera/points"] == 3 and by_topic["/perception/scene"] == 3 + 1 + 1
        # Protobuf channels decode with mcap_protobuf's decoder.
        decoded = {}
        for schema, channel, message, value in reader.iter_decoded_messages(
                topics=["/camera/points", "/tf", "/scenario", "/panda/joint_states", "/perception/scene"]):
            decoded.setdefault(channel.topic, []).append((message, value))
    assert type(decoded["/camera/points"][0][1]).DESCRIPTOR.full_name == "foxglove.PointCloud"
    assert decoded["/scenario"][0][1].message == "simulation_duration: 10\n"
    js = decoded["/panda/joint_states"][1][1]
    assert [j.name for j in js.joints] == [f"panda_joint{i}" for i in range(1, 8)]
    assert js.joints[6].position == pytest.approx(0.6) and js.joints[6].velocity == pytest.approx(0.01)
    # Simulation time in ns, on the message and in the Foxglove timestamp.
    msg, js = decoded["/panda/joint_states"][2]
    assert msg.log_time == 1_000_000_000 == msg.publish_time
    assert js.timestamp.ToNanoseconds() == 1_000_000_000


def test_point_cloud_fields_and_labels_round_trip(full_log):
    path, clouds, _ = full_log
    msgs = [m for m in iter_log(path, topics=["/camera/points"])]
    assert [m.sequence for m in msgs] == [0, 1, 2]  # sequence = capture_id
    pc = msgs[1].value
    assert pc.frame_id == "camera"
    assert [(f.name, f.offset) for f in pc.fields] == [("x", 0), ("y", 4), ("z", 8), ("label", 12)]
    points, labels = decode_point_cloud(pc)
    np.testing.assert_array_equal(points, clouds[1].points)
    np.testing.assert_array_equal(labels, clouds[1].labels)
    assert msgs[1].publish_time_ns == seconds_to_ns(clouds[1].time)


def test_unknown_labels_are_255_and_bad_lengths_refused():
    pts = np.zeros((4, 3), np.float32)
    _, labels = decode_point_cloud(point_cloud_message(pts, None, 0.0))
    assert labels.tolist() == [255] * 4
    with pytest.raises(ValueError, match="4 points but 3 labels"):
        point_cloud_message(pts, np.zeros(3), 0.0)


def test_scene_entities_and_transforms(full_log):
    path, clouds, _ = full_log
    scenes = [m.value for m in iter_log(path, topics=["/perception/scene"])]
    ids = [e.id for e in scenes[0].entities]
    assert "spline/cystic_duct" in ids and "spline/cystic_artery" in ids
    assert {f"target/cystic_duct/{i}" for i in range(3)} <= set(ids)
    target = next(e for e in scenes[0].entities if e.id == "target/cystic_duct/1")
    assert len(target.spheres) == 1 and len(target.arrows) == 3 and target.frame_id == "world"
    # The z-axis arrow (third) points along T's z axis: an arrow points along its pose's +x.
    q = target.arrows[2].pose.orientation
    R = RotationMatrix(Quaternion(q.w, q.x, q.y, q.z))
    np.testing.assert_allclose(R.col(0), RollPitchYaw(np.pi, 0, 0).ToRotationMatrix().col(2), atol=1e-9)
    plan = next(e for s in scenes for e in s.entities if e.id == "plan/current")
    assert len(plan.lines[0].points) == 21
    assert any(e.id == "clip/0" and len(e.cubes) == 1 for s in scenes for e in s.entities)
    tf = next(m.value for m in iter_log(path, topics=["/tf"]))
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "camera")
    np.testing.assert_allclose([tf.translation.x, tf.translation.y, tf.translation.z], clouds[0].X_WC.translation())


def test_json_channels_hold_nan_as_null_and_events(full_log):
    path, _, _ = full_log
    locs = [m.value for m in iter_log(path, topics=["/perception/localization"])]
    assert [t["vessel"] for t in locs[0]["targets"]] == ["cystic_duct"] * 3 + ["cystic_artery"] * 3
    events = [m.value for m in iter_log(path, topics=["/operator/events"])]
    assert events == [{"kind": "approve", "plan_id": "plan-7"}]
    status = [m.value for m in iter_log(path, topics=["/status/controller"])][0]
    assert status == {"stage": "controller", "phase": "hold", "rcm_error_m": 1e-4}
    with McapLog(path.parent / "nan.mcap") as mlog:
        mlog.write_json("/x", {"p": np.array([np.nan, 1.0])}, 0.0)
    assert [m.value for m in iter_log(path.parent / "nan.mcap")] == [{"p": [None, 1.0]}]


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="compression"):
        McapLog(tmp_path / "a.mcap", compression="gzip")
    with McapLog(tmp_path / "b.mcap") as mlog:
        with pytest.raises(ValueError, match="non-negative"):
            mlog.log_status(-1.0, "gate", "x")
        mlog.log_status(0.0, "gate", "x")
        with pytest.raises(ValueError, match="carries lapclip.Status"):
            mlog.write_json("/status/gate", {}, 0.0, schema_name="lapclip.Other")
    with pytest.raises(RuntimeError, match="closed"):
        mlog.log_status(0.0, "gate", "y")
    with pytest.raises(ValueError, match="not an MCAP"):
        (tmp_path / "c.mcap").write_bytes(b"definitely not mcap")
        list(iter_log(tmp_path / "c.mcap"))


_WRITER = textwrap.dedent("""
    import os, sys
    import numpy as np
    from lapclip.systems.logger.fixtures import make_cloud
    from lapclip.systems.logger.mcap_log import McapLog
    path = sys.argv[1]
    mlog = McapLog(path, chunk_size=65536, flush_interval_s=0)  # only full chunks reach the file
    size, i = os.path.getsize(path), 0
    while True:
        mlog.log_cloud(0.01 * i, make_cloud(i, n=2000))
        i += 1
        if os.path.getsize(path) != size:  # a chunk was written: at least the first 2i - 1 messages are on disk
            size = os.path.getsize(path)
            print(2 * i - 1, flush=True)
""")


def test_sigkilled_writer_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        on_disk = 0
        deadline = time.monotonic() + 60
        while on_disk < 20 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line, "writer died"
            on_disk = int(line)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL and on_disk >= 20
    # mcap's own non-seeking reader reads every complete chunk, then meets the cut (no summary, no footer):
    # EndOfFile, or struct.error when the cut falls inside a record's opcode/length.
    n = 0
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
        with pytest.raises((EndOfFile, struct.error)):
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                n += 1
    assert n >= on_disk
    # iter_log does the same and reports the truncation instead of raising.
    result = LogReadResult()
    msgs = list(iter_log(path, result=result))
    assert result.truncated and len(msgs) == n
    assert [m.sequence for m in msgs if m.topic == "/camera/points"] == list(range(n // 2 + n % 2))
    # `lapclip repair-log` rewrites it as a complete file that the indexed reader opens.
    from lapclip.systems.logger.mcap_log import repair_log
    with open(path, "rb") as f:
        with pytest.raises(Exception):
            make_reader(f).get_summary().statistics    # no summary before the repair
    info = repair_log(path)
    assert info["truncated"] and info["messages"] == n
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == n
    assert [m.sequence for m in iter_log(path) if m.topic == "/camera/points"] == list(range(n // 2 + n % 2))


_INTERRUPTED = textwrap.dedent("""
    import signal, sys, time
    signal.signal(signal.SIGINT, signal.default_int_handler)  # even when started with SIGINT ignored (nohup &)
    from lapclip.systems.logger.mcap_log import McapLog
    mlog = McapLog(sys.argv[1])
    for i in range(10):
        mlog.log_status(0.1 * i, "gate", f"step {i}")
    print("ready", flush=True)
    while True:  # the run is stopped by Ctrl-C here; close() runs at interpreter exit
        time.sleep(0.01)
""")


def test_ctrl_c_closes_the_log_with_its_summary(tmp_path):
    path = tmp_path / "interrupted.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _INTERRUPTED, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
    assert proc.returncode != 0  # KeyboardInterrupt
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == 10
