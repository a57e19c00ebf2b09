"""Episode logs as MCAP files that open in Foxglove.

One ``.mcap`` file per episode. Camera frames, calibration, frame transforms and the object's
bounding box use Foxglove's published protobuf schemas (``foxglove_schemas_protobuf``; the schema
records are built from the compiled descriptors by ``mcap_protobuf.schema.register_schema``, never
typed by hand). Plans and metrics are JSON messages (MCAP ``json`` encoding, one permissive
``jsonschema`` schema per topic).

Time: every ``t_s`` is seconds (finite, >= 0) since the episode start. It becomes the record's
``log_time`` and ``publish_time`` in integer nanoseconds and the message's own ``timestamp``, so
Foxglove shows the episode starting at 1970-01-01T00:00:00. Messages may be logged in any time
order.

Durability: by default every message is flushed to the operating system as it is written (the
MCAP chunk in progress is closed and the file's buffer flushed), so a process killed with SIGKILL
leaves a file holding every message logged before the kill. Such a file has no summary or footer:
``mcap.reader.make_reader(f).iter_messages()`` looks for the footer first and fails on it, so use
:func:`read_messages` here (a linear read that stops at the damaged tail), open it in Foxglove
(which reads unindexed files linearly), or repair it with the ``mcap recover`` CLI.

Files carry a format version in a metadata record named ``jaxreorient.episode_log``; the
user's ``metadata`` goes into one named ``episode``.

:class:`EpisodeLogger` writes messages; :class:`EpisodeMcapWriter` is the logger of
:func:`jaxreorient.loop.run_episode` (``logger=``): per step, the camera image and calibration, the
frame transforms of camera, true and estimated object and grasp, both bounding boxes, the metrics
and the plan. :func:`read_messages` reads a file back.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.decoder import DecoderFactory as _McapDecoderFactory
from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER as _MCAP_LIBRARY
from mcap.writer import CompressionType
from mcap.writer import Writer as _McapWriter
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.schema import register_schema

from jaxreorient.geometry import check_rigid, project_orthonormal_np, quat_wxyz_from_matrix

__all__ = [
    "FORMAT_VERSION",
    "EpisodeLogger",
    "EpisodeMcapWriter",
    "LoggedMessage",
    "EpisodeMessages",
    "JsonDecoderFactory",
    "read_messages",
]

FORMAT_VERSION = 1
"""Version of this module's file layout (topics, schemas, metadata), stored in every file."""

_FORMAT_METADATA_NAME = "jaxreorient.episode_log"
_USER_METADATA_NAME = "episode"
_MAX_T_S = (2**63 - 1) / 1e9  # log_time is uint64, protobuf Timestamp seconds int64
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_PERMISSIVE_JSON_SCHEMA = json.dumps({"type": "object"}).encode()
# mcap < 1.6 has no public Writer.flush (finish the open chunk); there we close a chunk after every
# message instead (chunk_size 0), which is what flush_every=1 amounts to anyway.
_WRITER_HAS_FLUSH = hasattr(_McapWriter, "flush")


# --------------------------------------------------------------------------------------------
# validation and conversion helpers


def _time_ns(t_s: Any) -> int:
    """``t_s`` seconds (finite, >= 0) -> integer nanoseconds."""
    a = np.asarray(t_s) if isinstance(t_s, (int, float, np.ndarray, np.generic)) else None
    if a is None or a.ndim != 0 or a.dtype.kind not in "iuf":  # rejects bools and strings too
        raise ValueError(f"t_s must be a real scalar in seconds, got {t_s!r}")
    t = float(a)
    if not math.isfinite(t) or t < 0.0 or t > _MAX_T_S:
        raise ValueError(f"t_s must be finite, >= 0 and <= {_MAX_T_S:.3g} s, got {t!r}")
    return int(round(t * 1e9))


