"""MCAP episode logs: Foxglove schemas, round trips through the ``mcap`` reader, durability when
the writer is killed, and input validation."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from jaxreorient import logging_mcap
from jaxreorient.logging_mcap import EpisodeLogger, EpisodeMcapWriter, JsonDecoderFactory, read_messages

K = np.array([[120.0, 0.0, 31.5], [0.0, 118.0, 23.5], [0.0, 0.0, 1.0]])


def _image(h: int = 48, w: int = 64) -> np.ndarray:
    """Smooth colour ramps (JPEG-friendly) with distinct channels, so an RGB/BGR swap shows."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 255 // (w - 1), y * 255 // (h - 1), np.full_like(x, 40)], axis=-1).astype(np.uint8)


def _T(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _read_with_mcap(path: Path):
    """(summary, [(schema, channel, message, decoded)]) through the official indexed reader."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        return summary, metadata, list(reader.iter_decoded_messages(log_time_order=False))


def _write_episode(path: Path, **kwargs) -> list[tuple[str, int]]:
    """A short episode with every message kind; returns the (topic, log_time_ns) written, in order."""
    written = []
    with EpisodeLogger(path, metadata={"object": "drill", "seed": "3"}, **kwargs) as log:
        log.log_camera_calibration(0.0, K, 64, 48)
        written.append(("/camera/calibration", 0))
        for i in range(3):
            t = 0.25 * i + 1e-9  # a nanosecond offset checks the rounding to integer ns
            log.log_image(t, _image())
            log.log_transforms(t, {"obj": ("world", _T(np.eye(3), [0.1 * i, 0, 0])), "cam": ("world", np.eye(4))})
            log.log_box(t, "bbox", "obj", np.array([0.2, 0.1, 0.05]))
            log.log_json(t, "/metrics", {"step": i, "err_deg": 1.5 * i})
            ns = round(t * 1e9)
            written += [("/camera/image", ns), ("/tf", ns), ("/scene", ns), ("/metrics", ns)]
    return written


# ---------------------------------------------------------------------------------------------
# structure: schemas, topics, encodings, timestamps, counts


def test_file_structure_read_by_mcap_reader(tmp_path):
    path = tmp_path / "ep.mcap"
    written = _write_episode(path)
    summary, metadata, msgs = _read_with_mcap(path)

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
            assert json.loads(schema.data) == {"type": "object"}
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
    assert [m.sequence for _, c, m, _ in msgs if c.topic == "/camera/image"] == [0, 1, 2]

    stats = summary.statistics
    assert stats.message_count == len(written) == 13
    counts = {summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items()}
    assert counts == {"/camera/calibration": 1, "/camera/image": 3, "/tf": 3, "/scene": 3, "/metrics": 3}
    assert (stats.message_start_time, stats.message_end_time) == (0, 500_000_001)
    # one schema per message type or JSON topic, and flush_every=1 gives one chunk per message
    assert stats.schema_count == 5 and stats.chunk_count == 13
    assert metadata == {"jaxreorient.episode_log": {"format_version": "1"}, "episode": {"object": "drill", "seed": "3"}}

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


def test_timestamps_in_any_order(tmp_path):
    path = tmp_path / "ooo.mcap"
    with EpisodeLogger(path) as log:
        for t in [2.0, 0.5, 1.25, 0.5]:
            log.log_json(t, "/events", {"t": t})
    msgs = read_messages(path)
    assert [m.log_time_ns for m in msgs] == [2_000_000_000, 500_000_000, 1_250_000_000, 500_000_000]
    assert [m.message["t"] for m in msgs] == [2.0, 0.5, 1.25, 0.5]
    summary, _, _ = _read_with_mcap(path)
    assert (summary.statistics.message_start_time, summary.statistics.message_end_time) == (500_000_000, 2_000_000_000)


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


def test_transforms_round_trip_against_scipy(tmp_path):
    rng = np.random.default_rng(7)
    rotations = dict(_special_rotations())
    rotations.update({f"random{i}": R for i, R in enumerate(Rotation.random(50, random_state=3).as_matrix())})
    transforms = {child: ("world", _T(R, rng.normal(size=3))) for child, R in rotations.items()}
    transforms["cam"] = ("obj", _T(rotations["random0"], [0.0, 0.0, 0.7]))
    with EpisodeLogger(tmp_path / "tf.mcap") as log:
        log.log_transforms(1.5, transforms, topic="/tf")
    (msg,) = read_messages(tmp_path / "tf.mcap")
    assert msg.schema_name == "foxglove.FrameTransforms"
    assert [tf.child_frame_id for tf in msg.message.transforms] == list(transforms)
    for tf in msg.message.transforms:
        parent, T = transforms[tf.child_frame_id]
        assert tf.parent_frame_id == parent and tf.timestamp.ToNanoseconds() == 1_500_000_000
        q = np.array([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w])
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[3] >= 0.0
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), T[:3, :3], rtol=0, atol=1e-9)
        q_ref = Rotation.from_matrix(T[:3, :3]).as_quat()  # scipy: x, y, z, w
        assert min(np.abs(q - q_ref).max(), np.abs(q + q_ref).max()) < 1e-9
        np.testing.assert_array_equal([tf.translation.x, tf.translation.y, tf.translation.z], T[:3, 3])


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


@pytest.mark.parametrize("given_pose", [False, True])
def test_box(tmp_path, given_pose):
    size = np.array([0.3, 0.12, 0.05])
    R = Rotation.from_euler("ZYX", [0.4, 0.1, -0.2]).as_matrix()
    T_centre = _T(R, [0.5, -0.2, 0.1])
    with EpisodeLogger(tmp_path / "box.mcap") as log:
        log.log_box(2.0, "drill_bbox", "obj", size, T_frame_boxcentre=T_centre if given_pose else None, rgba=(0, 0.5, 1, 0.3))
    (msg,) = read_messages(tmp_path / "box.mcap")
    assert (msg.topic, msg.schema_name) == ("/scene", "foxglove.SceneUpdate")
    (entity,) = msg.message.entities
    assert (entity.id, entity.frame_id, entity.frame_locked) == ("drill_bbox", "obj", True)
    assert entity.timestamp.ToNanoseconds() == 2_000_000_000 and entity.lifetime.ToNanoseconds() == 0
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
    with EpisodeLogger(tmp_path / "j.mcap") as log:
        log.log_json(0.0, "/plan", payload)
        log.log_json(0.5, "/plan", {"second": 1})
        log.log_json(0.5, "/result/final", {"success": True}, schema_name="my.Result")
    msgs = read_messages(tmp_path / "j.mcap")
    assert [(m.topic, m.schema_name) for m in msgs] == [
        ("/plan", "jaxreorient.plan"),
        ("/plan", "jaxreorient.plan"),
        ("/result/final", "my.Result"),
    ]
    assert msgs[0].message == expected and msgs[1].message == {"second": 1}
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


def test_without_writer_flush_every_message_closes_its_chunk(tmp_path, monkeypatch):
    # mcap < 1.6 has no Writer.flush; the logger then closes a chunk per message.
    monkeypatch.setattr(logging_mcap, "_WRITER_HAS_FLUSH", False)
    path = tmp_path / "old.mcap"
    log = EpisodeLogger(path, flush_every=2)
    for i in range(4):
        log.log_json(0.1 * i, "/m", {"i": i})
    assert [m.message["i"] for m in read_messages(path)] == [0, 1, 2, 3]
    log.close()
    summary, _, _ = _read_with_mcap(path)
    assert summary.statistics.chunk_count == 4  # Writer.flush would have made 2


_KILLED_WRITER = textwrap.dedent(
    """
    import importlib.util, os, signal, sys
    import numpy as np
    # Load the module by file: it needs no JAX, and importing the package would start JAX (seconds).
    spec = importlib.util.spec_from_file_location("logging_mcap", sys.argv[1])
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    log = mod.EpisodeLogger(sys.argv[2], metadata={"run": "killed"}, flush_every=int(sys.argv[3]))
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
        timeout=60,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    msgs = read_messages(path)
    assert msgs.truncated and msgs.error
    assert msgs.metadata["episode"] == {"run": "killed"}
    flushed = n // flush_every * flush_every
    assert flushed <= len(msgs) <= n
    topics = ["/camera/image", "/tf", "/metrics"]
    assert [(m.topic, m.log_time_ns) for m in msgs] == [(topics[i % 3], round(0.1 * i * 1e9)) for i in range(len(msgs))]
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
    "t_nan": (lambda log: log.log_json(float("nan"), "/m", {}), "finite"),
    "t_inf": (lambda log: log.log_json(math.inf, "/m", {}), "finite"),
    "t_negative": (lambda log: log.log_json(-0.1, "/m", {}), ">= 0"),
    "t_string": (lambda log: log.log_json("1.0", "/m", {}), "real scalar"),
    "t_array": (lambda log: log.log_json(np.zeros(2), "/m", {}), "real scalar"),
    "tf_reflection": (lambda log: log.log_transforms(0.0, {"a": ("w", _reflection())}), "det"),
    "tf_scaled": (lambda log: log.log_transforms(0.0, {"a": ("w", _scaled())}), "T_w_a[:3, :3] is not a rotation"),
    "tf_bottom_row": (lambda log: log.log_transforms(0.0, {"a": ("w", _bottom_row())}), "T_w_a is not rigid"),
    "tf_nan": (lambda log: log.log_transforms(0.0, {"a": ("w", _nan_translation())}), "T_w_a contains NaN"),
    "tf_shape": (lambda log: log.log_transforms(0.0, {"a": ("w", np.eye(4)[:3])}), "shape"),
    "tf_self_parent": (lambda log: log.log_transforms(0.0, {"a": ("a", np.eye(4))}), "own parent"),
    "tf_empty": (lambda log: log.log_transforms(0.0, {}), "non-empty"),
    "tf_not_tuple": (lambda log: log.log_transforms(0.0, {"a": np.eye(4)}), "tuple"),
    "tf_empty_frame": (lambda log: log.log_transforms(0.0, {"a": ("", np.eye(4))}), "non-empty string"),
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
        ({"compression": "gzip"}, "compression"),
    ],
)
def test_bad_constructor_arguments(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        EpisodeLogger(tmp_path / "c.mcap", **kwargs)
    assert not (tmp_path / "c.mcap").exists()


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
        log.flush,
    ):
        with pytest.raises(ValueError, match="closed"):
            call()
    log.close()  # idempotent
    assert len(read_messages(path)) == 1


