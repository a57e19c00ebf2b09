"""Episode logs that Foxglove shows in full, written with Foxglove's SDK (``foxglove-sdk``).

One ``.mcap`` file per episode, written by the SDK's MCAP writer in Foxglove's own schemas
(protobuf, from the SDK: images, calibration, frame transforms, joint states, scene entities) and
typed JSON schemas for the metrics and the plan (:data:`METRICS_SCHEMA`, :data:`PLAN_SCHEMA`). The
same channels can be served live on the SDK's WebSocket server (``live_port``), for Foxglove to
connect to while the episode runs.

Time: messages carry wall-clock timestamps, nanoseconds since the Unix epoch. Every ``t_s`` given
to a ``log_*`` method is seconds (finite, >= 0) since the logger's ``start_time_ns`` (by default the
moment the logger was made); it becomes the record's ``log_time`` and the message's own
``timestamp``. Messages may be logged in any time order.

Durability: with ``flush_every=1`` (:class:`EpisodeLogger`'s default) every message is handed to
the operating system as it is written (the SDK closes the MCAP chunk in progress and flushes its
file); :class:`EpisodeMcapWriter` flushes after every step. A process killed with SIGKILL leaves a
file holding every message flushed before the kill. Such a file has no summary or footer:
``mcap.reader.make_reader(f).iter_messages()`` looks for the footer first and fails on it, so use
:func:`read_messages` here (a linear read that stops at the damaged tail), open it in Foxglove
(which reads unindexed files linearly), or repair it with the ``mcap recover`` CLI.

Files carry a format version in a metadata record named ``jaxreorient.episode_log``; the
user's ``metadata`` goes into one named ``episode``.

:class:`EpisodeLogger` writes messages; :class:`EpisodeMcapWriter` is the logger of
:func:`jaxreorient.loop.run_episode` (``logger=``); :class:`SceneModel` is the arm and the scene's
geometry (from MJCF) as Foxglove scene entities with MuJoCo's forward kinematics;
:func:`read_messages` reads a file back (with the ``mcap`` package).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import struct
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import foxglove
import numpy as np
from foxglove import messages as fm
from foxglove.channels import (
    CameraCalibrationChannel,
    CompressedImageChannel,
    FrameTransformsChannel,
    JointStatesChannel,
    SceneUpdateChannel,
)
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from mcap.decoder import DecoderFactory as _McapDecoderFactory
from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding
from mcap_protobuf.decoder import DecoderFactory

from jaxreorient.geometry import check_rigid, project_orthonormal_np, quat_wxyz_from_matrix

__all__ = [
    "FORMAT_VERSION",
    "METRICS_SCHEMA",
    "PLAN_SCHEMA",
    "TOPICS",
    "EpisodeLogger",
    "EpisodeMcapWriter",
    "SceneModel",
    "hand_path_entity",
    "LoggedMessage",
    "EpisodeMessages",
    "JsonDecoderFactory",
    "read_messages",
]

FORMAT_VERSION = 2
"""Version of this module's file layout (topics, schemas, metadata), stored in every file.
2: written with Foxglove's SDK, wall-clock time, the arm and its motion, typed JSON schemas."""

_FORMAT_METADATA_NAME = "jaxreorient.episode_log"
_USER_METADATA_NAME = "episode"
_MAX_LOG_TIME_NS = 2**63 - 1  # protobuf Timestamp seconds are int64 (MCAP's log_time is uint64)
_COMPRESSION = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}
_PERMISSIVE_JSON_SCHEMA = {"type": "object"}

TOPICS = {
    "image": "/camera/image",
    "calibration": "/camera/calibration",
    "tf": "/tf",
    "motion_tf": "/tf/motion",
    "joint_states": "/arm/joint_states",
    "boxes": "/scene",
    "model": "/scene/model",
    "plan_path": "/plan/path",
    "metrics": "/metrics",
    "plan": "/plan",
}
"""The episode log's topics (:class:`EpisodeMcapWriter`): camera images of every phase
(``foxglove.CompressedImage``) and the calibration; frame transforms of each step (camera, true
and estimated object, grasp) and, per control step while the arm moves, of the arm's links and the
true object (``foxglove.FrameTransforms``); the arm's joint states (``foxglove.JointStates``); the
bounding boxes, the arm and scene geometry and the plan's hand path (``foxglove.SceneUpdate``); the
step metrics and the plan (JSON, :data:`METRICS_SCHEMA`, :data:`PLAN_SCHEMA`)."""

_NUMBER_OR_NULL = {"type": ["number", "null"]}
_MATRIX_OR_NULL = {"type": ["array", "null"], "items": {"type": "array", "items": {"type": "number"},
                                                        "minItems": 4, "maxItems": 4}, "minItems": 4, "maxItems": 4}

METRICS_SCHEMA: dict[str, Any] = {
    "title": "jaxreorient.StepMetrics",
    "description": "One step of the reorientation loop (jaxreorient.loop.StepRecord without its plan and pictures).",
    "type": "object",
    "properties": {
        "step": {"type": "integer", "minimum": 0, "description": "Step index, from 0."},
        "t_s": {"type": "number", "description": "Seconds since the episode started (wall clock)."},
        "found": {"type": "boolean", "description": "Whether the pose estimate succeeded."},
        "status": {"type": "string", "description": "Pose estimator status (a PoseStatus name)."},
        "T_world_obj_est": {**_MATRIX_OR_NULL, "description": "Estimated pose (4 x 4, metres), before the rest snap."},
        "T_world_obj_true": {**_MATRIX_OR_NULL, "description": "True pose (4 x 4, metres), where known."},
        "est_err_deg": {**_NUMBER_OR_NULL, "description": "Rotation error of the estimate, degrees."},
        "goal_err_est_deg": {**_NUMBER_OR_NULL, "description": "Distance to the goal by the estimate, degrees."},
        "goal_err_true_deg": {**_NUMBER_OR_NULL, "description": "Distance to the goal by the ground truth, degrees."},
        "A_deg": {"type": ["array", "null"], "items": {"type": "number"}, "minItems": 3, "maxItems": 3,
                  "description": "(roll, pitch, yaw) of R_EN the plan was asked for, degrees."},
        "outcome": {"type": "string", "description": "How the step ended (a StepOutcome value)."},
        "reason": {"type": ["string", "null"], "description": "Why the episode ends here, if it does."},
        "timings_ms": {"type": "object", "additionalProperties": _NUMBER_OR_NULL,
                       "description": "Wall time per stage (estimate, plan, execute), milliseconds."},
        "num_matches": {"type": "integer", "minimum": 0, "description": "2-D/3-D correspondences."},
        "num_inliers": {"type": "integer", "minimum": 0, "description": "RANSAC inliers."},
        "execution": {
            "type": ["object", "null"],
            "description": "The world's execution report, without its pictures and trajectories.",
            "properties": {
                "ok": {"type": "boolean"},
                "reason": {"type": ["string", "null"]},
                "deviation_from_prediction_deg": _NUMBER_OR_NULL,
                "slip_deg": _NUMBER_OR_NULL,
                "slip_mm": _NUMBER_OR_NULL,
                "max_tracking_err_rad": _NUMBER_OR_NULL,
                "sim_seconds": _NUMBER_OR_NULL,
            },
        },
        "rest_condition": {"type": ["string", "null"], "description": "Condition of S the estimate was snapped onto."},
        "snap_deg": {**_NUMBER_OR_NULL, "description": "Angle of that snap, degrees."},
    },
    "required": ["step", "t_s", "found", "status", "outcome"],
}
"""JSON schema of the ``/metrics`` messages."""

PLAN_SCHEMA: dict[str, Any] = {
    "title": "jaxreorient.Plan",
    "description": "The single-axis re-grasp a step executes (jaxreorient.loop.StepRecord.plan).",
    "type": "object",
    "properties": {
        "axis": {"type": "string", "enum": ["roll", "pitch", "yaw"], "description": "The object axis turned about."},
        "angle_deg": {"type": "number", "description": "The turn, degrees."},
        "level": {"type": "integer", "minimum": 0, "description": "Halving level (0: the full angle)."},
        "grasp_index": {"type": "integer", "minimum": 0, "description": "0: G_f; i > 0: an alternative grasp."},
        "kind": {"type": "string", "description": "Which policy asked for it (a PlanKind value)."},
    },
    "required": ["axis", "angle_deg", "level", "grasp_index", "kind"],
}
"""JSON schema of the ``/plan`` messages."""