def _check_name(value: Any, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    return value


def _finite_array(x: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite, got {a.tolist()}")
    return a


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` (Foxglove's order) of a rotation ``R`` (3, 3),
    first projected onto SO(3) so that matrices orthonormal only to float32 precision give the
    nearest rotation."""
    q = quat_wxyz_from_matrix(project_orthonormal_np(R), xp=np)
    return q[[1, 2, 3, 0]]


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


def _set_vec3(v3: Any, xyz: np.ndarray) -> None:
    v3.x, v3.y, v3.z = (float(c) for c in xyz)


def _set_quat(q: Any, R: np.ndarray) -> None:
    # Foxglove's Quaternion fields are x, y, z, w (not MuJoCo's wxyz).
    q.x, q.y, q.z, q.w = (float(c) for c in _quat_xyzw(R))


# --------------------------------------------------------------------------------------------
# writer


class EpisodeLogger:
    """Writes one episode to one ``.mcap`` file.

    Args:
        path: file to create (overwritten if it exists; its directory must exist).
        metadata: string key/value pairs about the episode (object, seed, config...), stored in an
            MCAP metadata record named ``episode``.
        flush_every: flush after every this many messages. 1 (default): each message is on disk
            (in the OS page cache) before its ``log_*`` call returns, at the price of one MCAP
            chunk per message (about 100 bytes of index each). 0: flush only when a chunk fills
            up and at :meth:`close`.
        chunk_size: bytes of uncompressed records after which a chunk is closed even between
            flushes (with mcap < 1.6, which cannot close a chunk on demand, every message closes
            its chunk whatever this says).
        compression: chunk compression, ``"zstd"``, ``"lz4"`` or ``"none"``.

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
    ):
        if metadata is not None:
            if not isinstance(metadata, Mapping) or not all(
                isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()
            ):
                raise ValueError(f"metadata must map str to str, got {metadata!r}")
        if isinstance(flush_every, bool) or not isinstance(flush_every, int) or flush_every < 0:
            raise ValueError(f"flush_every must be an int >= 0, got {flush_every!r}")
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 0:
            raise ValueError(f"chunk_size must be an int >= 0, got {chunk_size!r}")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        self._path = Path(path)
        self._flush_every = flush_every
        self._file = open(self._path, "wb")
        self._can_flush_chunk = _WRITER_HAS_FLUSH
        self._writer = _McapWriter(
            self._file, chunk_size=chunk_size if self._can_flush_chunk else 0, compression=_COMPRESSION[compression]
        )
        self._writer.start(profile="", library=f"jaxreorient.logging_mcap/{FORMAT_VERSION} {_MCAP_LIBRARY}")
        self._writer.add_metadata(_FORMAT_METADATA_NAME, {"format_version": str(FORMAT_VERSION)})
        if metadata:
            self._writer.add_metadata(_USER_METADATA_NAME, dict(metadata))
        self._file.flush()
        self._proto_schemas: dict[str, int] = {}  # protobuf full name -> schema id
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._sequence: dict[str, int] = {}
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

    # ---- internals

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"EpisodeLogger for {self._path} is closed; cannot write to it")

    def _channel(self, topic: str, schema_name: str, make_schema, message_encoding: str) -> int:
        """Channel id for ``topic``, registering schema and channel on first use; one schema per topic."""
        if topic in self._channels:
            channel_id, existing = self._channels[topic]
            if existing != schema_name:
                raise ValueError(f"topic {topic!r} carries {existing} messages, cannot log a {schema_name} on it")
            return channel_id
        schema_id = make_schema()
        channel_id = self._writer.register_channel(topic=topic, message_encoding=message_encoding, schema_id=schema_id)
        self._channels[topic] = (channel_id, schema_name)
        return channel_id

    def _write(self, topic: str, channel_id: int, t_ns: int, data: bytes) -> None:
        seq = self._sequence.get(topic, 0)
        self._sequence[topic] = seq + 1
        self._writer.add_message(channel_id=channel_id, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)
        self._unflushed += 1
        if self._flush_every and self._unflushed >= self._flush_every:
            self.flush()

    def _write_proto(self, topic: str, t_ns: int, message: Any) -> None:
        _check_name(topic, "topic")
        cls = type(message)
        name = cls.DESCRIPTOR.full_name

        def make_schema() -> int:
            if name not in self._proto_schemas:
                self._proto_schemas[name] = register_schema(self._writer, cls)
            return self._proto_schemas[name]

        channel_id = self._channel(topic, name, make_schema, MessageEncoding.Protobuf)
        self._write(topic, channel_id, t_ns, message.SerializeToString())

    # ---- public API

    def flush(self) -> None:
        """Close the chunk in progress and hand everything written so far to the OS (no fsync)."""
        self._check_open()
        if self._can_flush_chunk:
            self._writer.flush()  # finishes the open chunk and flushes our file object
        else:
            self._file.flush()  # every chunk is already closed (chunk_size 0)
        self._unflushed = 0

    def log_image(
        self,
        t_s: float,
        rgb: np.ndarray,
        *,
        topic: str = "/camera/image",
        frame_id: str = "cam",
        format: str = "jpeg",
        jpeg_quality: int = 90,
    ) -> None:
        """Log an RGB frame ``rgb`` (H, W, 3) uint8 as a ``foxglove.CompressedImage``.

        ``format`` is ``"jpeg"`` (lossy, ``jpeg_quality`` 0-100) or ``"png"`` (lossless).
        ``frame_id`` names the camera's optical frame (OpenCV convention, as Foxglove expects).
        """
        self._check_open()
        t_ns = _time_ns(t_s)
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
        msg = CompressedImage(frame_id=frame_id, data=buf.tobytes(), format=format)
        msg.timestamp.FromNanoseconds(t_ns)
        self._write_proto(topic, t_ns, msg)

    def log_camera_calibration(
        self,
        t_s: float,
        K: np.ndarray,
        width: int,
        height: int,
        *,
        topic: str = "/camera/calibration",
        frame_id: str = "cam",
        D: np.ndarray | None = None,
    ) -> None:
        """Log pinhole intrinsics ``K`` (3, 3) (pixels) for ``width`` x ``height`` images as a
        ``foxglove.CameraCalibration``, so Foxglove can draw 3-D scene content over the image.

        ``D`` (5,): OpenCV ``plumb_bob`` distortion ``(k1, k2, p1, p2, k3)``; default none (zeros).
        ``R`` is the identity and ``P = [K | 0]`` (a monocular camera).
        """
        self._check_open()
        t_ns = _time_ns(t_s)
        _check_name(frame_id, "frame_id")
        K = _finite_array(K, (3, 3), "K")
        if not (K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and np.array_equal(K[2], [0.0, 0.0, 1.0])):
            raise ValueError(f"K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
        for name, v in (("width", width), ("height", height)):
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"{name} must be a positive int (pixels), got {v!r}")
        D = np.zeros(5) if D is None else _finite_array(D, (5,), "D")
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        msg = CameraCalibration(
            frame_id=frame_id,
            width=int(width),
            height=int(height),
            distortion_model="plumb_bob",
            D=D.tolist(),
            K=K.ravel().tolist(),
            R=np.eye(3).ravel().tolist(),
            P=P.ravel().tolist(),
        )
        msg.timestamp.FromNanoseconds(t_ns)
        self._write_proto(topic, t_ns, msg)

    def log_transforms(
        self, t_s: float, transforms: dict[str, tuple[str, np.ndarray]], *, topic: str = "/tf"
    ) -> None:
        """Log ``{child_frame_id: (parent_frame_id, T_parent_child (4, 4), metres)}`` as one
        ``foxglove.FrameTransforms`` message (rotation as an x, y, z, w unit quaternion)."""
        self._check_open()
        t_ns = _time_ns(t_s)
        if not isinstance(transforms, Mapping) or not transforms:
            raise ValueError(f"transforms must be a non-empty dict child -> (parent, T), got {transforms!r}")
        msg = FrameTransforms()
        for child, value in transforms.items():
            _check_name(child, "child frame id")
            if not isinstance(value, tuple) or len(value) != 2:
                raise ValueError(f"transforms[{child!r}] must be a (parent_frame_id, T_parent_child) tuple, got {value!r}")
            parent, T = value
            _check_name(parent, f"parent frame id of {child!r}")
            if parent == child:
                raise ValueError(f"frame {child!r} cannot be its own parent")
            T = check_rigid(T, f"T_{parent}_{child}")
            tf = msg.transforms.add(parent_frame_id=parent, child_frame_id=child)
            tf.timestamp.FromNanoseconds(t_ns)
            _set_vec3(tf.translation, T[:3, 3])
            _set_quat(tf.rotation, T[:3, :3])
        self._write_proto(topic, t_ns, msg)

    def log_box(
        self,
        t_s: float,
        entity_id: str,
        frame_id: str,
        size_xyz: np.ndarray,
        *,
        T_frame_boxcentre: np.ndarray | None = None,
        rgba=(1, 1, 0, 0.4),
        topic: str = "/scene",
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
        t_ns = _time_ns(t_s)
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
        colour = _finite_array(rgba, (4,), "rgba")
        if np.any(colour < 0) or np.any(colour > 1):
            raise ValueError(f"rgba must lie in [0, 1], got {colour.tolist()}")
        entity = SceneEntity(frame_id=frame_id, id=entity_id, frame_locked=bool(frame_locked))
        entity.timestamp.FromNanoseconds(t_ns)
        cube: CubePrimitive = entity.cubes.add()
        _set_vec3(cube.pose.position, T[:3, 3])
        _set_quat(cube.pose.orientation, T[:3, :3])
        _set_vec3(cube.size, size)
        cube.color.r, cube.color.g, cube.color.b, cube.color.a = (float(c) for c in colour)
        msg = SceneUpdate()
        msg.entities.append(entity)
        self._write_proto(topic, t_ns, msg)

    def log_json(self, t_s: float, topic: str, payload: dict, *, schema_name: str | None = None) -> None:
        """Log ``payload`` (a dict; numpy/JAX arrays and scalars, tuples and dataclasses are
        converted to lists, numbers and objects; NaN and +-inf become ``null``) as a JSON message.

        Each topic gets one schema, ``{"type": "object"}``, named ``schema_name`` (default
        ``"jaxreorient" + topic`` with ``/`` as ``.``, e.g. ``/plan`` -> ``jaxreorient.plan``).
        """
        self._check_open()
        t_ns = _time_ns(t_s)
        _check_name(topic, "topic")
        if not isinstance(payload, Mapping):
            raise ValueError(f"payload must be a dict, got {type(payload).__name__}")
        if schema_name is None:
            schema_name = "jaxreorient" + (topic if topic.startswith("/") else "/" + topic).replace("/", ".")
        _check_name(schema_name, "schema_name")
        data = json.dumps(_to_jsonable(payload, "payload"), allow_nan=False, separators=(",", ":")).encode()

        def make_schema() -> int:
            return self._writer.register_schema(schema_name, SchemaEncoding.JSONSchema, _PERMISSIVE_JSON_SCHEMA)

        channel_id = self._channel(topic, schema_name, make_schema, MessageEncoding.JSON)
        self._write(topic, channel_id, t_ns, data)

    def close(self) -> None:
        """Finish the file (last chunk, summary with indexes and statistics, footer), fsync and
        close it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()

    def __enter__(self) -> EpisodeLogger:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()  # also on exceptions, which then propagate

    def __repr__(self) -> str:
        return f"EpisodeLogger({str(self._path)!r}, {'closed' if self._closed else 'open'})"


# --------------------------------------------------------------------------------------------
# the episode loop's logger


class EpisodeMcapWriter:
    """The logger of :func:`jaxreorient.loop.run_episode` (``logger=``): one ``.mcap`` file per episode.

    Per step (:meth:`log_step`, at the record's ``t_s``): the camera image (``/camera/image``) and its
    calibration (``/camera/calibration``, from the frame's ``K`` and image size); frame transforms
    (``/tf``) of ``cam``, ``object_true`` and ``object_est`` in ``world`` and of ``grasp`` (the object's
    task grasp ``spec.T_obj_grasp``) in ``object_est``; the true and estimated bounding boxes
    (``/scene``); the step's metrics (``/metrics``, the record without pictures) and its plan (``/plan``).

    Args:
        path: file to create (overwritten if it exists; its directory must exist).
        spec: the object's :class:`jaxreorient.spec.ObjectSpec` (its ``bbox_size`` and ``T_obj_grasp``).
        metadata: string key/value pairs about the episode, as in :class:`EpisodeLogger`.
        **logger_options: ``flush_every``, ``chunk_size``, ``compression`` of :class:`EpisodeLogger`.

    A context manager: ``with EpisodeMcapWriter(path, spec) as writer: run_episode(..., logger=writer)``
    finishes the file also when the episode raises.
    """

    def __init__(self, path: str | os.PathLike, spec: Any, *, metadata: dict[str, str] | None = None,
                 **logger_options: Any):
        self.spec = spec
        self.logger = EpisodeLogger(path, metadata=metadata, **logger_options)

    @property
    def path(self) -> Path:
        """The file being written."""
        return self.logger.path

    def log_step(self, record: Any, frame: Any) -> None:
        """Log one :class:`jaxreorient.loop.StepRecord` with the :class:`jaxreorient.world.Frame` it
        was estimated from."""
        t = float(record.t_s)
        log, spec = self.logger, self.spec
        rgb = np.asarray(frame.rgb)
        log.log_image(t, rgb, frame_id="cam")  # checks that rgb is (H, W, 3) uint8
        log.log_camera_calibration(t, frame.K, rgb.shape[1], rgb.shape[0], frame_id="cam")
        tf = {"cam": ("world", frame.T_world_cam)}
        if record.T_world_obj_true is not None:
            tf["object_true"] = ("world", record.T_world_obj_true)
        if record.T_world_obj_est is not None:
            tf["object_est"] = ("world", record.T_world_obj_est)
            tf["grasp"] = ("object_est", spec.T_obj_grasp)
        log.log_transforms(t, tf)
        if record.T_world_obj_true is not None:
            log.log_box(t, "bbox_true", "object_true", spec.bbox_size, rgba=(0.2, 0.9, 0.2, 0.35))
        if record.T_world_obj_est is not None:
            log.log_box(t, "bbox_est", "object_est", spec.bbox_size, rgba=(1.0, 0.9, 0.0, 0.35))
        execution = record.execution
        metrics = {k: v for k, v in record.to_dict().items() if k not in ("execution", "plan")}
        metrics["execution"] = None if execution is None else {
            k: v for k, v in execution.items() if k not in ("snapshots", "pictures")}
        log.log_json(t, "/metrics", metrics)
        if record.plan is not None:
            log.log_json(t, "/plan", record.plan)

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
    """

    def __init__(self, messages=(), *, truncated: bool = False, error: str | None = None, metadata=None):
        super().__init__(messages)
        self.truncated = truncated
        self.error = error
        self.metadata: dict[str, dict[str, str]] = dict(metadata or {})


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