# ---------------------------------------------------------------------------------------------
# the episode loop's logger


def _spec():
    from jaxreorient.spec import ObjectSpec

    return ObjectSpec(name="box", bbox_size=np.array([0.2, 0.1, 0.05]), T_obj_grasp=_T(np.eye(3), [0.1, 0.0, 0.05]),
                      standing_axes_obj=np.array([[0.0, 0.0, 1.0]]), standing_names=("upright",),
                      T_world_obj_nominal=np.eye(4))


def _step(step: int, t_s: float, *, found: bool, plan=None):
    from jaxreorient.loop import StepRecord

    R = Rotation.from_euler("ZYX", [0.1 * step, 0.0, 0.0]).as_matrix()
    est = _T(R.astype(np.float32).astype(np.float64), [0.5, 0.0, 0.0]) if found else None  # float32-level
    return StepRecord(step=step, t_s=t_s, found=found, status="ok" if found else "few_matches",
                      T_world_obj_est=est, T_world_obj_true=_T(R, [0.5, 0.0, 0.0]),
                      est_err_deg=0.5 if found else None, goal_err_est_deg=4.0 if found else None,
                      goal_err_true_deg=4.2, A_deg=[0.0, 0.0, 5.7 * step] if found else None, plan=plan,
                      outcome="executed" if plan else "not_found", reason=None if found else "few matches",
                      timings_ms={"estimate": 12.5, "plan": float("nan")},
                      execution={"ok": True, "pictures": {"grasp": _image()}, "snapshots": [np.eye(4)]})