# --------------------------------------------------------------------------------------------
# validation and conversion helpers


def _seconds(t_s: Any, what: str = "t_s") -> float:
    a = np.asarray(t_s) if isinstance(t_s, (int, float, np.ndarray, np.generic)) else None
    if a is None or a.ndim != 0 or a.dtype.kind not in "iuf":  # rejects bools and strings too
        raise ValueError(f"{what} must be a real scalar in seconds, got {t_s!r}")
    t = float(a)
    if not math.isfinite(t) or t < 0.0:
        raise ValueError(f"{what} must be finite and >= 0 seconds, got {t!r}")
    return t


def _check_name(value: Any, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    return value


def _finite_array(x: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be an array of numbers of shape {shape}, got {x!r}") from None
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite, got {a.tolist()}")
    return a


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` as ``(x, y, z, w)`` with ``w >= 0`` (Foxglove's order) of
    rotations ``R`` (..., 3, 3), first projected onto SO(3) so that matrices orthonormal only to
    float32 precision give the nearest rotation."""
    q = quat_wxyz_from_matrix(project_orthonormal_np(np.asarray(R, np.float64)), xp=np)
    return q[..., [1, 2, 3, 0]]


def _to_jsonable(x: Any, where: str) -> Any:
    """Plain JSON types from numpy/JAX arrays and scalars, dataclasses, tuples; non-finite -> None."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, int):
        return int(x)  # also turns IntEnum and friends into plain ints
    if isinstance(x, float):
        return float(x) if math.isfinite(x) else None  # JSON has no NaN/inf; Foxglove rejects them
    if isinstance(x, np.generic):
        return _to_jsonable(x.item(), where)
    if isinstance(x, np.ndarray):
        return _to_jsonable(x.tolist(), where)
    if isinstance(x, Mapping):
        out = {}
        for k, v in x.items():
            if not isinstance(k, str):
                raise ValueError(f"{where}: JSON object keys must be strings, got key {k!r}")
            out[k] = _to_jsonable(v, f"{where}.{k}")
        return out
    if isinstance(x, (list, tuple)):
        return [_to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(x)]
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _to_jsonable(getattr(x, f.name), f"{where}.{f.name}") for f in dataclasses.fields(x)}
    if hasattr(x, "__array__"):  # JAX and other array types
        return _to_jsonable(np.asarray(x), where)
    raise ValueError(f"{where}: cannot convert {type(x).__name__} to JSON ({x!r})")


def _stamp(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def _vec3(xyz) -> fm.Vector3:
    x, y, z = (float(c) for c in xyz)
    return fm.Vector3(x=x, y=y, z=z)


def _point(xyz) -> fm.Point3:
    x, y, z = (float(c) for c in xyz)
    return fm.Point3(x=x, y=y, z=z)


def _quat(q_xyzw) -> fm.Quaternion:
    x, y, z, w = (float(c) for c in q_xyzw)
    return fm.Quaternion(x=x, y=y, z=z, w=w)


def _pose(T: np.ndarray) -> fm.Pose:
    return fm.Pose(position=_vec3(T[:3, 3]), orientation=_quat(_quat_xyzw(T[:3, :3])))


def _color(rgba) -> fm.Color:
    r, g, b, a = (float(c) for c in rgba)
    return fm.Color(r=r, g=g, b=b, a=a)


def _check_rgba(rgba, what: str = "rgba") -> np.ndarray:
    colour = _finite_array(rgba, (4,), what)
    if np.any(colour < 0) or np.any(colour > 1):
        raise ValueError(f"{what} must lie in [0, 1], got {colour.tolist()}")
    return colour


# --------------------------------------------------------------------------------------------
# writer


class EpisodeLogger:
    """Writes one episode to one ``.mcap`` file through Foxglove's SDK, and optionally serves the
    same channels live on the SDK's WebSocket server.

    Args:
        path: file to create (overwritten if it exists; its directory must exist).
        metadata: string key/value pairs about the episode (object, seed, config...), stored in an
            MCAP metadata record named ``episode``.
        flush_every: flush after every this many messages. 1 (default): each message is on disk
            (in the OS page cache) before its ``log_*`` call returns, at the price of one MCAP
            chunk per message. 0: flush only when a chunk fills up, on :meth:`flush` and at
            :meth:`close`.
        chunk_size: bytes of uncompressed records after which the SDK closes a chunk even between
            flushes (>= 1).
        compression: chunk compression, ``"zstd"``, ``"lz4"`` or ``"none"``.
        start_time_ns: wall-clock time (nanoseconds since the Unix epoch) that ``t_s = 0`` stands
            for; default: now.
        live_port: serve the channels on Foxglove's WebSocket protocol at ``ws://127.0.0.1:<port>``
            while the logger is open (0: a free port, see :attr:`live_port`); None (default): no server.

    Use as a context manager (``with EpisodeLogger(p) as log: ...``) so the file is finished also
    when the episode raises. Not thread-safe.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        metadata: dict[str, str] | None = None,
        flush_every: int = 1,
        chunk_size: int = 1 << 20,
        compression: str = "zstd",
        start_time_ns: int | None = None,
        live_port: int | None = None,
    ):
        if metadata is not None:
            if not isinstance(metadata, Mapping) or not all(
                isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()
            ):
                raise ValueError(f"metadata must map str to str, got {metadata!r}")
        if isinstance(flush_every, bool) or not isinstance(flush_every, int) or flush_every < 0:
            raise ValueError(f"flush_every must be an int >= 0, got {flush_every!r}")
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f"chunk_size must be an int >= 1 (bytes), got {chunk_size!r}")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if start_time_ns is None:
            start_time_ns = time.time_ns()
        if isinstance(start_time_ns, bool) or not isinstance(start_time_ns, (int, np.integer)) or not (
                0 <= int(start_time_ns) <= _MAX_LOG_TIME_NS):
            raise ValueError(f"start_time_ns must be an int of nanoseconds since the Unix epoch, got {start_time_ns!r}")
        if live_port is not None and (isinstance(live_port, bool) or not isinstance(live_port, int)
                                      or not 0 <= live_port <= 65535):
            raise ValueError(f"live_port must be a port number in 0..65535 or None, got {live_port!r}")
        self._path = Path(path)
        if self._path.is_dir():
            raise ValueError(f"path {str(self._path)!r} is a directory; an episode log is a file")
        self._start_ns = int(start_time_ns)
        self._flush_every = flush_every
        self._context = foxglove.Context()
        self._server = None
        if live_port is not None:  # first: a busy port leaves no file behind
            try:
                self._server = foxglove.start_server(name=f"jaxreorient {self._path.name}", host="127.0.0.1",
                                                     port=live_port, context=self._context)
            except RuntimeError as e:
                raise ValueError(f"live_port {live_port}: the live server cannot start ({e})") from None
        options = MCAPWriteOptions(compression=_COMPRESSION[compression], chunk_size=chunk_size)
        try:
            self._writer = foxglove.open_mcap(self._path, allow_overwrite=True, context=self._context,
                                              writer_options=options)
        except BaseException:
            if self._server is not None:
                self._server.stop()
            raise
        self._writer.write_metadata(_FORMAT_METADATA_NAME, {"format_version": str(FORMAT_VERSION)})
        if metadata:
            self._writer.write_metadata(_USER_METADATA_NAME, dict(metadata))
        self._writer.flush()
        self._channels: dict[str, tuple[Any, str]] = {}  # topic -> (channel, schema name)
        self._unflushed = 0
        self._closed = False

    @property
    def path(self) -> Path:
        """The file being written."""
        return self._path

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    @property
    def start_time_ns(self) -> int:
        """Wall-clock nanoseconds since the Unix epoch that ``t_s = 0`` stands for."""
        return self._start_ns

    @property
    def live_port(self) -> int | None:
        """The port of the live WebSocket server (``ws://127.0.0.1:<port>``), None without one."""
        return None if self._server is None else int(self._server.port)

    # ---- internals

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"EpisodeLogger for {self._path} is closed; cannot write to it")

    def _time_ns(self, t_s: Any) -> int:
        t_ns = self._start_ns + int(round(_seconds(t_s) * 1e9))
        if t_ns > _MAX_LOG_TIME_NS:
            raise ValueError(f"t_s must be at most {(_MAX_LOG_TIME_NS - self._start_ns) / 1e9:.6g} s, got {t_s!r}")
        return t_ns

    def _channel(self, topic: str, schema_name: str, make):
        """The channel of ``topic``, made on first use; one schema per topic."""
        _check_name(topic, "topic")
        if topic in self._channels:
            channel, existing = self._channels[topic]
            if existing != schema_name:
                raise ValueError(f"topic {topic!r} carries {existing} messages, cannot log a {schema_name} on it")
            return channel
        channel = make()
        self._channels[topic] = (channel, schema_name)
        return channel

    def _sent(self) -> None:
        self._unflushed += 1
        if self._flush_every and self._unflushed >= self._flush_every:
            self.flush()

    def _log(self, topic: str, channel_cls, schema_name: str, message, t_ns: int) -> None:
        channel = self._channel(topic, schema_name, lambda: channel_cls(topic, context=self._context))
        channel.log(message, log_time=t_ns)
        self._sent()

    # ---- public API

    def flush(self) -> None:
        """Close the chunk in progress and hand everything written so far to the OS (no fsync)."""
        self._check_open()
        self._writer.flush()
        self._unflushed = 0

    def log_image(
        self,
        t_s: float,
        rgb: np.ndarray,
        *,
        topic: str = TOPICS["image"],
        frame_id: str = "cam",
        format: str = "jpeg",
        jpeg_quality: int = 90,
    ) -> None:
        """Log an RGB frame ``rgb`` (H, W, 3) uint8 as a ``foxglove.CompressedImage``.

        ``format`` is ``"jpeg"`` (lossy, ``jpeg_quality`` 0-100) or ``"png"`` (lossless).
        ``frame_id`` names the camera's optical frame (OpenCV convention, as Foxglove expects).
        """
        self._check_open()
        t_ns = self._time_ns(t_s)
        _check_name(topic, "topic")
        _check_name(frame_id, "frame_id")
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0:
            raise ValueError(f"rgb must be a (H, W, 3) uint8 image, got shape {rgb.shape} dtype {rgb.dtype}")
        if format == "jpeg":
            if isinstance(jpeg_quality, bool) or not isinstance(jpeg_quality, int) or not 0 <= jpeg_quality <= 100:
                raise ValueError(f"jpeg_quality must be an int in [0, 100], got {jpeg_quality!r}")
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        elif format == "png":
            ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        else:
            raise ValueError(f"format must be 'jpeg' or 'png', got {format!r}")
        if not ok:
            raise ValueError(f"OpenCV could not encode a {rgb.shape} image as {format}")
        msg = fm.CompressedImage(timestamp=_stamp(t_ns), frame_id=frame_id, data=buf.tobytes(), format=format)
        self._log(topic, CompressedImageChannel, "foxglove.CompressedImage", msg, t_ns)

    def log_camera_calibration(
        self,
        t_s: float,
        K: np.ndarray,
        width: int,
        height: int,
        *,
        topic: str = TOPICS["calibration"],
        frame_id: str = "cam",
        D: np.ndarray | None = None,
    ) -> None:
        """Log pinhole intrinsics ``K`` (3, 3) (pixels) for ``width`` x ``height`` images as a
        ``foxglove.CameraCalibration``, so Foxglove can draw 3-D scene content over the image.

        ``D`` (5,): OpenCV ``plumb_bob`` distortion ``(k1, k2, p1, p2, k3)``; default none (zeros).
        ``R`` is the identity and ``P = [K | 0]`` (a monocular camera).
        """
        self._check_open()
        t_ns = self._time_ns(t_s)
        _check_name(topic, "topic")
        _check_name(frame_id, "frame_id")
        K = _finite_array(K, (3, 3), "K")
        if not (K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and np.array_equal(K[2], [0.0, 0.0, 1.0])):
            raise ValueError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
        for name, v in (("width", width), ("height", height)):
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"{name} must be a positive int (pixels), got {v!r}")
        D = np.zeros(5) if D is None else _finite_array(D, (5,), "D")
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        msg = fm.CameraCalibration(
            timestamp=_stamp(t_ns), frame_id=frame_id, width=int(width), height=int(height),
            distortion_model="plumb_bob", D=D.tolist(), K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(),
            P=P.ravel().tolist(),
        )
        self._log(topic, CameraCalibrationChannel, "foxglove.CameraCalibration", msg, t_ns)

    def log_transforms(
        self, t_s: float, transforms: dict[str, tuple[str, np.ndarray]], *, topic: str = TOPICS["tf"]
    ) -> None:
        """Log ``{child_frame_id: (parent_frame_id, T_parent_child (4, 4), metres)}`` as one
        ``foxglove.FrameTransforms`` message (rotation as an x, y, z, w unit quaternion)."""
        self._check_open()
        t_ns = self._time_ns(t_s)
        _check_name(topic, "topic")
        if not isinstance(transforms, Mapping) or not transforms:
            raise ValueError(f"transforms must be a non-empty dict child -> (parent, T), got {transforms!r}")
        checked = []
        for child, value in transforms.items():
            _check_name(child, "child frame id")
            if not isinstance(value, tuple) or len(value) != 2:
                raise ValueError(f"transforms[{child!r}] must be a (parent_frame_id, T_parent_child) tuple, got {value!r}")
            parent, T = value
            _check_name(parent, f"parent frame id of {child!r}")
            if parent == child:
                raise ValueError(f"frame {child!r} cannot be its own parent")
            checked.append((parent, child, check_rigid(T, f"T_{parent}_{child}")))
        T_all = np.stack([T for _, _, T in checked])
        self._send_transforms(t_ns, [p for p, _, _ in checked], [c for _, c, _ in checked], T_all,
                              _quat_xyzw(T_all[:, :3, :3]), topic)

    def _send_transforms(self, t_ns: int, parents, children, T: np.ndarray, q_xyzw: np.ndarray, topic: str) -> None:
        """One FrameTransforms message from checked (k, 4, 4) transforms and their (k, 4) quaternions."""
        stamp = _stamp(t_ns)
        msg = fm.FrameTransforms(transforms=[
            fm.FrameTransform(timestamp=stamp, parent_frame_id=p, child_frame_id=c, translation=_vec3(Ti[:3, 3]),
                              rotation=_quat(qi))
            for p, c, Ti, qi in zip(parents, children, T, q_xyzw)
        ])
        self._log(topic, FrameTransformsChannel, "foxglove.FrameTransforms", msg, t_ns)

    def log_transform_series(self, t_s, parent: str, children: Sequence[str], T_parent_children, *,
                             topic: str = TOPICS["motion_tf"]) -> None:
        """Log a motion: at each time ``t_s[i]`` (N,) one ``foxglove.FrameTransforms`` message of the
        frames ``children`` (k,) in ``parent``, ``T_parent_children[i]`` (N, k, 4, 4), metres. The
        same as N :meth:`log_transforms` calls, checked and converted in one batch."""
        self._check_open()
        _check_name(topic, "topic")
        _check_name(parent, "parent frame id")
        children = list(children) if isinstance(children, (list, tuple)) else None
        if not children:
            raise ValueError("children must be a non-empty list of frame ids")
        for c in children:
            _check_name(c, "child frame id")
            if c == parent:
                raise ValueError(f"frame {c!r} cannot be its own parent")
        t = np.asarray(t_s, np.float64)
        if t.ndim != 1:
            raise ValueError(f"t_s must be (N,) seconds, got shape {t.shape}")
        t_ns = [self._time_ns(float(ti)) for ti in t]
        T = np.asarray(T_parent_children, np.float64)
        if T.shape != (len(t), len(children), 4, 4):
            raise ValueError(f"T_parent_children must have shape {(len(t), len(children), 4, 4)}, got {T.shape}")
        T = check_rigid(T, f"T_{parent}_children", batch=True)
        q = _quat_xyzw(T[..., :3, :3])
        parents = [parent] * len(children)
        for i, ti in enumerate(t_ns):
            self._send_transforms(ti, parents, children, T[i], q[i], topic)

    def log_joint_states(self, t_s: float, names: Sequence[str], positions, *,
                         topic: str = TOPICS["joint_states"]) -> None:
        """Log joint ``positions`` (n,) (radians for hinges, metres for slides) of the joints ``names``
        (n,) as one ``foxglove.JointStates`` message."""
        self._check_open()
        t_ns = self._time_ns(t_s)
        _check_name(topic, "topic")
        names = list(names) if isinstance(names, (list, tuple)) else None
        if not names or not all(isinstance(n, str) and n for n in names):
            raise ValueError("names must be a non-empty list of joint names")
        q = _finite_array(positions, (len(names),), "positions")
        msg = fm.JointStates(timestamp=_stamp(t_ns),
                             joints=[fm.JointState(name=n, position=float(v)) for n, v in zip(names, q)])
        self._log(topic, JointStatesChannel, "foxglove.JointStates", msg, t_ns)

    def log_entities(self, t_s: float, entities: Sequence[Mapping[str, Any]], *, topic: str = TOPICS["boxes"]) -> None:
        """Log scene entities as one ``foxglove.SceneUpdate``, each given as the keyword arguments of
        ``foxglove.messages.SceneEntity`` without its timestamp (``id``, ``frame_id``,
        ``frame_locked``, ``cubes``, ``lines``... e.g. from :meth:`SceneModel.entities` or
        :func:`hand_path_entity`); they are stamped ``t_s``. Re-logging an entity id replaces it."""
        self._check_open()
        t_ns = self._time_ns(t_s)
        _check_name(topic, "topic")
        entities = list(entities) if isinstance(entities, (list, tuple)) else None
        if not entities or not all(isinstance(e, Mapping) for e in entities):
            raise ValueError("entities must be a non-empty list of SceneEntity keyword dicts")
        for e in entities:
            _check_name(e.get("id"), "entity id")
            _check_name(e.get("frame_id"), f"frame_id of entity {e.get('id')!r}")
            if "timestamp" in e:
                raise ValueError(f"entity {e['id']!r}: leave its timestamp out (it is t_s)")
        stamp = _stamp(t_ns)
        try:
            update = fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=stamp, **e) for e in entities])
        except TypeError as exc:
            raise ValueError(f"entities must hold foxglove.messages.SceneEntity fields: {exc}") from None
        self._log(topic, SceneUpdateChannel, "foxglove.SceneUpdate", update, t_ns)

    def log_box(
        self,
        t_s: float,
        entity_id: str,
        frame_id: str,
        size_xyz: np.ndarray,
        *,
        T_frame_boxcentre: np.ndarray | None = None,
        rgba=(1, 1, 0, 0.4),
        topic: str = TOPICS["boxes"],
        frame_locked: bool = True,
    ) -> None:
        """Log a box of edge lengths ``size_xyz`` (3,) metres as a ``foxglove.SceneUpdate`` with one
        ``SceneEntity`` ``entity_id`` holding one ``CubePrimitive``.

        ``T_frame_boxcentre`` (4, 4) places the box centre in ``frame_id``; by default the box is
        ``[0, size]^3`` in ``frame_id`` (our object-frame convention), i.e. centred at ``size / 2``.
        ``rgba`` in [0, 1]. ``frame_locked``: the box follows ``frame_id`` as later transforms move
        it. Re-logging the same ``entity_id`` replaces the box; it never expires.
        """
        self._check_open()
        self._time_ns(t_s)
        _check_name(entity_id, "entity_id")
        _check_name(frame_id, "frame_id")
        size = _finite_array(size_xyz, (3,), "size_xyz")
        if np.any(size <= 0):
            raise ValueError(f"size_xyz must be positive (metres), got {size.tolist()}")
        if T_frame_boxcentre is None:
            T = np.eye(4)
            T[:3, 3] = size / 2
        else:
            T = check_rigid(T_frame_boxcentre, "T_frame_boxcentre")
        colour = _check_rgba(rgba)
        entity = dict(frame_id=frame_id, id=entity_id, frame_locked=bool(frame_locked),
                      cubes=[fm.CubePrimitive(pose=_pose(T), size=_vec3(size), color=_color(colour))])
        self.log_entities(t_s, [entity], topic=topic)

    def log_json(self, t_s: float, topic: str, payload: dict, *, schema: dict | None = None,
                 schema_name: str | None = None) -> None:
        """Log ``payload`` (a dict; numpy/JAX arrays and scalars, tuples and dataclasses are
        converted to lists, numbers and objects; NaN and +-inf become ``null``) as a JSON message.

        ``schema``: the topic's JSON schema (an object schema; its ``title`` names it, e.g.
        :data:`METRICS_SCHEMA`); default ``{"type": "object"}`` named ``schema_name`` (default
        ``"jaxreorient" + topic`` with ``/`` as ``.``, e.g. ``/events`` -> ``jaxreorient.events``).
        Each topic gets one schema.
        """
        self._check_open()
        t_ns = self._time_ns(t_s)
        _check_name(topic, "topic")
        if not isinstance(payload, Mapping):
            raise ValueError(f"payload must be a dict, got {type(payload).__name__}")
        if schema is None:
            if schema_name is None:
                schema_name = "jaxreorient" + (topic if topic.startswith("/") else "/" + topic).replace("/", ".")
            _check_name(schema_name, "schema_name")
            schema = {"title": schema_name, **_PERMISSIVE_JSON_SCHEMA}
        else:
            if not isinstance(schema, Mapping) or schema.get("type") != "object":
                raise ValueError(f"schema must be a JSON schema of an object (type 'object'), got {schema!r}")
            schema_name = _check_name(schema.get("title", schema_name), "schema['title'] (or schema_name)")
            schema = {**schema, "title": schema_name}
        data = json.dumps(_to_jsonable(payload, "payload"), allow_nan=False, separators=(",", ":")).encode()
        channel = self._channel(topic, schema_name,
                                lambda: foxglove.Channel(topic, schema=dict(schema), context=self._context))
        channel.log(data, log_time=t_ns)
        self._sent()

    def close(self) -> None:
        """Finish the file (last chunk, summary with indexes and statistics, footer), fsync it, and
        stop the live server. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.close()
            fd = os.open(self._path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        finally:
            for channel, _ in self._channels.values():
                channel.close()
            if self._server is not None:
                self._server.stop()

    def __enter__(self) -> EpisodeLogger:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()  # also on exceptions, which then propagate

    def __repr__(self) -> str:
        return f"EpisodeLogger({str(self._path)!r}, {'closed' if self._closed else 'open'})"


# --------------------------------------------------------------------------------------------
# the scene's geometry


_GEOM_PLANE, _GEOM_SPHERE, _GEOM_CAPSULE, _GEOM_ELLIPSOID, _GEOM_CYLINDER, _GEOM_BOX, _GEOM_MESH = 0, 2, 3, 4, 5, 6, 7
_HINGE, _SLIDE = 3, 2
_PLANE_THICKNESS_M = 0.002
_INFINITE_PLANE_HALF_M = 2.0


def _geom_primitives(model, g: int, T_frame_geom: np.ndarray, rgba: np.ndarray) -> dict[str, list]:
    """Foxglove primitives of MuJoCo geom ``g`` posed at ``T_frame_geom`` (4, 4) in its entity's
    frame; empty for types Foxglove cannot draw (height fields, SDFs)."""
    t = int(model.geom_type[g])
    size = np.asarray(model.geom_size[g], np.float64)
    colour = _color(rgba)
    out: dict[str, list] = {"cubes": [], "spheres": [], "cylinders": [], "triangles": []}
    if t == _GEOM_BOX:
        out["cubes"].append(fm.CubePrimitive(pose=_pose(T_frame_geom), size=_vec3(2 * size), color=colour))
    elif t == _GEOM_PLANE:
        half = np.where(size[:2] > 0, size[:2], _INFINITE_PLANE_HALF_M)
        T = T_frame_geom.copy()
        T[:3, 3] = T_frame_geom[:3, 3] - T_frame_geom[:3, 2] * _PLANE_THICKNESS_M / 2  # its top is the plane
        out["cubes"].append(fm.CubePrimitive(pose=_pose(T), size=_vec3([2 * half[0], 2 * half[1], _PLANE_THICKNESS_M]),
                                             color=colour))
    elif t in (_GEOM_SPHERE, _GEOM_ELLIPSOID):
        radii = np.full(3, size[0]) if t == _GEOM_SPHERE else size
        out["spheres"].append(fm.SpherePrimitive(pose=_pose(T_frame_geom), size=_vec3(2 * radii), color=colour))
    elif t in (_GEOM_CYLINDER, _GEOM_CAPSULE):
        r, h = size[0], size[1]
        out["cylinders"].append(fm.CylinderPrimitive(pose=_pose(T_frame_geom), size=_vec3([2 * r, 2 * r, 2 * h]),
                                                     bottom_scale=1.0, top_scale=1.0, color=colour))
        if t == _GEOM_CAPSULE:
            for sign in (-1.0, 1.0):
                T = T_frame_geom.copy()
                T[:3, 3] = T_frame_geom[:3, 3] + sign * h * T_frame_geom[:3, 2]
                out["spheres"].append(fm.SpherePrimitive(pose=_pose(T), size=_vec3([2 * r] * 3), color=colour))
    elif t == _GEOM_MESH:
        m = int(model.geom_dataid[g])
        v0, nv = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
        f0, nf = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
        vertices = np.asarray(model.mesh_vert[v0:v0 + nv], np.float64)
        faces = np.asarray(model.mesh_face[f0:f0 + nf], np.int64).ravel()
        out["triangles"].append(fm.TriangleListPrimitive(pose=_pose(T_frame_geom),
                                                         points=[_point(p) for p in vertices[faces]], color=colour))
    return out


def _T_from_pos_quat(pos, quat_wxyz) -> np.ndarray:
    from jaxreorient.geometry import matrix_from_quat_wxyz

    T = np.eye(4)
    T[:3, :3] = matrix_from_quat_wxyz(np.asarray(quat_wxyz, np.float64), xp=np)
    T[:3, 3] = pos
    return T


class SceneModel:
    """The arm and the rest of a MuJoCo scene as Foxglove sees it: scene entities of their geometry
    and the arm's link frames from joint angles (MuJoCo's own forward kinematics).

    The model's world frame is the log's ``world`` frame. The arm is every body in the subtree of
    ``arm_base_body``; each arm body ``b`` is a frame ``arm/<b>`` and an entity locked to it. Geoms
    of bodies welded to the world outside that subtree (a table) form one entity in ``world``; the
    geoms of ``object_body`` (if given) one entity locked to the frame ``object_frame`` (the true
    object, whose pose the log carries). Boxes, planes, spheres, ellipsoids, cylinders, capsules
    and meshes are drawn (colours from the geom or its material; textures are not).

    Args:
      model: a compiled ``mujoco.MjModel``, MJCF text, or a path to an MJCF file.
      arm_base_body: name of the arm's base body.
      object_body: name of the object's body (its frame must be the object frame), or None.
      object_frame: the frame the object's geometry is locked to.
    """

    def __init__(self, model, arm_base_body: str, *, object_body: str | None = None,
                 object_frame: str = "object_true"):
        import mujoco

        if isinstance(model, (str, os.PathLike)):
            text = str(model)
            try:
                model = (mujoco.MjModel.from_xml_string(text) if text.lstrip().startswith("<")
                         else mujoco.MjModel.from_xml_path(text))
            except Exception as e:  # MuJoCo raises ValueError or its own types for XML errors
                raise ValueError(f"model does not compile as MJCF: {e}") from e
        if not isinstance(model, mujoco.MjModel):
            raise ValueError(f"model must be an MjModel, MJCF text or an MJCF path, got {type(model).__name__}")
        self._mj = mujoco
        self.model = model
        self._data = mujoco.MjData(model)
        names = [model.body(i).name for i in range(model.nbody)]
        if arm_base_body not in names:
            raise ValueError(f"arm_base_body {arm_base_body!r} is not a body of the model (bodies: {names})")
        if object_body is not None and object_body not in names:
            raise ValueError(f"object_body {object_body!r} is not a body of the model (bodies: {names})")
        base = names.index(arm_base_body)

        def in_subtree(b: int, root: int) -> bool:
            while b > 0 and b != root:
                b = int(model.body_parentid[b])
            return b == root

        self._arm_bodies = [b for b in range(model.nbody) if in_subtree(b, base)]
        obj = names.index(object_body) if object_body is not None else None
        self._object_bodies = [] if obj is None else [b for b in range(model.nbody) if in_subtree(b, obj)]
        self._object_root = obj
        self.object_frame = _check_name(object_frame, "object_frame")
        self.link_names = tuple(names[b] for b in self._arm_bodies)
        """The arm's bodies, base first."""
        self.link_frames = tuple(f"arm/{n}" for n in self.link_names)
        """Their frame ids in the log."""
        joints = [j for j in range(model.njnt) if int(model.jnt_bodyid[j]) in self._arm_bodies
                  and int(model.jnt_type[j]) in (_HINGE, _SLIDE)]
        self.joint_names = tuple(model.joint(j).name for j in joints)
        """The arm's hinge and slide joints."""
        self._joint_qadr = {model.joint(j).name: int(model.jnt_qposadr[j]) for j in joints}
        self.q_default = np.array([model.qpos0[self._joint_qadr[n]] for n in self.joint_names])
        """(n,) the joints' reference values (MuJoCo's ``qpos0``)."""
        mujoco.mj_kinematics(model, self._data)
        self._T_world_static = {b: self._body_pose(b) for b in range(model.nbody)}

    def _body_pose(self, b: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self._data.xmat[b].reshape(3, 3)
        T[:3, 3] = self._data.xpos[b]
        return T

    def _geom_rgba(self, g: int) -> np.ndarray:
        m = self.model
        rgba = np.asarray(m.geom_rgba[g], np.float64)
        if int(m.geom_matid[g]) >= 0:
            rgba = np.asarray(m.mat_rgba[int(m.geom_matid[g])], np.float64)
        return np.clip(rgba, 0.0, 1.0)

    def _entity(self, entity_id: str, frame_id: str, bodies, T_frame_body) -> dict[str, Any] | None:
        m = self.model
        prims: dict[str, list] = {"cubes": [], "spheres": [], "cylinders": [], "triangles": []}
        for b in bodies:
            for g in range(int(m.body_geomadr[b]), int(m.body_geomadr[b]) + int(m.body_geomnum[b])):
                if m.body_geomadr[b] < 0:
                    break
                rgba = self._geom_rgba(g)
                if rgba[3] <= 0:
                    continue
                T_body_geom = _T_from_pos_quat(m.geom_pos[g], m.geom_quat[g])
                for k, v in _geom_primitives(m, g, T_frame_body(b) @ T_body_geom, rgba).items():
                    prims[k].extend(v)
        if not any(prims.values()):
            return None
        return dict(frame_id=frame_id, id=entity_id, frame_locked=True, **prims)

    def entities(self) -> list[dict[str, Any]]:
        """Scene entities of the geometry (keyword dicts of ``foxglove.messages.SceneEntity`` for
        :meth:`EpisodeLogger.log_entities`): ``scene/static`` in ``world``, ``arm/<body>`` locked
        to each arm frame, ``object/geometry`` locked to ``object_frame``."""
        m = self.model
        skip = set(self._arm_bodies) | set(self._object_bodies)
        static = [b for b in range(m.nbody) if b not in skip and int(m.body_weldid[b]) == 0]
        out = [self._entity("scene/static", "world", static, lambda b: self._T_world_static[b])]
        for b, frame in zip(self._arm_bodies, self.link_frames):
            out.append(self._entity(frame, frame, [b], lambda _b: np.eye(4)))
        if self._object_root is not None:
            T_world_root_inv = np.linalg.inv(self._T_world_static[self._object_root])
            out.append(self._entity("object/geometry", self.object_frame, self._object_bodies,
                                    lambda b: T_world_root_inv @ self._T_world_static[b]))
        return [e for e in out if e is not None]

    def link_poses(self, q, joint_names: Sequence[str] | None = None) -> np.ndarray:
        """(..., L, 4, 4) ``T_world_link`` of every arm body for joint values ``q`` (..., k) of
        ``joint_names`` (default :attr:`joint_names`); joints not named keep their reference value.

        Raises:
          ValueError: ``q`` not finite or of the wrong shape, or a name that is not an arm joint.
        """
        names = tuple(self.joint_names if joint_names is None else joint_names)
        unknown = [n for n in names if n not in self._joint_qadr]
        if unknown:
            raise ValueError(f"joint_names {unknown} are not joints of the arm (its joints: {list(self.joint_names)})")
        q = np.asarray(q, np.float64)
        if q.ndim < 1 or q.shape[-1] != len(names):
            raise ValueError(f"q must have shape (..., {len(names)}) for joints {list(names)}, got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("q contains NaN or inf")
        flat = q.reshape(-1, len(names))
        adr = np.array([self._joint_qadr[n] for n in names], np.int64)
        out = np.empty((len(flat), len(self._arm_bodies), 4, 4))
        d = self._data
        d.qpos[:] = self.model.qpos0
        bodies = np.array(self._arm_bodies)
        for i, qi in enumerate(flat):
            d.qpos[adr] = qi
            self._mj.mj_kinematics(self.model, d)
            out[i, :, :3, :3] = d.xmat[bodies].reshape(-1, 3, 3)
            out[i, :, :3, 3] = d.xpos[bodies]
        out[..., 3, :] = [0.0, 0.0, 0.0, 1.0]
        return out.reshape(*q.shape[:-1], len(self._arm_bodies), 4, 4)


def hand_path_entity(T_world_ee: np.ndarray, phases: Sequence[str], *, entity_id: str = "plan/hand_path",
                     rgba=(0.1, 0.5, 1.0, 1.0)) -> dict[str, Any]:
    """The plan as a scene entity in ``world`` (a keyword dict of ``foxglove.messages.SceneEntity``
    for :meth:`EpisodeLogger.log_entities`): a line through the hand's waypoints ``T_world_ee``
    (W, 4, 4), a sphere and the phase's name at each, and a short arrow along the approach (the
    hand's y axis) ending at the grasp."""
    T = check_rigid(T_world_ee, "T_world_ee", batch=True)
    if T.ndim != 3 or len(T) == 0:
        raise ValueError(f"T_world_ee must have shape (W, 4, 4) with W >= 1, got {T.shape}")
    phases = list(phases)
    if len(phases) != len(T) or not all(isinstance(p, str) for p in phases):
        raise ValueError(f"phases must be {len(T)} strings, one per waypoint, got {phases!r}")
    colour = _color(_check_rgba(rgba))
    points = [_point(p) for p in T[:, :3, 3]]
    ident = np.eye(4)
    line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_pose(ident), thickness=3.0,
                            scale_invariant=True, points=points, color=colour)
    spheres, texts, arrows = [], [], []
    for Ti, phase in zip(T, phases):
        P = np.eye(4)
        P[:3, 3] = Ti[:3, 3]
        spheres.append(fm.SpherePrimitive(pose=_pose(P), size=_vec3([0.012] * 3), color=colour))
        L = P.copy()
        L[2, 3] += 0.02
        texts.append(fm.TextPrimitive(pose=_pose(L), billboard=True, font_size=12.0, scale_invariant=True,
                                      color=_color((1, 1, 1, 1)), text=phase))
    if "grasp" in phases:
        Tg = T[phases.index("grasp")]
        # Arrows point along their pose's x axis: turn x onto the hand's approach direction (y).
        R = Tg[:3, :3] @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        A = np.eye(4)
        A[:3, :3], A[:3, 3] = R, Tg[:3, 3] - 0.08 * Tg[:3, 1]
        arrows.append(fm.ArrowPrimitive(pose=_pose(A), shaft_length=0.06, shaft_diameter=0.006, head_length=0.02,
                                        head_diameter=0.014, color=colour))
    return dict(frame_id="world", id=_check_name(entity_id, "entity_id"), frame_locked=False, lines=[line],
                spheres=spheres, texts=texts, arrows=arrows)


# --------------------------------------------------------------------------------------------
# the episode loop's logger


_HEAVY_REPORT_KEYS = ("snapshots", "pictures", "images", "trajectory", "waypoints")


def _report_part(execution: Mapping, key: str) -> Mapping | None:
    part = execution.get(key)
    if part is None:
        return None
    if not isinstance(part, Mapping):
        raise ValueError(f"execution[{key!r}] must be a dict, got {type(part).__name__}")
    return part


class EpisodeMcapWriter:
    """The logger of :func:`jaxreorient.loop.run_episode` (``logger=``): one ``.mcap`` file per
    episode, on the topics of :data:`TOPICS`.

    Per step (:meth:`log_step`): the camera image and its calibration; frame transforms of ``cam``,
    ``object_true`` and ``object_est`` in ``world`` and of ``grasp`` (the plan's grasp frame, else
    the spec's G_f) in ``object_est``; both bounding boxes; the metrics and the plan (typed JSON);
    the plan's hand path (from the report's ``waypoints``). With a ``scene`` model: the arm and
    scene geometry once, the arm's link frames at every step, and, from the world's execution
    report, per control step the joint states, the link frames and the true object
    (``trajectory``), and the camera images taken while the arm moved (``images``).

    Times: a step's messages are stamped at ``start_time_ns + t_s`` (the record's). The execution
    reported in seconds of the world's own clock (``trajectory["t_s"]``, ``images[i]["t_s"]``) is
    laid onto the wall-clock interval the execution took: it starts ``timings_ms["plan"]`` after
    the step's time and lasts ``timings_ms["execute"]``, the world's seconds scaled linearly into it
    (the world's seconds as they are where those timings are missing).

    Args:
        path: file to create (overwritten if it exists; its directory must exist).
        spec: the object's :class:`jaxreorient.spec.ObjectSpec` (its ``bbox_size`` and ``T_obj_grasp``).
        scene: the arm and scene as :class:`SceneModel`, or None (no arm in the log).
        q_start: (n,) the arm's joint values of ``scene.joint_names`` before the first execution
            (default: the model's reference values).
        metadata: string key/value pairs about the episode, as in :class:`EpisodeLogger`.
        start_time_ns: wall-clock nanoseconds that the records' ``t_s = 0`` stands for; default:
            when the writer is made (make it right before :func:`~jaxreorient.loop.run_episode`).
        image_rate_hz: most camera images per second logged from an execution report (None: all).
        trajectory_rate_hz: most trajectory samples per second logged (None: every control step).
        live_port: also serve the channels live on Foxglove's WebSocket at ``ws://127.0.0.1:<port>``
            (0: a free port, :attr:`live_port`); each step is sent when it is logged.
        jpeg_quality: of the logged images.
        flush_every, chunk_size, compression: as in :class:`EpisodeLogger`; by default every step
            is flushed when logged (``flush_every=0`` and a flush per :meth:`log_step`).

    A context manager: ``with EpisodeMcapWriter(path, spec) as writer: run_episode(..., logger=writer)``
    finishes the file also when the episode raises.
    """

    def __init__(self, path: str | os.PathLike, spec: Any, *, scene: SceneModel | None = None,
                 q_start: np.ndarray | None = None, metadata: dict[str, str] | None = None,
                 start_time_ns: int | None = None, image_rate_hz: float | None = None,
                 trajectory_rate_hz: float | None = None, live_port: int | None = None, jpeg_quality: int = 90,
                 flush_every: int = 0, **logger_options: Any):
        if scene is not None and not isinstance(scene, SceneModel):
            raise ValueError(f"scene must be a SceneModel or None, got {type(scene).__name__}")
        for name, rate in (("image_rate_hz", image_rate_hz), ("trajectory_rate_hz", trajectory_rate_hz)):
            if rate is not None and not (isinstance(rate, (int, float)) and not isinstance(rate, bool)
                                         and math.isfinite(rate) and rate > 0):
                raise ValueError(f"{name} must be a positive number of Hz or None, got {rate!r}")
        if isinstance(jpeg_quality, bool) or not isinstance(jpeg_quality, int) or not 0 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be an int in [0, 100], got {jpeg_quality!r}")
        if q_start is not None:
            if scene is None:
                raise ValueError("q_start needs a scene model (the joints it names)")
            q_start = _finite_array(q_start, (len(scene.joint_names),), "q_start")
        self.spec = spec
        self.scene = scene
        self.image_rate_hz = image_rate_hz
        self.trajectory_rate_hz = trajectory_rate_hz
        self.jpeg_quality = jpeg_quality
        self._q = None if scene is None else (scene.q_default.copy() if q_start is None else q_start)
        self._q_names = None if scene is None else scene.joint_names
        self.logger = EpisodeLogger(path, metadata=metadata, start_time_ns=start_time_ns, live_port=live_port,
                                    flush_every=flush_every, **logger_options)
        self._model_logged = False

    @property
    def path(self) -> Path:
        """The file being written."""
        return self.logger.path

    @property
    def live_port(self) -> int | None:
        """The live WebSocket server's port, None without one."""
        return self.logger.live_port

    # ---- pieces of a step

    def _execution_clock(self, record, execution: Mapping, world_times: np.ndarray):
        """Maps seconds of the world's clock during the execution to seconds since the episode start."""
        t = float(record.t_s)
        timings = getattr(record, "timings_ms", None) or {}
        plan_ms = timings.get("plan")
        exec_ms = timings.get("execute")
        start = t + (plan_ms / 1e3 if isinstance(plan_ms, (int, float)) and math.isfinite(plan_ms) and plan_ms > 0
                     else 0.0)
        span = float(world_times.max()) if world_times.size else 0.0
        sim_s = execution.get("sim_seconds")
        if isinstance(sim_s, (int, float)) and math.isfinite(sim_s):
            span = max(span, float(sim_s))
        wall = exec_ms / 1e3 if isinstance(exec_ms, (int, float)) and math.isfinite(exec_ms) and exec_ms > 0 else span
        scale = wall / span if span > 0 else 0.0
        return lambda tw: start + np.asarray(tw, np.float64) * scale

    @staticmethod
    def _subsample(t: np.ndarray, rate_hz: float | None) -> np.ndarray:
        """Indices of samples at most ``rate_hz`` apart in ``t`` (s), first and last kept."""
        if rate_hz is None or len(t) <= 2:
            return np.arange(len(t))
        keep, next_t = [], -np.inf
        for i, ti in enumerate(t):
            if ti >= next_t - 1e-12:
                keep.append(i)
                next_t = ti + 1.0 / rate_hz
        if keep[-1] != len(t) - 1:
            keep.append(len(t) - 1)
        return np.asarray(keep)

    def _prepare_execution(self, record, execution: Mapping) -> dict[str, Any]:
        """The execution report, checked and converted: what :meth:`_write_execution` logs."""
        out: dict[str, Any] = {"motion": None, "images": [], "path": None, "q_after": None}
        traj = _report_part(execution, "trajectory")
        images = execution.get("images") or []
        if not isinstance(images, (list, tuple)) or not all(isinstance(i, Mapping) for i in images):
            raise ValueError("execution['images'] must be a list of {'t_s', 'phase', 'rgb'} dicts")
        image_t = np.array([_seconds(im.get("t_s"), f"execution['images'][{i}]['t_s']") for i, im in enumerate(images)])
        for i, im in enumerate(images):
            rgb = np.asarray(im.get("rgb"))
            if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or 0 in rgb.shape:
                raise ValueError(f"execution['images'][{i}]['rgb'] must be a (H, W, 3) uint8 image, got shape "
                                 f"{rgb.shape} dtype {rgb.dtype}")
        t_world = np.zeros(0)
        if traj is not None:
            t_world = np.asarray(traj.get("t_s"), np.float64) if traj.get("t_s") is not None else np.zeros((0, 0))
            if t_world.ndim != 1 or len(t_world) == 0 or not np.all(np.isfinite(t_world)) or np.any(t_world < 0):
                raise ValueError("execution['trajectory']['t_s'] must be (N,) finite seconds >= 0 with N >= 1")
            n = len(t_world)
            names = traj.get("joint_names")
            if not isinstance(names, (list, tuple)) or not names or not all(isinstance(x, str) and x for x in names):
                raise ValueError("execution['trajectory']['joint_names'] must be a list of joint names")
            q = _finite_array(traj.get("q"), (n, len(names)), "execution['trajectory']['q']")
            T_obj = traj.get("T_world_obj")
            if T_obj is not None:
                T_obj = check_rigid(T_obj, "execution['trajectory']['T_world_obj']", batch=True)
                if T_obj.shape != (n, 4, 4):
                    raise ValueError(f"execution['trajectory']['T_world_obj'] must have shape {(n, 4, 4)}, "
                                     f"got {T_obj.shape}")
            keep = self._subsample(t_world, self.trajectory_rate_hz)
            arm = [] if self.scene is None else [i for i, name in enumerate(names) if name in self.scene.joint_names]
            frames: list[str] = []
            T_frames = np.zeros((len(keep), 0, 4, 4))
            if arm:
                frames += list(self.scene.link_frames)
                T_frames = self.scene.link_poses(q[keep][:, arm], [names[i] for i in arm])
                q_after = self._q.copy()  # the arm stays where the execution left it until the next one
                index = {n_: k for k, n_ in enumerate(self._q_names)}
                for i in arm:
                    q_after[index[names[i]]] = q[-1, i]
                out["q_after"] = q_after
            if T_obj is not None:
                frames.append("object_true")
                T_frames = np.concatenate([T_frames, T_obj[keep][:, None]], axis=1)
            out["motion"] = (t_world[keep], list(names), q[keep], frames, T_frames)
        clock = self._execution_clock(record, execution, np.concatenate([t_world, image_t]))
        if out["motion"] is not None:
            out["motion"] = (clock(out["motion"][0]), *out["motion"][1:])
        if images:
            order = np.argsort(image_t, kind="stable")
            out["images"] = [(float(clock(image_t[i])), images[i]["rgb"])
                             for i in order[self._subsample(image_t[order], self.image_rate_hz)]]
        waypoints = _report_part(execution, "waypoints")
        if waypoints is not None and waypoints.get("T_world_ee") is not None:
            T_ee = check_rigid(waypoints["T_world_ee"], "execution['waypoints']['T_world_ee']", batch=True)
            phases = waypoints.get("phase", ())
            if (T_ee.ndim != 3 or not isinstance(phases, (list, tuple)) or len(phases) != len(T_ee)
                    or not all(isinstance(p, str) for p in phases)):
                raise ValueError(f"execution['waypoints']['phase'] must be {len(T_ee)} strings, one per waypoint, "
                                 f"got {phases!r}")
            out["path"] = hand_path_entity(T_ee, phases)
        return out

    def _write_execution(self, prepared: Mapping[str, Any]) -> None:
        log = self.logger
        if prepared["motion"] is not None:
            t_log, names, q, frames, T_frames = prepared["motion"]
            for tl, qi in zip(t_log, q):
                log.log_joint_states(float(tl), names, qi)
            if frames:
                log.log_transform_series(t_log, "world", frames, T_frames, topic=TOPICS["motion_tf"])
        for tl, rgb in prepared["images"]:
            log.log_image(tl, rgb, frame_id="cam", jpeg_quality=self.jpeg_quality)
        if prepared["q_after"] is not None:
            self._q = prepared["q_after"]

    # ---- the logger contract

    def log_step(self, record: Any, frame: Any) -> None:
        """Log one :class:`jaxreorient.loop.StepRecord` with the :class:`jaxreorient.world.Frame` it
        was estimated from, and the execution the record's report describes; flush.

        Raises:
          ValueError: a bad frame, pose or execution report (naming it, e.g.
            ``execution['trajectory']['q']``), before anything of the step is written.
        """
        t = _seconds(record.t_s, "record.t_s")
        log, spec = self.logger, self.spec
        self.logger._time_ns(t)
        # Everything checked first, so that a bad step writes nothing.
        rgb = np.asarray(frame.rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or 0 in rgb.shape:
            raise ValueError(f"frame.rgb must be a (H, W, 3) uint8 image, got shape {rgb.shape} dtype {rgb.dtype}")
        _finite_array(frame.K, (3, 3), "frame.K")
        execution = record.execution if isinstance(record.execution, Mapping) else None
        waypoints = None if execution is None else _report_part(execution, "waypoints")
        T_obj_grasp = spec.T_obj_grasp
        if waypoints is not None and waypoints.get("T_obj_grasp") is not None:
            T_obj_grasp = waypoints["T_obj_grasp"]
        tf = {"cam": ("world", check_rigid(frame.T_world_cam, "frame.T_world_cam"))}
        if record.T_world_obj_true is not None:
            tf["object_true"] = ("world", check_rigid(record.T_world_obj_true, "record.T_world_obj_true"))
        if record.T_world_obj_est is not None:
            tf["object_est"] = ("world", check_rigid(record.T_world_obj_est, "record.T_world_obj_est"))
            tf["grasp"] = ("object_est", check_rigid(T_obj_grasp, "the grasp frame T_obj_grasp"))
        metrics = {k: v for k, v in record.to_dict().items() if k not in ("execution", "plan")}
        metrics["execution"] = None if execution is None else {
            k: v for k, v in execution.items() if k not in _HEAVY_REPORT_KEYS}
        metrics = _to_jsonable(metrics, "metrics")
        plan = None if record.plan is None else _to_jsonable(record.plan, "record.plan")
        prepared = None if execution is None else self._prepare_execution(record, execution)

        if not self._model_logged and self.scene is not None:
            log.log_entities(0.0, self.scene.entities(), topic=TOPICS["model"])
            self._model_logged = True
        log.log_image(t, rgb, frame_id="cam", jpeg_quality=self.jpeg_quality)
        log.log_camera_calibration(t, frame.K, rgb.shape[1], rgb.shape[0], frame_id="cam")
        log.log_transforms(t, tf)
        if self.scene is not None:
            T = self.scene.link_poses(self._q, self._q_names)
            log.log_transforms(t, {f: ("world", T_l) for f, T_l in zip(self.scene.link_frames, T)},
                               topic=TOPICS["motion_tf"])
        if record.T_world_obj_true is not None:
            log.log_box(t, "bbox_true", "object_true", spec.bbox_size, rgba=(0.2, 0.9, 0.2, 0.35))
        if record.T_world_obj_est is not None:
            log.log_box(t, "bbox_est", "object_est", spec.bbox_size, rgba=(1.0, 0.9, 0.0, 0.35))
        log.log_json(t, TOPICS["metrics"], metrics, schema=METRICS_SCHEMA)
        if plan is not None:
            log.log_json(t, TOPICS["plan"], plan, schema=PLAN_SCHEMA)
        if prepared is not None:
            if prepared["path"] is not None:
                log.log_entities(t, [prepared["path"]], topic=TOPICS["plan_path"])
            self._write_execution(prepared)
        log.flush()

    def close(self) -> None:
        """Finish the file (see :meth:`EpisodeLogger.close`). Idempotent."""
        self.logger.close()

    def __enter__(self) -> EpisodeMcapWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"EpisodeMcapWriter({str(self.path)!r}, {'closed' if self.logger.closed else 'open'})"


# --------------------------------------------------------------------------------------------
# reader


class LoggedMessage(NamedTuple):
    """One message read back from an episode log."""

    topic: str
    schema_name: str
    log_time_ns: int
    message: Any
    """A protobuf message (classes rebuilt from the file's own schema), a dict (JSON), or the
    raw bytes for any other encoding."""


class EpisodeMessages(list):
    """The messages of an episode log in file order (a list of :class:`LoggedMessage`).

    Attributes:
        truncated: True when the file ends before its footer (e.g. the writer was killed); the
            list then holds every message in the complete chunks before the damage.
        error: what stopped the read when ``truncated``, else None.
        metadata: MCAP metadata records, name -> {key: value}.
        schemas: topic -> (schema name, schema encoding, schema data bytes).
    """

    def __init__(self, messages=(), *, truncated: bool = False, error: str | None = None, metadata=None):
        super().__init__(messages)
        self.truncated = truncated
        self.error = error
        self.metadata: dict[str, dict[str, str]] = dict(metadata or {})
        self.schemas: dict[str, tuple[str, str, bytes]] = {}


# Errors a linear read raises where the file stops mid-record or a partially written chunk fails
# its decompression or CRC check.
_TRUNCATION_ERRORS: tuple[type[BaseException], ...] = (McapError, struct.error, ValueError)
try:
    import zstandard

    _TRUNCATION_ERRORS += (zstandard.ZstdError,)
except ImportError:  # pragma: no cover - mcap then cannot read zstd chunks either
    pass
try:
    import lz4.frame  # noqa: F401

    _TRUNCATION_ERRORS += (RuntimeError,)  # lz4 reports a short frame as RuntimeError
except ImportError:  # pragma: no cover
    pass


class JsonDecoderFactory(_McapDecoderFactory):
    """Decodes ``json`` messages to dicts for ``mcap.reader.make_reader(..., decoder_factories=[
    mcap_protobuf.decoder.DecoderFactory(), JsonDecoderFactory()])`` on complete files."""

    def decoder_for(self, message_encoding: str, schema: Schema | None):
        return json.loads if message_encoding == MessageEncoding.JSON else None


def read_messages(path: str | os.PathLike) -> EpisodeMessages:
    """Read every message of an ``.mcap`` file, decoding protobuf and JSON.

    Reads linearly (``mcap.stream_reader.StreamReader`` with CRC checks), so it needs no summary
    and tolerates a truncated file: it returns what precedes the damage with ``truncated=True``.
    A file that does not start with the MCAP magic raises ValueError.
    """
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    raw: list[Message] = []
    out = EpisodeMessages()
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True)
        seen_record = False
        try:
            # Only parse here: a decoding error of a complete record is a real error, not truncation.
            for record in reader.records:
                seen_record = True
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    out.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Message):
                    raw.append(record)
        except InvalidMagic:
            if not seen_record:
                raise ValueError(f"{path} is not an MCAP file") from None
            out.truncated, out.error = True, "bad magic after the footer"
        except _TRUNCATION_ERRORS as e:
            out.truncated, out.error = True, f"{type(e).__name__}: {e}"
    # The generator ends cleanly only after the footer and the closing magic.
    for channel in channels.values():
        schema = schemas.get(channel.schema_id)
        if schema is not None:
            out.schemas[channel.topic] = (schema.name, schema.encoding, bytes(schema.data))
    decoders: dict[int, Any] = {}
    factories = (DecoderFactory(), JsonDecoderFactory())
    for record in raw:
        out.append(_decode(record, channels, schemas, decoders, factories))
    return out


def _decode(record: Message, channels, schemas, decoders, factories) -> LoggedMessage:
    channel = channels[record.channel_id]
    schema = schemas.get(channel.schema_id)
    if channel.id not in decoders:
        found = (fac.decoder_for(channel.message_encoding, schema) for fac in factories)
        decoders[channel.id] = next((d for d in found if d is not None), bytes)
    return LoggedMessage(
        channel.topic, schema.name if schema else "", record.log_time, decoders[channel.id](record.data)
    )
