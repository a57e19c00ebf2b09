"""MCAP episode logs written with Foxglove's SDK: Foxglove's schemas and typed JSON schemas, round
trips through the ``mcap`` reader, wall-clock times, the arm's geometry and motion against MuJoCo
and the JAX kinematics, the live WebSocket server, durability when the writer is killed, and
input validation."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from jaxreorient import logging_mcap
from jaxreorient.logging_mcap import (
    METRICS_SCHEMA,
    PLAN_SCHEMA,
    TOPICS,
    EpisodeLogger,
    EpisodeMcapWriter,
    JsonDecoderFactory,
    SceneModel,
    hand_path_entity,
    read_messages,
)

K = np.array([[120.0, 0.0, 31.5], [0.0, 118.0, 23.5], [0.0, 0.0, 1.0]])
START_NS = 1_700_000_000_123_456_789  # 2023-11-14T22:13:20.123456789Z: what t_s = 0 stands for


def _image(h: int = 48, w: int = 64) -> np.ndarray:
    """Smooth colour ramps (JPEG-friendly) with distinct channels, so an RGB/BGR swap shows."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 255 // (w - 1), y * 255 // (h - 1), np.full_like(x, 40)], axis=-1).astype(np.uint8)


def _T(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _read_with_mcap(path: Path):
    """(summary, metadata, [(schema, channel, message, decoded)]) through the official indexed reader."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        return summary, metadata, list(reader.iter_decoded_messages(log_time_order=False))


def _write_episode(path: Path, **kwargs) -> list[tuple[str, int]]:
    """A short episode with every message kind; returns the (topic, log_time_ns) written, in order."""
    written = []
    with EpisodeLogger(path, metadata={"object": "drill", "seed": "3"}, start_time_ns=START_NS, **kwargs) as log:
        log.log_camera_calibration(0.0, K, 64, 48)
        written.append(("/camera/calibration", START_NS))
        for i in range(3):
            t = 0.25 * i + 1e-9  # a nanosecond offset checks the rounding to integer ns
            log.log_image(t, _image())
            log.log_transforms(t, {"obj": ("world", _T(np.eye(3), [0.1 * i, 0, 0])), "cam": ("world", np.eye(4))})
            log.log_box(t, "bbox", "obj", np.array([0.2, 0.1, 0.05]))
            log.log_json(t, "/metrics", {"step": i, "err_deg": 1.5 * i})
            ns = START_NS + round(t * 1e9)
            written += [("/camera/image", ns), ("/tf", ns), ("/scene", ns), ("/metrics", ns)]
    return written


# ---------------------------------------------------------------------------------------------
# structure: schemas, topics, encodings, timestamps, counts


def test_file_structure_read_by_mcap_reader(tmp_path):
    path = tmp_path / "ep.mcap"
    written = _write_episode(path)
    summary, metadata, msgs = _read_with_mcap(path)
    with open(path, "rb") as f:
        assert make_reader(f).get_header().library.startswith("foxglove-sdk-python/")  # written by the SDK

    schema_of_topic = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert schema_of_topic == {
        "/camera/calibration": "foxglove.CameraCalibration",
        "/camera/image": "foxglove.CompressedImage",
        "/tf": "foxglove.FrameTransforms",
        "/scene": "foxglove.SceneUpdate",
        "/metrics": "jaxreorient.metrics",
    }
    for c in summary.channels.values():
        schema = summary.schemas[c.schema_id]
        if c.topic == "/metrics":
            assert (c.message_encoding, schema.encoding) == ("json", "jsonschema")
            assert json.loads(schema.data) == {"title": "jaxreorient.metrics", "type": "object"}
        else:
            assert (c.message_encoding, schema.encoding) == ("protobuf", "protobuf")

    assert [(c.topic, m.log_time) for _, c, m, _ in msgs] == written
    assert all(m.publish_time == m.log_time for _, _, m, _ in msgs)
    for _, c, m, decoded in msgs:  # the message's own timestamp matches the record's log time
        stamp = decoded.transforms[0].timestamp if c.topic == "/tf" else (
            decoded.entities[0].timestamp if c.topic == "/scene" else getattr(decoded, "timestamp", None)
        )
        if stamp is not None:
            assert stamp.ToNanoseconds() == m.log_time
    seqs = [m.sequence for _, c, m, _ in msgs if c.topic == "/camera/image"]
    assert seqs == sorted(seqs) and len(set(seqs)) == 3

    stats = summary.statistics
    assert stats.message_count == len(written) == 13
    counts = {summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items()}
    assert counts == {"/camera/calibration": 1, "/camera/image": 3, "/tf": 3, "/scene": 3, "/metrics": 3}
    assert (stats.message_start_time, stats.message_end_time) == (START_NS, START_NS + 500_000_001)
    # one schema per message type or JSON topic, and flush_every=1 gives one chunk per message
    assert stats.schema_count == 5 and stats.chunk_count == 13
    assert metadata == {"jaxreorient.episode_log": {"format_version": "2"}, "episode": {"object": "drill", "seed": "3"}}

    ours = read_messages(path)
    assert not ours.truncated and ours.error is None and ours.metadata == metadata
    assert [(m.topic, m.schema_name, m.log_time_ns) for m in ours] == [
        (c.topic, s.name, m.log_time) for s, c, m, _ in msgs
    ]


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("flush_every", [0, 1, 5])
def test_compression_and_flush_settings_give_the_same_messages(tmp_path, compression, flush_every):
    written = _write_episode(tmp_path / "a.mcap", compression=compression, flush_every=flush_every)
    summary, _, msgs = _read_with_mcap(tmp_path / "a.mcap")
    assert [(c.topic, m.log_time) for _, c, m, _ in msgs] == written
    expected_chunks = {0: 1, 1: 13, 5: 3}[flush_every]  # 13 messages, far below the 1 MiB chunk size
    assert summary.statistics.chunk_count == expected_chunks
    if compression != "none":
        assert {ci.compression for ci in summary.chunk_indexes} == {compression}
    else:
        assert {ci.compression for ci in summary.chunk_indexes} == {""}


def test_timestamps_in_any_order(tmp_path):
    path = tmp_path / "ooo.mcap"
    with EpisodeLogger(path, start_time_ns=START_NS) as log:
        for t in [2.0, 0.5, 1.25, 0.5]:
            log.log_json(t, "/events", {"t": t})
    msgs = read_messages(path)
    assert [m.log_time_ns - START_NS for m in msgs] == [2_000_000_000, 500_000_000, 1_250_000_000, 500_000_000]
    assert [m.message["t"] for m in msgs] == [2.0, 0.5, 1.25, 0.5]
    summary, _, _ = _read_with_mcap(path)
    assert (summary.statistics.message_start_time, summary.statistics.message_end_time) == (
        START_NS + 500_000_000, START_NS + 2_000_000_000)


def test_default_times_are_wall_clock(tmp_path):
    """Not 1970: by default t_s = 0 is the moment the logger was made."""
    before = time.time_ns()
    with EpisodeLogger(tmp_path / "now.mcap") as log:
        after = time.time_ns()
        assert before <= log.start_time_ns <= after
        log.log_transforms(1.5, {"obj": ("world", np.eye(4))})
    (msg,) = read_messages(tmp_path / "now.mcap")
    assert msg.log_time_ns == log.start_time_ns + 1_500_000_000
    assert msg.message.transforms[0].timestamp.ToNanoseconds() == msg.log_time_ns
    assert time.gmtime(msg.log_time_ns / 1e9).tm_year >= 2024


# ---------------------------------------------------------------------------------------------
# content round trips


@pytest.mark.parametrize("layout", ["contiguous", "flipped_view"])
@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_image_round_trip(tmp_path, fmt, layout):
    rgb = _image(48, 64)
    if layout == "flipped_view":
        rgb = rgb[:, ::-1]  # a non-contiguous view, as slicing a rendered frame gives
    with EpisodeLogger(tmp_path / "img.mcap") as log:
        log.log_image(0.1, rgb, format=fmt, frame_id="cam_optical", topic="/cam0/image")
    (msg,) = read_messages(tmp_path / "img.mcap")
    assert (msg.topic, msg.schema_name) == ("/cam0/image", "foxglove.CompressedImage")
    assert (msg.message.format, msg.message.frame_id) == (fmt, "cam_optical")
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(msg.message.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert back.shape == rgb.shape
    err = np.abs(back.astype(int) - rgb.astype(int))
    if fmt == "png":
        np.testing.assert_array_equal(back, rgb)
    else:
        assert err.mean() < 2.0 and err.max() < 40


def test_jpeg_quality_changes_the_bytes(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    with EpisodeLogger(tmp_path / "q.mcap") as log:
        log.log_image(0.0, rgb, jpeg_quality=20)
        log.log_image(0.1, rgb, jpeg_quality=95)
    low, high = read_messages(tmp_path / "q.mcap")
    assert len(low.message.data) < len(high.message.data)


def _special_rotations() -> dict[str, np.ndarray]:
    """Rotations where a naive matrix->quaternion formula loses accuracy (angles near pi, identity)."""
    out = {"identity": np.eye(3)}
    for name, axis in [("x", [1, 0, 0]), ("y", [0, 1, 0]), ("z", [0, 0, 1]), ("xy", [1, 1, 0]), ("xyz", [1, -2, 3])]:
        axis = np.asarray(axis, float) / np.linalg.norm(axis)
        for angle in [np.pi, np.pi - 1e-7, 1e-8, 2.0]:
            out[f"{name}_{angle:.9f}"] = Rotation.from_rotvec(angle * axis).as_matrix()
    return out


def _check_transform(tf, T, parent):
    assert tf.parent_frame_id == parent
    q = np.array([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w])
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[3] >= 0.0
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), T[:3, :3], rtol=0, atol=1e-9)
    q_ref = Rotation.from_matrix(T[:3, :3]).as_quat()  # scipy: x, y, z, w
    assert min(np.abs(q - q_ref).max(), np.abs(q + q_ref).max()) < 1e-9
    np.testing.assert_array_equal([tf.translation.x, tf.translation.y, tf.translation.z], T[:3, 3])


def test_transforms_round_trip_against_scipy(tmp_path):
    rng = np.random.default_rng(7)
    rotations = dict(_special_rotations())
    rotations.update({f"random{i}": R for i, R in enumerate(Rotation.random(50, random_state=3).as_matrix())})
    transforms = {child: ("world", _T(R, rng.normal(size=3))) for child, R in rotations.items()}
    transforms["cam"] = ("obj", _T(rotations["random0"], [0.0, 0.0, 0.7]))
    with EpisodeLogger(tmp_path / "tf.mcap", start_time_ns=START_NS) as log:
        log.log_transforms(1.5, transforms, topic="/tf")
    (msg,) = read_messages(tmp_path / "tf.mcap")
    assert msg.schema_name == "foxglove.FrameTransforms"
    assert [tf.child_frame_id for tf in msg.message.transforms] == list(transforms)
    for tf in msg.message.transforms:
        parent, T = transforms[tf.child_frame_id]
        assert tf.timestamp.ToNanoseconds() == START_NS + 1_500_000_000
        _check_transform(tf, T, parent)


def test_transform_series_equals_one_message_per_time(tmp_path):
    rng = np.random.default_rng(2)
    R = Rotation.random(12, random_state=4).as_matrix().reshape(4, 3, 3, 3)
    T = np.zeros((4, 3, 4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, rng.normal(size=(4, 3, 3)), 1.0
    t = np.array([0.1, 0.2, 0.2, 0.35])
    with EpisodeLogger(tmp_path / "series.mcap", start_time_ns=START_NS) as log:
        log.log_transform_series(t, "world", ["a", "b", "c"], T)
    msgs = read_messages(tmp_path / "series.mcap")
    assert [(m.topic, m.log_time_ns - START_NS) for m in msgs] == [
        ("/tf/motion", round(ti * 1e9)) for ti in t]
    for i, m in enumerate(msgs):
        assert [tf.child_frame_id for tf in m.message.transforms] == ["a", "b", "c"]
        for k, tf in enumerate(m.message.transforms):
            _check_transform(tf, T[i, k], "world")


def test_nearly_orthonormal_rotation_maps_to_nearest_rotation(tmp_path):
    R = Rotation.from_euler("ZYX", [0.3, -1.2, 2.0]).as_matrix()
    noisy = R + 3e-7 * np.random.default_rng(1).standard_normal((3, 3))  # float32-level error
    with EpisodeLogger(tmp_path / "noisy.mcap") as log:
        log.log_transforms(0.0, {"obj": ("world", _T(noisy, [0.0, 0.0, 0.0]))})
    (msg,) = read_messages(tmp_path / "noisy.mcap")
    rot = msg.message.transforms[0].rotation
    q = np.array([rot.x, rot.y, rot.z, rot.w])
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-6)
    assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[3] >= 0.0


def test_camera_calibration(tmp_path):
    with EpisodeLogger(tmp_path / "cal.mcap") as log:
        log.log_camera_calibration(0.0, K, 64, 48, frame_id="cam")
        log.log_camera_calibration(0.0, K, 64, 48, D=np.array([0.1, -0.05, 1e-3, 2e-3, 0.0]))
    (plain, distorted) = read_messages(tmp_path / "cal.mcap")
    cal = plain.message
    assert plain.schema_name == "foxglove.CameraCalibration"
    assert (cal.width, cal.height, cal.frame_id, cal.distortion_model) == (64, 48, "cam", "plumb_bob")
    np.testing.assert_array_equal(np.reshape(cal.K, (3, 3)), K)
    np.testing.assert_array_equal(np.reshape(cal.R, (3, 3)), np.eye(3))
    np.testing.assert_array_equal(np.reshape(cal.P, (3, 4)), np.hstack([K, np.zeros((3, 1))]))
    np.testing.assert_array_equal(cal.D, np.zeros(5))
    np.testing.assert_array_equal(distorted.message.D, [0.1, -0.05, 1e-3, 2e-3, 0.0])


def test_joint_states(tmp_path):
    names = ["joint1", "joint2", "finger"]
    with EpisodeLogger(tmp_path / "js.mcap", start_time_ns=START_NS) as log:
        log.log_joint_states(0.5, names, [0.25, -1.5, 0.04])
    (msg,) = read_messages(tmp_path / "js.mcap")
    assert (msg.topic, msg.schema_name) == ("/arm/joint_states", "foxglove.JointStates")
    assert [(j.name, j.position) for j in msg.message.joints] == list(zip(names, [0.25, -1.5, 0.04]))
    assert msg.message.timestamp.ToNanoseconds() == msg.log_time_ns == START_NS + 500_000_000


@pytest.mark.parametrize("given_pose", [False, True])
def test_box(tmp_path, given_pose):
    size = np.array([0.3, 0.12, 0.05])
    R = Rotation.from_euler("ZYX", [0.4, 0.1, -0.2]).as_matrix()
    T_centre = _T(R, [0.5, -0.2, 0.1])
    with EpisodeLogger(tmp_path / "box.mcap", start_time_ns=START_NS) as log:
        log.log_box(2.0, "drill_bbox", "obj", size, T_frame_boxcentre=T_centre if given_pose else None, rgba=(0, 0.5, 1, 0.3))
    (msg,) = read_messages(tmp_path / "box.mcap")
    assert (msg.topic, msg.schema_name) == ("/scene", "foxglove.SceneUpdate")
    (entity,) = msg.message.entities
    assert (entity.id, entity.frame_id, entity.frame_locked) == ("drill_bbox", "obj", True)
    assert entity.timestamp.ToNanoseconds() == START_NS + 2_000_000_000 and entity.lifetime.ToNanoseconds() == 0
    (cube,) = entity.cubes
    np.testing.assert_array_equal([cube.size.x, cube.size.y, cube.size.z], size)
    np.testing.assert_allclose([cube.color.r, cube.color.g, cube.color.b, cube.color.a], [0, 0.5, 1, 0.3])
    p = [cube.pose.position.x, cube.pose.position.y, cube.pose.position.z]
    o = cube.pose.orientation
    R_got = Rotation.from_quat([o.x, o.y, o.z, o.w]).as_matrix()
    if given_pose:
        np.testing.assert_allclose(p, T_centre[:3, 3], atol=1e-12)
        np.testing.assert_allclose(R_got, R, atol=1e-9)
    else:  # the box [0, size]^3 in the object frame is centred at size / 2
        np.testing.assert_allclose(p, size / 2, atol=1e-12)
        np.testing.assert_allclose(R_got, np.eye(3), atol=1e-12)


@dataclasses.dataclass(frozen=True)
class _Step:
    axis: str
    angle_rad: float
    ok: np.bool_


def test_json_round_trip_and_conversions(tmp_path):
    payload = {
        "plan": [_Step("yaw", np.float32(0.5), np.bool_(True)), _Step("roll", float("nan"), np.bool_(False))],
        "A_rad": np.array([0.1, np.nan, np.inf]),
        "counts": np.arange(3, dtype=np.int64),
        "mask": np.array([[True, False]]),
        "scalar": np.float64(2.5),
        "n": np.int32(7),
        "nested": {"t": (1, 2.0, None, "s"), "neg_inf": -math.inf},
        "empty": [],
    }
    expected = {
        "plan": [{"axis": "yaw", "angle_rad": 0.5, "ok": True}, {"axis": "roll", "angle_rad": None, "ok": False}],
        "A_rad": [0.1, None, None],
        "counts": [0, 1, 2],
        "mask": [[True, False]],
        "scalar": 2.5,
        "n": 7,
        "nested": {"t": [1, 2.0, None, "s"], "neg_inf": None},
        "empty": [],
    }
    typed = {"title": "my.Result", "type": "object", "properties": {"success": {"type": "boolean"}},
             "required": ["success"]}
    with EpisodeLogger(tmp_path / "j.mcap") as log:
        log.log_json(0.0, "/plan", payload)
        log.log_json(0.5, "/plan", {"second": 1})
        log.log_json(0.5, "/result/final", {"success": True}, schema=typed)
    msgs = read_messages(tmp_path / "j.mcap")
    assert [(m.topic, m.schema_name) for m in msgs] == [
        ("/plan", "jaxreorient.plan"),
        ("/plan", "jaxreorient.plan"),
        ("/result/final", "my.Result"),
    ]
    assert msgs[0].message == expected and msgs[1].message == {"second": 1}
    assert json.loads(msgs.schemas["/result/final"][2]) == typed  # the schema as given
    summary, _, raw = _read_with_mcap(tmp_path / "j.mcap")
    assert summary.statistics.schema_count == 2  # one schema per topic, not per message
    assert b"NaN" not in raw[0][2].data and b"Infinity" not in raw[0][2].data  # strict JSON


# ---------------------------------------------------------------------------------------------
# durability


def test_messages_are_on_disk_before_close(tmp_path):
    path = tmp_path / "open.mcap"
    log = EpisodeLogger(path)
    log.log_image(0.0, _image())
    log.log_json(0.1, "/m", {"a": 1})
    partial = read_messages(path)  # the writer is still open
    assert partial.truncated and [m.topic for m in partial] == ["/camera/image", "/m"]
    log.close()
    assert not read_messages(path).truncated


_KILLED_WRITER = textwrap.dedent(
    """
    import importlib.util, os, signal, sys
    import numpy as np
    spec = importlib.util.spec_from_file_location("logging_mcap", sys.argv[1])
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    log = mod.EpisodeLogger(sys.argv[2], metadata={"run": "killed"}, flush_every=int(sys.argv[3]),
                            start_time_ns=10**18)
    rgb = np.zeros((24, 32, 3), np.uint8)
    for i in range(int(sys.argv[4])):
        t = 0.1 * i
        if i % 3 == 0:
            log.log_image(t, rgb + i, format="png")
        elif i % 3 == 1:
            log.log_transforms(t, {"obj": ("world", np.eye(4))})
        else:
            log.log_json(t, "/metrics", {"i": i})
    os.kill(os.getpid(), signal.SIGKILL)  # midway: no close(), no summary, no footer
    """
)


@pytest.mark.parametrize("flush_every", [1, 4])
def test_killed_episode_is_readable_up_to_the_last_flush(tmp_path, flush_every):
    path, n = tmp_path / "killed.mcap", 10
    proc = subprocess.run(
        [sys.executable, "-c", _KILLED_WRITER, logging_mcap.__file__, str(path), str(flush_every), str(n)],
        capture_output=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    msgs = read_messages(path)
    assert msgs.truncated and msgs.error
    assert msgs.metadata["episode"] == {"run": "killed"}
    flushed = n // flush_every * flush_every
    assert flushed <= len(msgs) <= n
    topics = ["/camera/image", "/tf", "/metrics"]
    assert [(m.topic, m.log_time_ns) for m in msgs] == [
        (topics[i % 3], 10**18 + round(0.1 * i * 1e9)) for i in range(len(msgs))]
    img = cv2.imdecode(np.frombuffer(msgs[3].message.data, np.uint8), cv2.IMREAD_COLOR)
    assert np.all(img == 3)
    assert msgs[2].message == {"i": 2} and msgs[1].message.transforms[0].child_frame_id == "obj"
    with open(path, "rb") as f, pytest.raises(Exception):  # why read_messages exists
        list(make_reader(f).iter_messages())


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_truncated_anywhere_gives_a_prefix(tmp_path, compression):
    full_path = tmp_path / "full.mcap"
    _write_episode(full_path, compression=compression)
    data = full_path.read_bytes()
    full = [(m.topic, m.log_time_ns, str(m.message)) for m in read_messages(full_path)]
    cut_path = tmp_path / "cut.mcap"
    previous = 0
    for cut in sorted(set(range(0, len(data), max(1, len(data) // 150))) | {len(data) - 1, len(data) - 8}):
        cut_path.write_bytes(data[:cut])
        got = read_messages(cut_path)
        assert got.truncated, cut
        got = [(m.topic, m.log_time_ns, str(m.message)) for m in got]
        assert got == full[: len(got)] and len(got) >= previous, cut
        previous = len(got)
    assert previous == len(full)  # cutting only the summary/footer loses no message


def test_not_an_mcap_file(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"definitely not an mcap file")
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_messages(tmp_path / "x.mcap")


# ---------------------------------------------------------------------------------------------
# validation


def _reflection():
    T = np.eye(4)
    T[0, 0] = -1.0
    return T


def _scaled():
    T = np.eye(4)
    T[:3, :3] *= 1.01
    return T


def _bottom_row():
    T = np.eye(4)
    T[3, 0] = 0.5
    return T


def _nan_translation():
    T = np.eye(4)
    T[1, 3] = np.nan
    return T


_BAD_CALLS = {
    "image_2d": (lambda log: log.log_image(0.0, np.zeros((4, 4), np.uint8)), "(H, W, 3) uint8"),
    "image_rgba": (lambda log: log.log_image(0.0, np.zeros((4, 4, 4), np.uint8)), "(H, W, 3) uint8"),
    "image_float": (lambda log: log.log_image(0.0, np.zeros((4, 4, 3), np.float32)), "dtype float32"),
    "image_empty": (lambda log: log.log_image(0.0, np.zeros((0, 4, 3), np.uint8)), "shape"),
    "image_format": (lambda log: log.log_image(0.0, _image(), format="bmp"), "format"),
    "jpeg_quality": (lambda log: log.log_image(0.0, _image(), jpeg_quality=101), "jpeg_quality"),
    "t_nan": (lambda log: log.log_json(float("nan"), "/m", {}), "t_s must be finite and >= 0 seconds, got nan"),
    "t_inf": (lambda log: log.log_json(math.inf, "/m", {}), "t_s must be finite and >= 0 seconds, got inf"),
    "t_negative": (lambda log: log.log_json(-0.1, "/m", {}), "t_s must be finite and >= 0 seconds, got -0.1"),
    "t_string": (lambda log: log.log_json("1.0", "/m", {}), "t_s must be a real scalar in seconds, got '1.0'"),
    "t_array": (lambda log: log.log_json(np.zeros(2), "/m", {}), "real scalar"),
    "t_too_late": (lambda log: log.log_json(1e12, "/m", {}), "t_s must be at most"),
    "tf_reflection": (lambda log: log.log_transforms(0.0, {"a": ("w", _reflection())}), "det"),
    "tf_scaled": (lambda log: log.log_transforms(0.0, {"a": ("w", _scaled())}), "T_w_a[:3, :3] is not a rotation"),
    "tf_bottom_row": (lambda log: log.log_transforms(0.0, {"a": ("w", _bottom_row())}), "T_w_a is not rigid"),
    "tf_nan": (lambda log: log.log_transforms(0.0, {"a": ("w", _nan_translation())}), "T_w_a contains NaN"),
    "tf_shape": (lambda log: log.log_transforms(0.0, {"a": ("w", np.eye(4)[:3])}), "shape"),
    "tf_self_parent": (lambda log: log.log_transforms(0.0, {"a": ("a", np.eye(4))}), "own parent"),
    "tf_empty": (lambda log: log.log_transforms(0.0, {}), "non-empty"),
    "tf_not_tuple": (lambda log: log.log_transforms(0.0, {"a": np.eye(4)}), "tuple"),
    "tf_empty_frame": (lambda log: log.log_transforms(0.0, {"a": ("", np.eye(4))}), "non-empty string"),
    "series_shape": (lambda log: log.log_transform_series([0.0, 0.1], "w", ["a"], np.tile(np.eye(4), (2, 2, 1, 1))),
                     "T_parent_children must have shape (2, 1, 4, 4), got (2, 2, 4, 4)"),
    "series_nan": (lambda log: log.log_transform_series([0.0], "w", ["a"], _nan_translation()[None, None]),
                   "T_w_children contains NaN or inf at index [0, 0]"),
    "series_time": (lambda log: log.log_transform_series([np.nan], "w", ["a"], np.eye(4)[None, None]), "finite"),
    "series_self": (lambda log: log.log_transform_series([0.0], "w", ["w"], np.eye(4)[None, None]), "own parent"),
    "joints_mismatch": (lambda log: log.log_joint_states(0.0, ["a", "b"], [0.1]),
                        "positions must have shape (2,), got (1,)"),
    "joints_nan": (lambda log: log.log_joint_states(0.0, ["a"], [np.nan]), "positions must be finite, got [nan]"),
    "joints_names": (lambda log: log.log_joint_states(0.0, [], []), "names must be a non-empty list of joint names"),
    "entities_empty": (lambda log: log.log_entities(0.0, []), "entities must be a non-empty list"),
    "entities_no_frame": (lambda log: log.log_entities(0.0, [{"id": "x"}]), "frame_id of entity 'x'"),
    "entities_field": (lambda log: log.log_entities(0.0, [{"id": "x", "frame_id": "w", "colour": 1}]),
                       "entities must hold foxglove.messages.SceneEntity fields"),
    "entities_stamped": (lambda log: log.log_entities(0.0, [{"id": "x", "frame_id": "w", "timestamp": None}]),
                         "leave its timestamp out"),
    "box_size": (lambda log: log.log_box(0.0, "b", "obj", np.array([0.1, -0.1, 0.1])), "positive"),
    "box_nan": (lambda log: log.log_box(0.0, "b", "obj", np.array([0.1, np.nan, 0.1])), "finite"),
    "box_pose": (lambda log: log.log_box(0.0, "b", "obj", np.ones(3), T_frame_boxcentre=_scaled()),
                 "T_frame_boxcentre[:3, :3] is not a rotation"),
    "box_rgba": (lambda log: log.log_box(0.0, "b", "obj", np.ones(3), rgba=(1, 1, 1, 2)), "rgba"),
    "calib_K": (lambda log: log.log_camera_calibration(0.0, np.eye(3) * 2, 64, 48), "fx, fy > 0"),
    "calib_width": (lambda log: log.log_camera_calibration(0.0, K, 0, 48), "width"),
    "calib_float_height": (lambda log: log.log_camera_calibration(0.0, K, 64, 48.0), "height"),
    "json_not_dict": (lambda log: log.log_json(0.0, "/m", [1, 2]), "dict"),
    "json_key": (lambda log: log.log_json(0.0, "/m", {1: "a"}), "keys must be strings"),
    "json_object": (lambda log: log.log_json(0.0, "/m", {"x": {"y": object()}}), "payload.x.y"),
    "json_complex": (lambda log: log.log_json(0.0, "/m", {"z": np.complex128(1j)}), "complex"),
    "json_schema_not_object": (lambda log: log.log_json(0.0, "/n", {}, schema={"type": "array"}),
                               "schema must be a JSON schema of an object"),
    "json_schema_untitled": (lambda log: log.log_json(0.0, "/n", {}, schema={"type": "object"}),
                             "schema['title'] (or schema_name) must be a non-empty string"),
    "topic_type_clash": (lambda log: log.log_image(0.0, _image(), topic="/tf"), "foxglove.FrameTransforms"),
    "json_schema_clash": (lambda log: log.log_json(0.0, "/m", {}, schema_name="other.Name"), "jaxreorient.m"),
    "json_on_proto_topic": (lambda log: log.log_json(0.0, "/tf", {}), "foxglove.FrameTransforms"),
    "empty_topic": (lambda log: log.log_json(0.0, "", {}), "topic"),
}


@pytest.mark.parametrize("name", list(_BAD_CALLS))
def test_bad_input_raises_and_writes_nothing(tmp_path, name):
    call, match = _BAD_CALLS[name]
    path = tmp_path / "bad.mcap"
    with EpisodeLogger(path) as log:
        log.log_transforms(0.0, {"obj": ("world", np.eye(4))})
        log.log_json(0.0, "/m", {"ok": 1})
        with pytest.raises(ValueError, match=re.escape(match)):
            call(log)
    assert [m.topic for m in read_messages(path)] == ["/tf", "/m"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"metadata": {"a": 1}}, "metadata"),
        ({"flush_every": -1}, "flush_every"),
        ({"chunk_size": 1.5}, "chunk_size"),
        ({"chunk_size": 0}, "chunk_size must be an int >= 1 (bytes), got 0"),
        ({"compression": "gzip"}, "compression"),
        ({"start_time_ns": -1}, "start_time_ns must be an int of nanoseconds since the Unix epoch, got -1"),
        ({"start_time_ns": 1.5e18}, "start_time_ns"),
        ({"live_port": 70000}, "live_port must be a port number in 0..65535 or None, got 70000"),
    ],
)
def test_bad_constructor_arguments(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=re.escape(match)):
        EpisodeLogger(tmp_path / "c.mcap", **kwargs)
    assert not (tmp_path / "c.mcap").exists()


def test_a_directory_is_not_a_log_file(tmp_path):
    with pytest.raises(ValueError, match=re.escape(f"path {str(tmp_path)!r} is a directory; an episode log is a file")):
        EpisodeLogger(tmp_path)


def test_write_after_close_and_close_on_exception(tmp_path):
    path = tmp_path / "exc.mcap"
    with pytest.raises(RuntimeError, match="episode failed"):
        with EpisodeLogger(path) as log:
            log.log_json(0.0, "/m", {"a": 1})
            raise RuntimeError("episode failed")
    assert log.closed and log.path == path
    msgs = read_messages(path)
    assert not msgs.truncated and len(msgs) == 1  # finished with summary and footer
    assert _read_with_mcap(path)[0].statistics.message_count == 1
    for call in (
        lambda: log.log_json(1.0, "/m", {}),
        lambda: log.log_image(1.0, _image()),
        lambda: log.log_transforms(1.0, {"a": ("w", np.eye(4))}),
        lambda: log.log_box(1.0, "b", "obj", np.ones(3)),
        lambda: log.log_camera_calibration(1.0, K, 64, 48),
        lambda: log.log_joint_states(1.0, ["a"], [0.0]),
        log.flush,
    ):
        with pytest.raises(ValueError, match="closed"):
            call()
    log.close()  # idempotent
    assert len(read_messages(path)) == 1


# ---------------------------------------------------------------------------------------------
# the scene's geometry and the arm's kinematics


@pytest.fixture(scope="module")
def arm_scene():
    from sim.arm import BASE_BODY, arm_mjcf

    return SceneModel(arm_mjcf(), BASE_BODY)


def test_scene_model_link_poses_match_mujoco_and_the_jax_kinematics(arm_scene):
    """The log's link frames for random joint values: MuJoCo's own xpos/xmat after mj_forward on a
    separate MjData, and the end-effector site through jaxreorient.kinematics (a different FK)."""
    import mujoco

    from sim.arm import BASE_BODY, EE_SITE, PANDA_LIMITS, arm_mjcf, default_arm

    scene = arm_scene
    assert scene.joint_names == (*[f"joint{i}" for i in range(1, 8)], "finger_left", "finger_right")
    assert scene.link_names == ("link0", *[f"link{i}" for i in range(1, 8)], "hand", "finger_left", "finger_right")
    assert scene.link_frames[0] == "arm/link0"
    rng = np.random.default_rng(3)
    q7 = rng.uniform(PANDA_LIMITS[:, 0], PANDA_LIMITS[:, 1], (5, 7))
    q = np.concatenate([q7, rng.uniform(0, 0.04, (5, 2))], axis=1)
    T = scene.link_poses(q)
    assert T.shape == (5, 11, 4, 4)
    model = mujoco.MjModel.from_xml_string(arm_mjcf())
    data = mujoco.MjData(model)
    for i in range(5):
        for name, value in zip(scene.joint_names, q[i]):
            data.qpos[model.jnt_qposadr[model.joint(name).id]] = value
        mujoco.mj_forward(model, data)
        for k, name in enumerate(scene.link_names):
            b = model.body(name).id
            np.testing.assert_allclose(T[i, k, :3, 3], data.xpos[b], atol=1e-12)
            np.testing.assert_allclose(T[i, k, :3, :3], data.xmat[b].reshape(3, 3), atol=1e-12)
    # The hand frame and the ee site (fixed in the hand) against the JAX forward kinematics.
    site = model.site(EE_SITE).id
    T_hand_ee = np.eye(4)
    T_hand_ee[:3, :3] = Rotation.from_quat(model.site_quat[site][[1, 2, 3, 0]]).as_matrix()
    T_hand_ee[:3, 3] = model.site_pos[site]
    T_ee = T[:, scene.link_names.index("hand")] @ T_hand_ee
    T_ee_jax = np.asarray(default_arm().fk(q7), np.float64)
    np.testing.assert_allclose(T_ee, T_ee_jax, atol=2e-5)  # float32 in JAX's default precision
    # Joints given by name, in any order; the rest keep their reference values.
    T_named = scene.link_poses(q[:, [1, 0]], ["joint2", "joint1"])
    q_ref = np.tile(scene.q_default, (5, 1))
    q_ref[:, :2] = q[:, :2]
    np.testing.assert_allclose(T_named, scene.link_poses(q_ref), atol=1e-12)
    assert BASE_BODY == "link0"


def test_scene_model_entities_are_the_geoms(tmp_path):
    """Every drawable geom becomes a primitive of its body's entity with MuJoCo's sizes: a plane a
    thin box, a capsule a cylinder and two spheres, a mesh its triangles."""
    xml = """<mujoco><asset><mesh name="tet" vertex="0 0 0  0.1 0 0  0 0.1 0  0 0 0.1"/></asset>
    <worldbody>
      <geom name="floor" type="plane" size="0.9 0.8 0.05" rgba="0.5 0.4 0.3 1"/>
      <geom type="box" pos="0 0 -0.03" size="0.9 0.8 0.03"/>
      <body name="base" pos="0.1 0 0">
        <geom type="cylinder" size="0.05 0.02" rgba="0 0 1 1"/>
        <body name="link" pos="0 0 0.2">
          <joint name="j" type="hinge" axis="0 0 1"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.3" size="0.04"/>
          <geom type="sphere" size="0.03" pos="0 0 0.3" rgba="1 0 0 0"/>
        </body>
      </body>
      <body name="thing" pos="0.5 0 0.1"><freejoint/><geom type="mesh" mesh="tet"/></body>
    </worldbody></mujoco>"""
    path = tmp_path / "scene.xml"
    path.write_text(xml)
    scene = SceneModel(str(path), "base", object_body="thing")
    ents = {e["id"]: e for e in scene.entities()}
    assert list(ents) == ["scene/static", "arm/base", "arm/link", "object/geometry"]
    assert ents["scene/static"]["frame_id"] == "world" and ents["object/geometry"]["frame_id"] == "object_true"
    assert ents["arm/link"]["frame_id"] == "arm/link" and ents["arm/link"]["frame_locked"]
    assert len(ents["scene/static"]["cubes"]) == 2
    assert len(ents["arm/link"]["cylinders"]) == 1 and len(ents["arm/link"]["spheres"]) == 2  # the invisible sphere left out
    with EpisodeLogger(tmp_path / "model.mcap") as log:
        log.log_entities(0.0, scene.entities(), topic="/scene/model")
    (msg,) = read_messages(tmp_path / "model.mcap")
    got = {e.id: e for e in msg.message.entities}
    floor, apron = got["scene/static"].cubes
    assert (floor.size.x, floor.size.y) == pytest.approx((1.8, 1.6)) and floor.size.z < 0.01
    assert floor.pose.position.z + floor.size.z / 2 == pytest.approx(0.0)  # its top is the plane
    assert (apron.size.x, apron.size.y, apron.size.z) == pytest.approx((1.8, 1.6, 0.06))
    assert (floor.color.r, floor.color.g, floor.color.b) == pytest.approx((0.5, 0.4, 0.3))
    (cyl,) = got["arm/base"].cylinders
    assert (cyl.size.x, cyl.size.z, cyl.bottom_scale, cyl.top_scale) == pytest.approx((0.1, 0.04, 1.0, 1.0))
    (caps,) = got["arm/link"].cylinders
    assert (caps.size.x, caps.size.z) == pytest.approx((0.08, 0.3))
    assert sorted(s.pose.position.z for s in got["arm/link"].spheres) == pytest.approx([0.0, 0.3])
    (tri,) = got["object/geometry"].triangles
    assert len(tri.points) == 3 * 4  # a tetrahedron's four faces
    assert scene.joint_names == ("j",) and scene.link_names == ("base", "link")


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda s: s.link_poses(np.zeros(3)), "q must have shape (..., 9) for joints"),
        (lambda s: s.link_poses(np.full(9, np.nan)), "q contains NaN or inf"),
        (lambda s: s.link_poses(np.zeros(1), ["elbow"]), "joint_names ['elbow'] are not joints of the arm"),
    ],
)
def test_scene_model_refuses_bad_joints(arm_scene, call, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        call(arm_scene)


def test_scene_model_refuses_bad_models():
    from sim.arm import arm_mjcf

    with pytest.raises(ValueError, match=re.escape("arm_base_body 'base' is not a body of the model")):
        SceneModel(arm_mjcf(), "base")
    with pytest.raises(ValueError, match=re.escape("object_body 'cup' is not a body of the model")):
        SceneModel(arm_mjcf(), "link0", object_body="cup")
    with pytest.raises(ValueError, match="model does not compile as MJCF"):
        SceneModel("<mujoco><worldbody><geom type='nonsense'/></worldbody></mujoco>", "world")
    with pytest.raises(ValueError, match="model must be an MjModel"):
        SceneModel(3, "world")


def test_hand_path_entity_round_trip(tmp_path):
    rng = np.random.default_rng(8)
    T = np.stack([_T(R, rng.normal(size=3)) for R in Rotation.random(4, random_state=1).as_matrix()])
    phases = ["pregrasp", "grasp", "lift", "place"]
    with EpisodeLogger(tmp_path / "path.mcap") as log:
        log.log_entities(0.0, [hand_path_entity(T, phases)], topic="/plan/path")
    (msg,) = read_messages(tmp_path / "path.mcap")
    (e,) = msg.message.entities
    assert (e.id, e.frame_id) == ("plan/hand_path", "world")
    (line,) = e.lines
    np.testing.assert_allclose([[p.x, p.y, p.z] for p in line.points], T[:, :3, 3])
    assert [t.text for t in e.texts] == phases and len(e.spheres) == 4
    (arrow,) = e.arrows  # along the approach (the hand's y axis), ending at the grasp
    o = arrow.pose.orientation
    x_axis = Rotation.from_quat([o.x, o.y, o.z, o.w]).as_matrix()[:, 0]
    np.testing.assert_allclose(x_axis, T[1, :3, 1], atol=1e-9)
    tip = np.array([arrow.pose.position.x, arrow.pose.position.y, arrow.pose.position.z]) + 0.08 * x_axis
    np.testing.assert_allclose(tip, T[1, :3, 3], atol=1e-9)
    with pytest.raises(ValueError, match=re.escape("phases must be 4 strings, one per waypoint")):
        hand_path_entity(T, phases[:3])
    with pytest.raises(ValueError, match="T_world_ee contains NaN or inf"):
        hand_path_entity(np.full((1, 4, 4), np.nan), ["a"])


# ---------------------------------------------------------------------------------------------
# the episode loop's logger


def _spec():
    from jaxreorient.spec import ObjectSpec

    return ObjectSpec(name="box", bbox_size=np.array([0.2, 0.1, 0.05]), T_obj_grasp=_T(np.eye(3), [0.1, 0.0, 0.05]),
                      standing_axes_obj=np.array([[0.0, 0.0, 1.0]]), standing_names=("upright",),
                      T_world_obj_nominal=np.eye(4))


def _step(step: int, t_s: float, *, found: bool, plan=None, execution=None, timings=None):
    from jaxreorient.loop import StepRecord

    R = Rotation.from_euler("ZYX", [0.1 * step, 0.0, 0.0]).as_matrix()
    est = _T(R.astype(np.float32).astype(np.float64), [0.5, 0.0, 0.0]) if found else None  # float32-level
    if execution is None:
        execution = {"ok": True, "pictures": {"grasp": _image()}, "snapshots": [np.eye(4)]}
    return StepRecord(step=step, t_s=t_s, found=found, status="OK" if found else "TOO_FEW_CORRESPONDENCES",
                      T_world_obj_est=est, T_world_obj_true=_T(R, [0.5, 0.0, 0.0]),
                      est_err_deg=0.5 if found else None, goal_err_est_deg=4.0 if found else None,
                      goal_err_true_deg=4.2, A_deg=[0.0, 0.0, 5.7 * step] if found else None, plan=plan,
                      outcome="executed" if plan else "not_found", reason=None if found else "few matches",
                      timings_ms=timings or {"estimate": 12.5, "plan": float("nan")}, execution=execution)


def _frame():
    from jaxreorient.world import Frame

    T_world_cam = _T(Rotation.from_euler("x", 180, degrees=True).as_matrix(), [0.5, 0.0, 1.0])
    return Frame(rgb=_image(), K=K, T_world_cam=T_world_cam, depth=np.ones((48, 64), np.float32))


PLAN = {"axis": "yaw", "angle_deg": -20.0, "level": 0, "grasp_index": 0, "kind": "towards_goal"}


def test_episode_writer_logs_steps_of_the_loop(tmp_path):
    spec, frame = _spec(), _frame()
    path = tmp_path / "episode.mcap"
    with EpisodeMcapWriter(path, spec, metadata={"object": "box"}, start_time_ns=START_NS) as writer:
        assert writer.path == path and not hasattr(writer, "__call__") and writer.live_port is None
        writer.log_step(_step(0, 0.5, found=True, plan=PLAN), frame)
        assert len(read_messages(path)) == 7  # the step is on disk when log_step returns
        writer.log_step(_step(1, 1.25, found=False), frame)
    assert writer.logger.closed
    msgs = read_messages(path)
    assert not msgs.truncated and msgs.metadata["episode"] == {"object": "box"}
    assert msgs.metadata["jaxreorient.episode_log"] == {"format_version": "2"}
    topics = [(m.topic, m.log_time_ns - START_NS) for m in msgs]
    assert topics == [(t, 500_000_000) for t in ("/camera/image", "/camera/calibration", "/tf", "/scene", "/scene",
                                                 "/metrics", "/plan")] + \
                     [(t, 1_250_000_000) for t in ("/camera/image", "/camera/calibration", "/tf", "/scene", "/metrics")]
    by_topic = {}
    for m in msgs:
        by_topic.setdefault(m.topic, []).append(m.message)
    cal = by_topic["/camera/calibration"][0]
    assert (cal.width, cal.height) == (64, 48)  # from the frame's image
    np.testing.assert_array_equal(np.reshape(cal.K, (3, 3)), K)
    tf0 = {tf.child_frame_id: tf for tf in by_topic["/tf"][0].transforms}
    assert {c: tf.parent_frame_id for c, tf in tf0.items()} == {"cam": "world", "object_true": "world",
                                                               "object_est": "world", "grasp": "object_est"}
    g = tf0["grasp"].translation
    assert (g.x, g.y, g.z) == (0.1, 0.0, 0.05)
    tf1 = {tf.child_frame_id for tf in by_topic["/tf"][1].transforms}
    assert tf1 == {"cam", "object_true"}  # nothing estimated in step 1
    assert [e.id for u in by_topic["/scene"] for e in u.entities] == ["bbox_true", "bbox_est", "bbox_true"]
    m0, m1 = by_topic["/metrics"]
    assert m0["step"] == 0 and m0["found"] and m0["A_deg"] == [0.0, 0.0, 0.0] and m0["timings_ms"]["plan"] is None
    assert m0["execution"] == {"ok": True}  # pictures and snapshots stay out of the log
    assert "plan" not in m0 and m1["outcome"] == "not_found" and m1["T_world_obj_est"] is None
    assert by_topic["/plan"] == [PLAN]
    assert (msgs.schemas["/metrics"][:2], msgs.schemas["/plan"][:2]) == (
        ("jaxreorient.StepMetrics", "jsonschema"), ("jaxreorient.Plan", "jsonschema"))
    assert json.loads(msgs.schemas["/metrics"][2]) == METRICS_SCHEMA
    assert json.loads(msgs.schemas["/plan"][2]) == PLAN_SCHEMA
    summary, _, _ = _read_with_mcap(path)  # the file is complete: the official indexed reader reads it too
    assert summary.statistics.message_count == 12


def test_typed_schemas_describe_the_records():
    """Every field of a StepRecord is in the metrics schema (and the logged payloads validate
    against the schemas, with jsonschema)."""
    jsonschema = pytest.importorskip("jsonschema")
    from jaxreorient.loop import StepRecord

    assert {f.name for f in dataclasses.fields(StepRecord)} - {"plan"} == set(METRICS_SCHEMA["properties"])
    jsonschema.Draft202012Validator.check_schema(METRICS_SCHEMA)
    jsonschema.Draft202012Validator.check_schema(PLAN_SCHEMA)
    rec = _step(0, 0.5, found=True, plan=PLAN)
    payload = logging_mcap._to_jsonable({k: v for k, v in rec.to_dict().items() if k not in ("execution", "plan")},
                                        "metrics")
    payload["execution"] = {"ok": True, "reason": None, "slip_deg": 1.5}
    jsonschema.validate(payload, METRICS_SCHEMA)
    jsonschema.validate(PLAN, PLAN_SCHEMA)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**PLAN, "axis": "sideways"}, PLAN_SCHEMA)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**payload, "step": "first"}, METRICS_SCHEMA)


def _execution_report(n: int = 50, span_s: float = 2.0):
    """An execution report as a world gives it: n control steps of 9 joints, the object moving,
    three images, the plan's waypoints."""
    from sim.arm import PANDA_HOME

    t = np.linspace(0.0, span_s, n)
    q = np.zeros((n, 9))
    q[:, :7] = PANDA_HOME + np.outer(np.sin(np.pi * t / span_s), [0.3, 0.2, 0.0, 0.1, 0.0, -0.2, 0.1])
    q[:, 7:] = 0.04 - 0.02 * (t > 1.0)[:, None]
    T_obj = np.tile(np.eye(4), (n, 1, 1))
    T_obj[:, :3, 3] = np.stack([0.5 + 0.1 * t, np.zeros(n), 0.05 * t], -1)
    T_obj[:, :3, :3] = Rotation.from_rotvec(np.outer(t, [0.0, 0.0, 1.0])).as_matrix()
    T_ee = np.tile(np.eye(4), (3, 1, 1))
    T_ee[:, :3, 3] = [[0.5, 0, 0.3], [0.5, 0, 0.1], [0.5, 0, 0.3]]
    return {"ok": True, "reason": None, "sim_seconds": span_s, "snapshots": {}, "pictures": {},
            "trajectory": {"t_s": t, "phase": tuple("grasp" if ti < 1 else "lift" for ti in t),
                           "joint_names": (*[f"joint{i}" for i in range(1, 8)], "finger_left", "finger_right"),
                           "q": q, "T_world_obj": T_obj},
            "images": [{"t_s": ti, "phase": "grasp", "rgb": _image() // (k + 1)} for k, ti in enumerate([0.0, 1.0, 2.0])],
            "waypoints": {"phase": ("pregrasp", "grasp", "lift"), "joint_names": tuple(f"joint{i}" for i in range(1, 8)),
                          "q": q[[0, n // 2, -1], :7], "T_world_ee": T_ee, "T_obj_grasp": _T(np.eye(3), [0.05, 0, 0.02])}}


def test_episode_writer_logs_the_arm_and_the_execution(tmp_path, arm_scene):
    """With a scene model: the geometry once, the arm at every step, and per control step the
    joint states, link frames and the true object, laid onto the execution's wall-clock interval;
    the images of the execution; the plan's hand path; the plan's grasp."""
    from sim.arm import PANDA_HOME

    report = _execution_report()
    timings = {"estimate": 10.0, "plan": 250.0, "execute": 4000.0}  # the execution took 4 s of wall time
    path = tmp_path / "arm.mcap"
    q_start = np.r_[PANDA_HOME, 0.04, 0.04]
    with EpisodeMcapWriter(path, _spec(), scene=arm_scene, q_start=q_start, start_time_ns=START_NS) as writer:
        writer.log_step(_step(0, 0.5, found=True, plan=PLAN, execution=report, timings=timings), _frame())
        writer.log_step(_step(1, 5.0, found=True), _frame())
    msgs = read_messages(path)
    by_topic: dict[str, list] = {}
    for m in msgs:
        by_topic.setdefault(m.topic, []).append(m)
    assert set(by_topic) == set(TOPICS.values())
    assert len(by_topic[TOPICS["model"]]) == 1 and by_topic[TOPICS["model"]][0].log_time_ns == START_NS
    model_ids = [e.id for e in by_topic[TOPICS["model"]][0].message.entities]
    assert model_ids == [f"arm/{n}" for n in arm_scene.link_names]  # an arm alone: no static scene, no object
    # Joint states: every control step, the report's values, inside [0.5 + 0.25, 0.5 + 0.25 + 4] s, linear.
    js = by_topic[TOPICS["joint_states"]]
    traj = report["trajectory"]
    assert len(js) == len(traj["t_s"])
    t_log = np.array([m.log_time_ns - START_NS for m in js]) / 1e9
    np.testing.assert_allclose(t_log, 0.75 + traj["t_s"] * 2.0, atol=1e-9)  # 2 s of the world in 4 s of wall time
    for m, q in zip(js, traj["q"]):
        assert [j.name for j in m.message.joints] == list(traj["joint_names"])
        np.testing.assert_array_equal([j.position for j in m.message.joints], q)
    # Motion frames: the arm at each step's time (first the start pose, then where the execution
    # left it) and per control step, with the true object.
    motion = by_topic[TOPICS["motion_tf"]]
    assert len(motion) == 2 + len(traj["t_s"])
    step_arm = [m for m in motion if m.log_time_ns in (START_NS + 500_000_000, START_NS + 5_000_000_000)]
    assert len(step_arm) == 2
    T_start, T_end = arm_scene.link_poses(q_start), arm_scene.link_poses(traj["q"][-1])
    for m, T_ref in zip(step_arm, (T_start, T_end)):
        assert [tf.child_frame_id for tf in m.message.transforms] == list(arm_scene.link_frames)
        for tf, T in zip(m.message.transforms, T_ref):
            _check_transform(tf, T, "world")
    during = [m for m in motion if m not in step_arm]
    T_links = arm_scene.link_poses(traj["q"])
    for i, m in enumerate(during):
        tfs = m.message.transforms
        assert [tf.child_frame_id for tf in tfs] == [*arm_scene.link_frames, "object_true"]
        _check_transform(tfs[-1], traj["T_world_obj"][i], "world")
        if i % 10 == 0:
            for tf, T in zip(tfs[:-1], T_links[i]):
                _check_transform(tf, T, "world")
    # Images: the detection image of each step and the execution's three, at their times.
    images = by_topic[TOPICS["image"]]
    assert [(m.log_time_ns - START_NS) / 1e9 for m in images] == pytest.approx([0.5, 0.75, 2.75, 4.75, 5.0])
    # The hand path and the plan's grasp.
    (path_msg,) = by_topic[TOPICS["plan_path"]]
    (entity,) = path_msg.message.entities
    np.testing.assert_allclose([[p.x, p.y, p.z] for p in entity.lines[0].points],
                               report["waypoints"]["T_world_ee"][:, :3, 3])
    grasp = {tf.child_frame_id: tf for tf in by_topic[TOPICS["tf"]][0].message.transforms}["grasp"]
    assert (grasp.translation.x, grasp.translation.z) == (0.05, 0.02)
    metrics = by_topic[TOPICS["metrics"]][0].message
    assert metrics["execution"] == {"ok": True, "reason": None, "sim_seconds": 2.0}  # no trajectories in the metrics


def test_episode_writer_rates(tmp_path, arm_scene):
    report = _execution_report(n=201, span_s=2.0)
    with EpisodeMcapWriter(tmp_path / "rates.mcap", _spec(), scene=arm_scene, trajectory_rate_hz=10.0,
                           image_rate_hz=0.6) as writer:
        writer.log_step(_step(0, 0.5, found=True, plan=PLAN, execution=report), _frame())
    msgs = read_messages(tmp_path / "rates.mcap")
    js = [m for m in msgs if m.topic == TOPICS["joint_states"]]
    assert len(js) == 21  # 2 s at 10 Hz, both ends
    assert sum(m.topic == TOPICS["image"] for m in msgs) == 1 + 2  # the detection image, then t = 0 and 2 s


def test_episode_writer_without_timings_uses_the_worlds_seconds(tmp_path, arm_scene):
    report = _execution_report(n=11, span_s=1.0)
    with EpisodeMcapWriter(tmp_path / "plain.mcap", _spec(), scene=arm_scene, start_time_ns=START_NS) as writer:
        writer.log_step(_step(0, 0.5, found=True, plan=PLAN, execution=report, timings={"estimate": 5.0}), _frame())
    js = [m for m in read_messages(tmp_path / "plain.mcap") if m.topic == TOPICS["joint_states"]]
    np.testing.assert_allclose([(m.log_time_ns - START_NS) / 1e9 for m in js], 0.5 + np.linspace(0, 1, 11), atol=1e-9)


@pytest.mark.parametrize(
    "spoil, message",
    [
        (lambda r: r["trajectory"].update(q=r["trajectory"]["q"][:, :3]),
         "execution['trajectory']['q'] must have shape (50, 9), got (50, 3)"),
        (lambda r: r["trajectory"]["q"].__setitem__((3, 2), np.nan), "execution['trajectory']['q'] must be finite"),
        (lambda r: r["trajectory"].update(joint_names="joint1"),
         "execution['trajectory']['joint_names'] must be a list of joint names"),
        (lambda r: r["trajectory"]["T_world_obj"].__setitem__((4, 0, 0), 2.0),
         "execution['trajectory']['T_world_obj'][..., :3, :3] is not a rotation matrix at [4]"),
        (lambda r: r.update(trajectory=[1, 2]), "execution['trajectory'] must be a dict, got list"),
        (lambda r: r.update(images="pictures"), "execution['images'] must be a list of {'t_s', 'phase', 'rgb'} dicts"),
        (lambda r: r["images"][1].update(t_s=-1.0), "execution['images'][1]['t_s'] must be finite and >= 0 seconds"),
        (lambda r: r["waypoints"].update(T_world_ee=np.zeros((3, 4, 4))),
         "execution['waypoints']['T_world_ee'] is not rigid at [0]: its last row is [0.0, 0.0, 0.0, 0.0]"),
        (lambda r: r["waypoints"].update(phase=("a",)), "execution['waypoints']['phase'] must be 3 strings, one per waypoint"),
        (lambda r: r["images"][0].update(rgb=np.zeros((4, 4))),
         "execution['images'][0]['rgb'] must be a (H, W, 3) uint8 image, got shape (4, 4) dtype float64"),
        (lambda r: r["trajectory"].update(t_s=None), "execution['trajectory']['t_s'] must be (N,) finite seconds >= 0"),
    ],
)
def test_episode_writer_refuses_a_bad_report(tmp_path, arm_scene, spoil, message):
    report = _execution_report()
    spoil(report)
    with EpisodeMcapWriter(tmp_path / "bad.mcap", _spec(), scene=arm_scene) as writer:
        writer.log_step(_step(0, 0.25, found=False), _frame())
        n = len(read_messages(tmp_path / "bad.mcap"))
        with pytest.raises(ValueError, match=re.escape(message)):
            writer.log_step(_step(1, 0.5, found=True, plan=PLAN, execution=report), _frame())
    assert len(read_messages(tmp_path / "bad.mcap")) == n  # nothing of the bad step was written


def test_episode_writer_closes_on_exception_and_refuses_bad_frames(tmp_path):
    from jaxreorient.world import Frame

    path = tmp_path / "bad.mcap"
    bad = Frame(rgb=np.zeros((48, 64), np.uint8), K=K, T_world_cam=np.eye(4))
    with pytest.raises(ValueError, match=re.escape("frame.rgb must be a (H, W, 3) uint8 image, got shape (48, 64)")):
        with EpisodeMcapWriter(path, _spec()) as writer:
            writer.log_step(_step(0, 0.0, found=True), bad)
    assert writer.logger.closed and not read_messages(path).truncated


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(scene="panda"), "scene must be a SceneModel or None, got str"),
        (dict(image_rate_hz=0.0), "image_rate_hz must be a positive number of Hz or None, got 0.0"),
        (dict(trajectory_rate_hz=float("nan")), "trajectory_rate_hz must be a positive number of Hz or None, got nan"),
        (dict(q_start=np.zeros(9)), "q_start needs a scene model (the joints it names)"),
        (dict(jpeg_quality=-5), "jpeg_quality must be an int in [0, 100], got -5"),
    ],
)
def test_episode_writer_refuses_bad_settings(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        EpisodeMcapWriter(tmp_path / "w.mcap", _spec(), **kwargs)
    assert not (tmp_path / "w.mcap").exists()


# ---------------------------------------------------------------------------------------------
# the simulated world's report, logged


def test_sim_execution_reports_every_control_step_and_the_log_shows_it(tmp_path):
    """SimWorld.execute with recording on: one sample before the first physics step and one after
    each, the arm's and fingers' joint angles and the object's pose as MuJoCo has them; images at
    the configured rate; the plan's hand path by MuJoCo's kinematics. Logged with the world's
    scene model, the last sample's link frames are the world's bodies where the execution ended."""
    from sim.arm import BASE_BODY, PANDA_HOME
    from sim.scene import CameraConfig, OBJECT_BODY
    from sim.world import SimWorld

    with SimWorld("juice_box", camera=CameraConfig(width=96, height=96), seed=2) as world:
        world.record_trajectory, world.image_rate_hz = True, 5.0
        world.record_phases = ("grasp",)
        T0 = world.object_pose()
        # A real plan (a turn about the table normal): since the grasp is gated, a made-up joint
        # path closes on air and backs off before lift, place and retreat.
        import jax

        from jaxreorient.geometry import exp_so3_np
        from jaxreorient.planning import PlannerConfig, plan_reorientation
        from sim.arm import default_arm

        res = plan_reorientation(default_arm(), world.spec, T0, jax.random.key(0), PlannerConfig(),
                                 R_world_obj_goal=exp_so3_np(np.array([0.0, 0.0, 0.6])) @ T0[:3, :3], q_start=PANDA_HOME)
        assert res.plan is not None, res.reason
        plan = res.plan
        phases = tuple(plan.phases)
        steps = [0]
        import mujoco

        real_step = mujoco.mj_step

        def counting_step(m, d, nstep=1):
            steps[0] += nstep
            return real_step(m, d, nstep)

        mp = pytest.MonkeyPatch()
        import sim.execution

        mp.setattr(sim.execution.mujoco, "mj_step", counting_step)
        try:
            report = world.execute(plan, world.spec)
        finally:
            mp.undo()
        traj = report["trajectory"]
        n = len(traj["t_s"])
        n_settle = sum(p == "settle" for p in traj["phase"])  # settling samples every chunk of 10 steps
        assert traj["phase"][0] == "start" and traj["t_s"][0] == 0.0 and n_settle >= 1
        assert n - 1 - n_settle == steps[0] - 10 * n_settle  # every other physics step is a sample
        assert set(traj["phase"]) == {"start", *phases, "home", "settle"}
        assert np.all(np.diff(traj["t_s"]) > 0)
        assert traj["joint_names"] == world.trajectory_joint_names
        mujoco.mj_forward(world.model, world.data)  # xpos/xmat of the final state (a step leaves them behind)
        np.testing.assert_allclose(traj["q"][-1, :7], world.arm_q(), atol=0)
        np.testing.assert_array_equal(traj["q"][-1], world.joint_positions())
        np.testing.assert_allclose(traj["T_world_obj"][-1], world.object_pose(), atol=1e-12)
        np.testing.assert_allclose(traj["t_s"][-1], report["sim_seconds"], atol=1e-9)
        # The fingers, closed on the box until the place, open there.
        from sim.arm import FINGER_OPEN

        place = [i for i, p in enumerate(traj["phase"]) if p == "place"]
        assert traj["q"][place[0], 7] < FINGER_OPEN - 0.005 and traj["q"][place[-1], 7] > traj["q"][place[0], 7] + 0.005
        frames = [im for im in report["images"] if im["phase"] != "grasp" or im["rgb"] is not report["pictures"]["grasp"]]
        assert len(report["images"]) >= int(report["sim_seconds"] * 5.0) and frames
        assert report["images"][0]["rgb"].shape == (96, 96, 3)
        wp = report["waypoints"]
        assert wp["phase"] == phases and wp["T_world_ee"].shape == (len(phases), 4, 4)
        scene = SceneModel(world.model, BASE_BODY, object_body=OBJECT_BODY)
        names = list(traj["joint_names"])
        q_first = np.array(traj["q"][0], np.float64)
        q_first[:7] = plan.q_waypoints[0]
        T_hand_first = scene.link_poses(q_first, names)[scene.link_names.index("hand")]
        assert np.linalg.norm(T_hand_first[:3, 3] - wp["T_world_ee"][0, :3, 3]) < 0.2  # the hand at the first waypoint's TCP
        with EpisodeMcapWriter(tmp_path / "sim.mcap", world.spec, scene=scene, q_start=traj["q"][0]) as writer:
            rec = _step(0, 0.5, found=True, plan=PLAN, execution=report,
                        timings={"estimate": 5.0, "plan": 50.0, "execute": 3000.0})
            writer.log_step(rec, world.render(depth=False, segmentation=False))
        msgs = read_messages(tmp_path / "sim.mcap")
        last = [m for m in msgs if m.topic == TOPICS["motion_tf"]][-1]
        tfs = {tf.child_frame_id: tf for tf in last.message.transforms}
        for name, frame in zip(scene.link_names, scene.link_frames):
            b = world.model.body(name).id
            _check_transform(tfs[frame], _T(world.data.xmat[b].reshape(3, 3), world.data.xpos[b]), "world")
        model = next(m for m in msgs if m.topic == TOPICS["model"])
        assert [e.id for e in model.message.entities][0] == "scene/static"
        assert "object/geometry" in [e.id for e in model.message.entities]
        assert sum(m.topic == TOPICS["joint_states"] for m in msgs) == n


# ---------------------------------------------------------------------------------------------
# live


def test_live_server_serves_the_same_channels(tmp_path):
    """``live_port``: Foxglove's WebSocket protocol on localhost; a client sees the file's topics
    and schemas advertised and receives a step's messages when it is logged."""
    websockets = pytest.importorskip("websockets")

    async def session():
        writer = EpisodeMcapWriter(tmp_path / "live.mcap", _spec(), live_port=0)
        try:
            writer.log_step(_step(0, 0.5, found=True, plan=PLAN), _frame())  # the channels exist now
            url = f"ws://127.0.0.1:{writer.live_port}"
            async with websockets.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
                advertised: dict[str, dict] = {}
                while set(advertised) != {"/camera/image", "/camera/calibration", "/tf", "/scene", "/metrics",
                                          "/plan"}:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 20))
                    if msg["op"] == "advertise":
                        advertised.update({c["topic"]: c for c in msg["channels"]})
                subs = [{"id": i, "channelId": c["id"]} for i, c in enumerate(advertised.values())]
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                await asyncio.sleep(0.5)
                writer.log_step(_step(1, 1.0, found=True, plan=PLAN), _frame())
                received = set()
                sub_topic = {s["id"]: t for s, t in zip(subs, advertised)}
                while len(received) < 6:
                    data = await asyncio.wait_for(ws.recv(), 20)
                    if isinstance(data, bytes) and data[0] == 1:  # message data: opcode, subscription id, time, payload
                        received.add(sub_topic[int.from_bytes(data[1:5], "little")])
                return advertised, received
        finally:
            writer.close()

    advertised, received = asyncio.run(session())
    file_schemas = read_messages(tmp_path / "live.mcap").schemas
    assert {t: c["schemaName"] for t, c in advertised.items()} == {t: s[0] for t, s in file_schemas.items()}
    assert json.loads(advertised["/plan"]["schema"]) == PLAN_SCHEMA
    assert received == set(advertised)


def test_live_port_in_use_is_one_clear_error(tmp_path):
    with EpisodeLogger(tmp_path / "a.mcap", live_port=0) as first:
        port = first.live_port
        with pytest.raises(ValueError, match=re.escape(f"live_port {port}: the live server cannot start (")):
            EpisodeLogger(tmp_path / "b.mcap", live_port=port)
    assert not (tmp_path / "b.mcap").exists()