def test_episode_writer_logs_steps_of_the_loop(tmp_path):
    from jaxreorient.world import Frame

    spec = _spec()
    T_world_cam = _T(Rotation.from_euler("x", 180, degrees=True).as_matrix(), [0.5, 0.0, 1.0])
    frame = Frame(rgb=_image(), K=K, T_world_cam=T_world_cam, depth=np.ones((48, 64), np.float32))
    plan = {"axis": "yaw", "angle_deg": -20.0, "level": 0, "grasp_index": 0, "kind": "single"}
    path = tmp_path / "episode.mcap"
    with EpisodeMcapWriter(path, spec, metadata={"object": "box"}) as writer:
        assert writer.path == path and not hasattr(writer, "__call__")
        writer.log_step(_step(0, 0.5, found=True, plan=plan), frame)
        writer.log_step(_step(1, 1.25, found=False), frame)
    assert writer.logger.closed
    msgs = read_messages(path)
    assert not msgs.truncated and msgs.metadata["episode"] == {"object": "box"}
    topics = [(m.topic, m.log_time_ns) for m in msgs]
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
    assert by_topic["/plan"] == [plan]
    # The file is complete: the official indexed reader reads it too.
    summary, _, _ = _read_with_mcap(path)
    assert summary.statistics.message_count == 12


def test_episode_writer_closes_on_exception_and_refuses_bad_frames(tmp_path):
    from jaxreorient.world import Frame

    path = tmp_path / "bad.mcap"
    bad = Frame(rgb=np.zeros((48, 64), np.uint8), K=K, T_world_cam=np.eye(4))
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        with EpisodeMcapWriter(path, _spec()) as writer:
            writer.log_step(_step(0, 0.0, found=True), bad)
    assert writer.logger.closed and not read_messages(path).truncated
