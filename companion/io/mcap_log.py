"""Session recorder: one MCAP file per flight, Foxglove-ready, written off the caller's thread.

Usage::

    with SessionRecorder("flight.mcap", RecorderConfig()) as rec:
        rec.add_metadata("config", {"camera.hfov_deg": "70", ...})
        rec.log_pose(TOPIC_POSE_TELEMETRY, t_usec, T_world_body)
        rec.log_image(TOPIC_CAMERA_IMAGE, t_usec, rgb_uint8)
        ...
    print(rec.stats())

Threading and back-pressure
    Every ``log_*`` call validates its arguments, copies arrays and puts one job on a bounded queue
    (``queue_max_messages`` jobs / ``queue_max_bytes`` bytes); it never waits for the disk. All
    encoding (JPEG/PNG, heatmap colourisation, protobuf/JSON serialisation, compression) and all
    writes run in one writer thread. When the queue is full (slow or stalled disk) the new message
    is dropped and counted per topic (:meth:`SessionRecorder.stats`); metadata is never dropped.
    If the disk fails (``OSError``, e.g. disk full) the recorder stops writing, counts every later
    message as dropped and reports the error in ``stats().error``; it never raises into the caller.
    Residual coupling: the writer thread shares the GIL; its pure-Python parts run in short slices
    (the interpreter switch interval, 5 ms), the heavy parts (OpenCV, zstd, file writes) release it.

Crash safety (``kill -9``, power loss)
    Messages go into MCAP chunks (zstd by default). The writer finishes a chunk, writes it and its
    message index and flushes (and by default fsyncs) the file whenever the chunk holds
    ``flush_interval_s`` (0.5 s) of data, by log time *or* by wall time, or reaches
    ``chunk_size_bytes``. After a crash every finished chunk is readable
    (:func:`companion.io.mcap_read.recover` / ``companion log-recover``); the loss is the chunk in
    progress plus what was still queued: at most ``flush_interval_s`` of data plus the queue's
    backlog (normally a few ms; measured <= 0.5 s + 1 message period in tests).
    Without a clean :meth:`close` the file has no summary/index; the recovery rebuilds one.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import math
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import __version__
from companion.core.frames import Pose
from companion.core.heatmaps import N_CHANNELS
from companion.core.skeleton import LINES
from companion.errors import LogError, ValidationError
from companion.io import log_schema as ls
from companion.io.mcap_encode import (
    HEATMAP_PALETTE,
    PATH_COLOURS,
    Compression,
    ImageFormat,
    _encode_rgb,
    _fg_pose,
    _json_bytes,
    _palette_legend,
    _points_array,
    _protobuf_classes,
    _schema_record,
    _sniff_format,
    _timestamp,
    annotations_message,
    calibration_message,
    colourise_heatmaps,
    log_message,
    scene_message,
)
from companion.io.recorder_config import RecorderConfig, RecorderStats

__all__ = ["HEATMAP_PALETTE", "PATH_COLOURS", "Compression", "ImageFormat", "RecorderConfig", "RecorderStats",
           "SessionRecorder", "colourise_heatmaps"]

log = logging.getLogger(__name__)


# ---- jobs and the bounded queue ------------------------------------------------------------------
class _Kind(Enum):
    MESSAGE = 1
    METADATA = 2
    STOP = 3


@dataclass
class _Job:
    kind: _Kind
    topic: str = ""
    schema: str = ""
    log_time_ns: int = 0  # wall clock
    publish_time_ns: int = 0  # session clock
    encode: Callable[[], bytes] | None = None
    nbytes: int = 0
    metadata: dict[str, str] = field(default_factory=dict)


#: The writer thread is woken once per this many queued jobs (or a forced one: metadata, stop), else it finds
#: them within ``_LINGER_S``: a 30 Hz frame's five messages and the 30 Hz publish's pose no longer wake it one by
#: one (each wake a thread switch and a GIL hand-over on the caller's, the event loop's, time).
_WAKE_EVERY = 64
_LINGER_S = 0.05


class _JobQueue:
    """Bounded FIFO (by count and bytes); ``put`` never blocks, it refuses when full. The reader is woken in
    batches (:data:`_WAKE_EVERY`, :data:`_LINGER_S`)."""

    def __init__(self, max_items: int, max_bytes: int) -> None:
        self._dq: deque[_Job] = deque()
        self._bytes = 0
        self._max_items = max_items
        self._max_bytes = max_bytes
        self._cv = threading.Condition(threading.Lock())

    def put(self, job: _Job, force: bool = False) -> bool:
        with self._cv:
            if not force and (len(self._dq) >= self._max_items or self._bytes + job.nbytes > self._max_bytes):
                return False
            self._dq.append(job)
            self._bytes += job.nbytes
            if force or len(self._dq) >= _WAKE_EVERY:
                self._cv.notify()
            return True

    def get(self, timeout_s: float | None) -> _Job | None:
        """The oldest job, or None when none came within ``timeout_s`` (None: wait for one)."""
        with self._cv:
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while not self._dq:
                wait = _LINGER_S if deadline is None else min(_LINGER_S, deadline - time.monotonic())
                if wait <= 0.0:
                    return None
                self._cv.wait(wait)
            job = self._dq.popleft()
            self._bytes -= job.nbytes
            return job

    def __len__(self) -> int:
        return len(self._dq)


# ---- the recorder ---------------------------------------------------------------------------------
class SessionRecorder:
    """Writes one session MCAP file; see the module docstring for threading and crash safety.

    ``path`` is a file path (created/truncated) or a binary file-like object with ``write``, ``tell``
    and ``flush`` (left open on close). All ``log_*`` methods take integer microseconds on the session clock,
    return True if the message was queued and False if it was dropped or decimated, and never block on I/O.
    Time base (:mod:`companion.io.log_schema`): MCAP ``publish_time`` = the session clock, ``log_time`` and the
    Foxglove ``timestamp`` fields = wall clock, ``time_usec + log_time_offset_usec`` with one offset per session.
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | IO[bytes],
        config: RecorderConfig | None = None,
        *,
        session: Mapping[str, str] | None = None,
        session_clock_now_usec: int | None = None,
        session_clock: str = "host monotonic",
        log_time_offset_usec: int | None = None,
    ) -> None:
        """``session_clock_now_usec``: the session clock's now (default host-monotonic) and ``session_clock`` its
        name, for the wall-clock offset; ``log_time_offset_usec`` sets the offset instead (a file meant to be opened
        beside another session, on its time axis)."""
        self.config = config or RecorderConfig()
        if session_clock_now_usec is None:
            session_clock_now_usec = time.monotonic_ns() // 1000
        #: wall clock (Unix us) minus session clock, fixed for the session: MCAP log_time = time_usec + this
        if log_time_offset_usec is None:
            log_time_offset_usec = time.time_ns() // 1000 - int(session_clock_now_usec)
        self.log_time_offset_usec = int(log_time_offset_usec)
        self._owns_stream = isinstance(path, str | os.PathLike)
        self.name = str(path) if self._owns_stream else getattr(path, "name", "<stream>")
        if isinstance(path, str | os.PathLike):
            try:
                Path(path).parent.mkdir(parents=True, exist_ok=True)
                self._stream: IO[bytes] = open(path, "wb")  # noqa: SIM115 (closed by the writer thread)
            except OSError as exc:
                raise LogError(f"{path}: cannot create session log: {exc.strerror}") from None
        else:
            self._stream = path
        self._queue = _JobQueue(self.config.queue_max_messages, self.config.queue_max_bytes)
        self._topic_schema: dict[str, str] = {}
        self._decimation_counter: Counter[str] = Counter()
        self._last_kept_usec: dict[str, int] = {}
        self._lock = threading.Lock()
        self._written: Counter[str] = Counter()
        self._dropped: Counter[str] = Counter()
        self._decimated: Counter[str] = Counter()
        self._bytes_written = 0
        self._chunks_flushed = 0
        self._error: str | None = None
        self._closed = False
        self._done = threading.Event()
        # Import the encoders here, not on the first message in the writer thread (imports hold the GIL).
        import cv2  # noqa: F401
        import mcap.writer  # noqa: F401

        _protobuf_classes()
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        atexit.register(self.close)
        meta = {
            "format": ls.SESSION_FORMAT,
            "format_version": ls.FORMAT_VERSION,
            "recorder": f"turbine-loc {__version__}",
            "created_unix_s": f"{time.time():.3f}",
            ls.META_LOG_TIME_OFFSET_USEC: str(self.log_time_offset_usec),
            ls.META_SESSION_CLOCK: session_clock,
        }
        meta.update(session or {})
        self.add_metadata(ls.SESSION_METADATA_NAME, meta)

    # ---- context manager -------------------------------------------------------------------------
    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- public API ------------------------------------------------------------------------------
    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add an MCAP metadata record (e.g. ``"config"``, ``"model"``); never dropped while open."""
        if not isinstance(name, str) or not name:
            raise ValidationError("metadata name must be a non-empty string")
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise ValidationError(f"metadata {name!r}: keys and values must be str (bad key {bad[0]!r})")
        if self._closed:
            log.warning("%s: metadata %r after close ignored", self.name, name)
            return
        self._queue.put(_Job(_Kind.METADATA, topic=name, metadata=dict(data)), force=True)

    def log_image(
        self,
        topic: str,
        time_usec: int,
        image: bytes | NDArray[np.uint8],
        frame_id: str = ls.FRAME_CAMERA,
    ) -> bool:
        """A camera frame: JPEG/PNG bytes (passed through unless ``image_scale`` < 1) or an RGB uint8
        array (H, W, 3) / grey (H, W), encoded per ``image_format``."""
        if not self._take(topic, self.config.image_decimation, time_usec, self.config.image_max_rate_hz):
            return False
        cfg = self.config
        if isinstance(image, bytes | bytearray | memoryview):
            data = bytes(image)
            fmt = _sniff_format(data)
            if not fmt:
                raise ValidationError(f"{topic}: image bytes are neither JPEG nor PNG")
            if cfg.image_scale == 1.0:

                def encode() -> bytes:
                    return self._image_message(time_usec, frame_id, data, fmt)

                return self._submit(topic, ls.SCHEMA_COMPRESSED_IMAGE, time_usec, encode, len(data))

            def encode_scaled() -> bytes:
                import cv2

                bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
                if bgr is None:
                    raise ValueError(f"undecodable {fmt} image")
                rgb = bgr[:, :, ::-1] if bgr.ndim == 3 else bgr
                out = _encode_rgb(self._scale(rgb), cfg.image_format, cfg.jpeg_quality)
                return self._image_message(time_usec, frame_id, out, cfg.image_format.value)

            return self._submit(topic, ls.SCHEMA_COMPRESSED_IMAGE, time_usec, encode_scaled, len(data))
        arr = np.asarray(image)
        if arr.dtype != np.uint8 or not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 3)):
            raise ValidationError(f"{topic}: image array must be uint8 (H, W, 3) RGB or (H, W), got "
                                  f"{arr.dtype} {arr.shape}")
        rgb = arr.copy()

        def encode_raw() -> bytes:
            out = _encode_rgb(self._scale(rgb), cfg.image_format, cfg.jpeg_quality)
            return self._image_message(time_usec, frame_id, out, cfg.image_format.value)

        return self._submit(topic, ls.SCHEMA_COMPRESSED_IMAGE, time_usec, encode_raw, rgb.nbytes)

    def log_heatmaps(
        self,
        topic: str,
        time_usec: int,
        stack: NDArray[np.floating[Any]],
        frame_id: str = ls.FRAME_CAMERA,
    ) -> bool:
        """A heatmap stack (7, H, W) float in 0..1 (CNN output or prior) as one colourised image
        (one colour per channel, :data:`HEATMAP_PALETTE`; legend in the channel metadata)."""
        arr = np.asarray(stack)
        if arr.ndim != 3 or arr.shape[0] != N_CHANNELS:
            raise ValidationError(f"{topic}: heatmap stack must be ({N_CHANNELS}, H, W), got {arr.shape}")
        if not self._take(topic, self.config.heatmap_decimation, time_usec, self.config.heatmap_max_rate_hz):
            return False
        s = arr.astype(np.float32, copy=True)
        cfg = self.config

        def encode() -> bytes:
            out = _encode_rgb(colourise_heatmaps(s), cfg.heatmap_format, cfg.jpeg_quality)
            return self._image_message(time_usec, frame_id, out, cfg.heatmap_format.value)

        return self._submit(topic, ls.SCHEMA_COMPRESSED_IMAGE, time_usec, encode, s.nbytes)

    def log_annotations(
        self,
        topic: str,
        time_usec: int,
        predicted_uv_px: ArrayLike,
        measured_uv_px: ArrayLike,
        polylines_uv_px: Sequence[ArrayLike] = (),
        text: str | None = None,
        uv_scale: float | None = None,
    ) -> bool:
        """Correspondences over the camera image: predicted (N, 2) and measured (N, 2) ``uv_px`` paired
        by row (drawn as blue / green points joined by yellow residual lines), optional polylines
        (each (K, 2), e.g. the projected prior skeleton, magenta) and a caption.

        ``uv_scale``: the factor from these ``uv_px`` to the pixels of the image they are drawn on; None: the
        camera image's (``image_scale``). Overlays on the heatmaps pass 1.0 with heatmap ``uv_px``."""
        pred = _points_array(predicted_uv_px, 2, f"{topic}: predicted_uv_px")
        meas = _points_array(measured_uv_px, 2, f"{topic}: measured_uv_px")
        if pred.shape != meas.shape:
            raise ValidationError(f"{topic}: predicted {pred.shape} and measured {meas.shape} must pair up")
        polys = [_points_array(p, 2, f"{topic}: polyline") for p in polylines_uv_px]
        scale = self.config.image_scale if uv_scale is None else float(uv_scale)
        if not (math.isfinite(scale) and scale > 0.0):
            raise ValidationError(f"{topic}: uv_scale must be positive, got {uv_scale}")
        caption = text if text is not None else f"{len(pred)} correspondences"

        def encode() -> bytes:
            return annotations_message(time_usec + self.log_time_offset_usec, pred, meas, polys, scale, caption)

        n = 16 * (2 * len(pred) + sum(len(p) for p in polys)) + 256
        return self._submit(topic, ls.SCHEMA_IMAGE_ANNOTATIONS, time_usec, encode, n)

    def log_pose(self, topic: str, time_usec: int, T_world_body: Pose, frame_id: str = ls.FRAME_NED) -> bool:
        """A pose ``T_frame_body`` (foxglove.PoseInFrame): telemetry, optimised, published, ground truth."""
        if not isinstance(T_world_body, Pose):
            raise ValidationError(f"{topic}: pose must be a companion.core.frames.Pose")

        def encode() -> bytes:
            from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

            ts = _timestamp(time_usec + self.log_time_offset_usec)
            msg = PoseInFrame(timestamp=ts, frame_id=frame_id, pose=_fg_pose(T_world_body))
            return bytes(msg.SerializeToString())

        return self._submit(topic, ls.SCHEMA_POSE_IN_FRAME, time_usec, encode, 128)

    def log_groundtruth(self, time_usec: int, T_world_body: Pose) -> bool:
        """SITL ground truth body pose on :data:`~companion.io.log_schema.TOPIC_POSE_GROUNDTRUTH`."""
        return self.log_pose(ls.TOPIC_POSE_GROUNDTRUTH, time_usec, T_world_body)

    def log_transform(
        self,
        time_usec: int,
        T_parent_child: Pose,
        parent_frame_id: str = ls.FRAME_NED,
        child_frame_id: str = ls.FRAME_BODY,
        topic: str = ls.TOPIC_TF,
    ) -> bool:
        """A frame transform (foxglove.FrameTransform): the pose of ``child`` in ``parent``."""
        if not isinstance(T_parent_child, Pose):
            raise ValidationError(f"{topic}: transform must be a companion.core.frames.Pose")

        def encode() -> bytes:
            return self._transform_message(time_usec, T_parent_child, parent_frame_id, child_frame_id)

        return self._submit(topic, ls.SCHEMA_FRAME_TRANSFORM, time_usec, encode, 160)

    def log_scene(
        self,
        topic: str,
        time_usec: int,
        skeleton_points_m: ArrayLike | None = None,
        skeleton_lines: Sequence[tuple[int, int]] = LINES,
        path_m: ArrayLike | None = None,
        frame_id: str = ls.FRAME_NED,
        line_thickness_m: float = 1.5,
        paths_m: Mapping[str, ArrayLike] | None = None,
    ) -> bool:
        """A 3D scene update (foxglove.SceneUpdate): the turbine skeleton (K, 3) drawn as thick lines
        with spheres at the landmarks, and/or the keyframe path (M, 3) as a line strip, and/or named paths
        ``paths_m`` (each (M, 3); entity ``path_<name>``, coloured by :data:`PATH_COLOURS` for
        ``groundtruth`` / ``telemetry`` / ``published``).

        Entities persist in Foxglove until replaced, so log the skeleton once (or when it changes) and
        the path every few keyframes: each message carries the whole path."""
        skel = None if skeleton_points_m is None else _points_array(skeleton_points_m, 3, f"{topic}: skeleton")
        path = None if path_m is None else _points_array(path_m, 3, f"{topic}: path")
        named = {str(k): _points_array(v, 3, f"{topic}: path {k}") for k, v in (paths_m or {}).items()}
        if skel is None and path is None and not named:
            raise ValidationError(f"{topic}: log_scene needs skeleton_points_m, path_m and/or paths_m")
        lines = tuple((int(i), int(j)) for i, j in skeleton_lines)
        if skel is not None and any(not (0 <= k < len(skel)) for ij in lines for k in ij):
            raise ValidationError(f"{topic}: skeleton_lines index out of range for {len(skel)} points")

        def encode() -> bytes:
            return scene_message(time_usec + self.log_time_offset_usec, frame_id, skel, lines, path, line_thickness_m,
                                 named)

        n = 40 * ((0 if skel is None else len(skel)) + (0 if path is None else len(path))
                  + sum(len(v) for v in named.values())) + 256
        return self._submit(topic, ls.SCHEMA_SCENE_UPDATE, time_usec, encode, n)

    def log_health(self, time_usec: int, state: str | Enum, quality_percent: float, reason: str = "") -> bool:
        """Localisation health (JSON): state (an enum logs its name), quality 0..100, reason."""
        d = {"time_usec": int(time_usec), "state": state.name if isinstance(state, Enum) else str(state),
             "quality_percent": float(quality_percent), "reason": str(reason)}
        return self._submit_json(ls.TOPIC_HEALTH, ls.SCHEMA_HEALTH, time_usec, d)

    def log_diagnostics(
        self, time_usec: int, name: str, values: Mapping[str, float | int | str | bool | None]
    ) -> bool:
        """Named key/value diagnostics (JSON): stage timings, queue depths, counters."""
        d = {"time_usec": int(time_usec), "name": str(name), "values": dict(values)}
        return self._submit_json(ls.TOPIC_DIAGNOSTICS, ls.SCHEMA_DIAGNOSTICS, time_usec, d)

    def log_estimate_sent(
        self, time_usec: int, pos_ned_m: ArrayLike, rpy_rad: ArrayLike, covariance: ArrayLike, reset_counter: int
    ) -> bool:
        """One VISION_POSITION_ESTIMATE as sent: pos (3,) NED m, rpy (3,) rad, covariance (21,)."""
        pos = np.array(pos_ned_m, dtype=float).reshape(-1)
        rpy = np.array(rpy_rad, dtype=float).reshape(-1)
        cov = np.array(covariance, dtype=float).reshape(-1)
        if pos.shape != (3,) or rpy.shape != (3,) or cov.shape != (21,):
            raise ValidationError(f"estimate_sent: shapes pos {pos.shape}, rpy {rpy.shape}, cov {cov.shape}; "
                                  "expected (3,), (3,), (21,)")
        d = {"time_usec": int(time_usec), "pos_ned_m": pos, "rpy_rad": rpy, "covariance": cov,
             "reset_counter": int(reset_counter)}
        return self._submit_json(ls.TOPIC_ESTIMATE_SENT, ls.SCHEMA_ESTIMATE_SENT, time_usec, d)

    def log_keyframe(
        self,
        time_usec: int,
        index: int,
        T_world_body_telemetry: Pose,
        T_world_body_optimised: Pose | None,
        counts: Mapping[str, int] | None = None,
        latency_ms: float = float("nan"),
        timings_ms: Mapping[str, float] | None = None,
    ) -> bool:
        """One keyframe record (JSON): telemetry and optimised pose, match counts, latency and timings."""
        d = {
            "time_usec": int(time_usec),
            "index": int(index),
            "telemetry": ls.pose_to_json(T_world_body_telemetry),
            "optimised": None if T_world_body_optimised is None else ls.pose_to_json(T_world_body_optimised),
            "counts": {str(k): int(v) for k, v in (counts or {}).items()},
            "latency_ms": float(latency_ms),
            "timings_ms": {str(k): float(v) for k, v in (timings_ms or {}).items()},
        }
        return self._submit_json(ls.TOPIC_KEYFRAME, ls.SCHEMA_KEYFRAME, time_usec, d)

    def log_camera_calibration(
        self,
        time_usec: int,
        width_px: int,
        height_px: int,
        K: ArrayLike,
        dist: Sequence[float] = (),
        frame_id: str = ls.FRAME_CAMERA,
        topic: str = ls.TOPIC_CAMERA_CALIBRATION,
        scale: float | None = None,
    ) -> bool:
        """The camera's intrinsics (foxglove.CameraCalibration) at the resolution of the logged images: the
        full-resolution ``K`` (3, 3) and size are scaled by ``image_scale``; ``dist`` OpenCV's coefficients
        (``plumb_bob`` for 4-5 of them, ``rational_polynomial`` for 8). Foxglove's 3D panel draws the camera
        frustum from it and its Image panel projects the 3D scene into the image. ``scale`` replaces
        ``image_scale`` (the heatmaps' calibration: their size and K, ``scale=1``)."""
        Km = np.array(K, dtype=np.float64)
        if Km.shape != (3, 3) or not np.all(np.isfinite(Km)) or width_px <= 0 or height_px <= 0:
            raise ValidationError(f"{topic}: K must be a finite (3, 3) and the size positive, got {Km.shape} "
                                  f"{width_px}x{height_px}")
        d = [float(v) for v in dist]
        s = self.config.image_scale if scale is None else float(scale)
        if not (math.isfinite(s) and 0.0 < s <= 1.0):
            raise ValidationError(f"{topic}: scale must be in (0, 1], got {scale}")
        w, h = max(1, round(width_px * s)), max(1, round(height_px * s))
        Ks = Km.copy()
        Ks[0, :] *= w / width_px
        Ks[1, :] *= h / height_px
        Ks[0, 2] = (Km[0, 2] + 0.5) * w / width_px - 0.5  # pixel centres at integers in both images
        Ks[1, 2] = (Km[1, 2] + 0.5) * h / height_px - 0.5
        model = "rational_polynomial" if len(d) >= 8 else "plumb_bob"
        d = (d + [0.0] * 5)[:5] if model == "plumb_bob" else d[:8]

        def encode() -> bytes:
            return calibration_message(time_usec + self.log_time_offset_usec, frame_id, w, h, Ks, model, d)

        return self._submit(topic, ls.SCHEMA_CAMERA_CALIBRATION, time_usec, encode, 256)

    def log_text(self, time_usec: int, level: int, name: str, message: str, file: str = "", line: int = 0) -> bool:
        """One log line (foxglove.Log, ``/log``): ``level`` a :mod:`logging` level, ``name`` the logger."""
        lv = int(level)

        def encode() -> bytes:
            return log_message(time_usec + self.log_time_offset_usec, lv, name, message, file, line)

        return self._submit(ls.TOPIC_LOG, ls.SCHEMA_LOG, time_usec, encode, 256 + len(message))

    def log_pose_error(
        self,
        topic: str,
        time_usec: int,
        T_world_body_truth: Pose,
        T_world_body: Pose,
        covariance_6x6: ArrayLike | None = None,
    ) -> bool:
        """Error of a pose against ground truth at the same time (JSON turbine_loc.PoseError; SITL only):
        position error norm and NED components (m), rotation angle of ``R_truth^T R`` (deg) and, with the 6x6
        covariance sent (x, y, z m^2 first), the position NEES ``e^T P^-1 e`` and sigma ``sqrt(trace P / 3)``."""
        if not isinstance(T_world_body_truth, Pose) or not isinstance(T_world_body, Pose):
            raise ValidationError(f"{topic}: poses must be companion.core.frames.Pose")
        e = np.asarray(T_world_body.t, dtype=float) - np.asarray(T_world_body_truth.t, dtype=float)
        c = np.clip((np.trace(T_world_body_truth.R.T @ T_world_body.R) - 1.0) / 2.0, -1.0, 1.0)
        nees: float | None = None
        sigma: float | None = None
        if covariance_6x6 is not None:
            P = np.asarray(covariance_6x6, dtype=float).reshape(6, 6)[:3, :3]
            if np.all(np.isfinite(P)):
                sigma = float(np.sqrt(max(0.0, np.trace(P) / 3.0)))
                try:
                    nees = float(e @ np.linalg.solve(P, e))
                except np.linalg.LinAlgError:
                    nees = None
        d = {"time_usec": int(time_usec), "translation_m": float(np.linalg.norm(e)), "error_ned_m": e,
             "rotation_deg": float(np.degrees(np.arccos(c))), "position_nees": nees, "position_sigma_m": sigma}
        return self._submit_json(topic, ls.SCHEMA_POSE_ERROR, time_usec, d)

    def stats(self) -> RecorderStats:
        with self._lock:
            return RecorderStats(
                written=dict(self._written),
                dropped=dict(self._dropped),
                decimated=dict(self._decimated),
                bytes_written=self._bytes_written,
                chunks_flushed=self._chunks_flushed,
                queue_depth=len(self._queue),
                error=self._error,
            )

    def close(self, timeout_s: float = 30.0) -> RecorderStats:
        """Write everything queued, the summary and index, and close the file. Idempotent.

        If the writer cannot finish within ``timeout_s`` (stalled disk) the file is left without a
        summary (readable after ``companion log-recover``) and a warning is logged."""
        if not self._closed:
            self._closed = True
            atexit.unregister(self.close)
            self._queue.put(_Job(_Kind.STOP), force=True)
        if not self._done.wait(timeout_s):
            log.warning("%s: writer did not finish within %.0f s; the file lacks its index", self.name, timeout_s)
        return self.stats()

    # ---- caller-side helpers ---------------------------------------------------------------------
    def _take(self, topic: str, every: int, time_usec: int = 0, max_rate_hz: float = 0.0) -> bool:
        """Decimation: True for the 1st, (n+1)th, ... call on ``topic``, and (``max_rate_hz`` > 0) only when at
        least ``1 / max_rate_hz`` has passed since the last message kept on ``topic``."""
        keep = True
        if every > 1:
            k = self._decimation_counter[topic]
            self._decimation_counter[topic] = k + 1
            keep = k % every == 0
        if keep and max_rate_hz > 0.0:
            last = self._last_kept_usec.get(topic)
            # 1 % slack: a 15 fps camera's frames (66,666 us apart) are all kept at 15 Hz
            keep = last is None or time_usec - last >= 0.99e6 / max_rate_hz or time_usec < last
            if keep:
                self._last_kept_usec[topic] = int(time_usec)
        if not keep:
            with self._lock:
                self._decimated[topic] += 1
        return keep

    def _submit(self, topic: str, schema: str, time_usec: int, encode: Callable[[], bytes], nbytes: int) -> bool:
        t = int(time_usec)
        if t < 0 or t != time_usec:
            raise ValidationError(f"{topic}: time_usec must be a non-negative integer, got {time_usec!r}")
        known = self._topic_schema.setdefault(topic, schema)
        if known != schema:
            raise ValidationError(f"{topic}: topic carries {known}, cannot log a {schema} on it")
        job = _Job(_Kind.MESSAGE, topic, schema, (t + self.log_time_offset_usec) * 1000, t * 1000, encode, nbytes)
        if self._closed or not self._queue.put(job):
            with self._lock:
                self._dropped[topic] += 1
            return False
        return True

    def _submit_json(self, topic: str, schema: str, time_usec: int, d: dict[str, Any]) -> bool:
        return self._submit(topic, schema, time_usec, lambda: _json_bytes(d), 256)

    def _scale(self, img: NDArray[np.uint8]) -> NDArray[np.uint8]:
        s = self.config.image_scale
        if s == 1.0:
            return img
        import cv2

        h, w = img.shape[:2]
        size = (max(1, round(w * s)), max(1, round(h * s)))
        return np.asarray(cv2.resize(img, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)

    def _image_message(self, time_usec: int, frame_id: str, data: bytes, fmt: str) -> bytes:
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        ts = _timestamp(time_usec + self.log_time_offset_usec)
        msg = CompressedImage(timestamp=ts, frame_id=frame_id, data=data, format=fmt)
        return bytes(msg.SerializeToString())

    def _transform_message(self, time_usec: int, T: Pose, parent: str, child: str) -> bytes:
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

        p = _fg_pose(T)
        ts = _timestamp(time_usec + self.log_time_offset_usec)
        msg = FrameTransform(timestamp=ts, parent_frame_id=parent, child_frame_id=child,
                             translation=p.position, rotation=p.orientation)
        return bytes(msg.SerializeToString())

    # ---- writer thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
        from mcap.writer import Writer as McapWriter

        cfg = self.config
        comp = {Compression.ZSTD: CompressionType.ZSTD, Compression.LZ4: CompressionType.LZ4,
                Compression.NONE: CompressionType.NONE}[cfg.compression]
        writer = McapWriter(self._stream, chunk_size=cfg.chunk_size_bytes, compression=comp)
        channels: dict[str, int] = {}
        schemas: dict[str, int] = {}
        sequence: Counter[int] = Counter()
        pending: Counter[str] = Counter()  # messages in the chunk in progress, per topic
        interval_ns = int(cfg.flush_interval_s * 1e9)
        chunk_t0_ns: int | None = None  # min/max log time and wall time of the chunk in progress
        chunk_t1_ns = 0
        chunk_wall0 = 0.0
        static_tf_done = cfg.display_frame is None

        def fail(exc: BaseException) -> None:
            with self._lock:
                self._dropped.update(pending)  # the chunk in progress is lost with the disk
                pending.clear()
                if self._error is None:
                    msg = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
                    self._error = f"{self.name}: write failed: {msg}"
                    log.error("%s; logging stops, messages are dropped", self._error)

        def flush() -> None:
            nonlocal chunk_t0_ns
            writer.flush()
            if cfg.fsync:
                # not a real file (test stream, pipe): flush() is all there is
                with contextlib.suppress(AttributeError, OSError, ValueError):
                    os.fsync(self._stream.fileno())
            chunk_t0_ns = None
            with self._lock:
                self._written.update(pending)
                pending.clear()
                self._chunks_flushed += 1
                self._bytes_written = _tell(self._stream, self._bytes_written)

        def channel_for(topic: str, schema: str) -> int:
            cid = channels.get(topic)
            if cid is None:
                if schema not in schemas:
                    enc, data, _ = _schema_record(schema)
                    schemas[schema] = writer.register_schema(schema, enc, data)
                meta = {}
                if schema == ls.SCHEMA_COMPRESSED_IMAGE and topic in (ls.TOPIC_CNN_HEATMAPS, ls.TOPIC_CNN_PRIOR):
                    meta["turbine_loc.palette"] = _palette_legend()
                cid = writer.register_channel(topic, _schema_record(schema)[2], schemas[schema], meta)
                channels[topic] = cid
            return cid

        def add(topic: str, schema: str, log_time_ns: int, publish_time_ns: int, data: bytes) -> None:
            nonlocal chunk_t0_ns, chunk_t1_ns, chunk_wall0
            cid = channel_for(topic, schema)
            writer.add_message(channel_id=cid, log_time=log_time_ns, data=data, publish_time=publish_time_ns,
                               sequence=sequence[cid])
            sequence[cid] += 1
            pending[topic] += 1
            if chunk_t0_ns is None:
                chunk_t0_ns, chunk_t1_ns, chunk_wall0 = log_time_ns, log_time_ns, time.monotonic()
            else:
                chunk_t0_ns, chunk_t1_ns = min(chunk_t0_ns, log_time_ns), max(chunk_t1_ns, log_time_ns)

        try:
            writer.start(profile="", library=f"turbine-loc/{__version__} {LIBRARY_IDENTIFIER}")
        except Exception as exc:  # noqa: BLE001 - any failure here is reported, never raised
            fail(exc)
        while True:
            timeout = None if chunk_t0_ns is None else max(0.0, chunk_wall0 + cfg.flush_interval_s - time.monotonic())
            job = self._queue.get(timeout)
            if job is None or job.kind is _Kind.STOP:
                if chunk_t0_ns is not None and self._error is None:
                    try:
                        flush()
                    except Exception as exc:  # noqa: BLE001
                        fail(exc)
                if job is None:
                    continue
                break
            if self._error is not None:
                if job.kind is _Kind.MESSAGE:
                    with self._lock:
                        self._dropped[job.topic] += 1
                continue
            added = False
            try:
                if job.kind is _Kind.METADATA:
                    writer.add_metadata(job.topic, job.metadata)
                    continue
                assert job.encode is not None
                try:
                    data = job.encode()
                except Exception as exc:  # noqa: BLE001 - a bad message is dropped, the session goes on
                    log.warning("%s: cannot encode a message on %s: %s", self.name, job.topic, exc)
                    with self._lock:
                        self._dropped[job.topic] += 1
                    continue
                if not static_tf_done:
                    static_tf_done = True
                    tf = self._transform_message(job.publish_time_ns // 1000, Pose(ls.R_ENU_NED, np.zeros(3)),
                                                 str(cfg.display_frame), ls.FRAME_NED)
                    add(ls.TOPIC_TF, ls.SCHEMA_FRAME_TRANSFORM, job.log_time_ns, job.publish_time_ns, tf)
                add(job.topic, job.schema, job.log_time_ns, job.publish_time_ns, data)
                added = True
                if (chunk_t1_ns - (chunk_t0_ns or chunk_t1_ns) >= interval_ns
                        or time.monotonic() - chunk_wall0 >= cfg.flush_interval_s):
                    flush()
            except Exception as exc:  # noqa: BLE001 - disk errors etc.: stop writing, keep counting
                fail(exc)  # counts the chunk in progress (with this message if it got there) as dropped
                if job.kind is _Kind.MESSAGE and not added:
                    with self._lock:
                        self._dropped[job.topic] += 1
        while (late := self._queue.get(0.0)) is not None:  # raced with close(): counted, not written
            if late.kind is _Kind.MESSAGE:
                with self._lock:
                    self._dropped[late.topic] += 1
        try:
            if self._error is None:
                writer.finish()
                self._stream.flush()
                if self.config.fsync:
                    with contextlib.suppress(AttributeError, OSError, ValueError):
                        os.fsync(self._stream.fileno())
                with self._lock:
                    self._written.update(pending)
                    pending.clear()
                    self._bytes_written = _tell(self._stream, self._bytes_written)
        except Exception as exc:  # noqa: BLE001
            fail(exc)
        finally:
            if self._owns_stream:
                try:
                    self._stream.close()
                except OSError as exc:
                    fail(exc)
            self._done.set()


def _tell(stream: IO[bytes], default: int) -> int:
    try:
        return int(stream.tell())
    except (OSError, ValueError, AttributeError):
        return default


class RecorderLogHandler(logging.Handler):
    """A :mod:`logging` handler that puts the app's log records on ``/log`` (foxglove.Log) of a session, so that
    warnings such as "5 consecutive rejections" are in the session beside the data they are about.

    ``clock_usec`` returns the session clock's now (the time the record is logged at). Records of the recorder's
    own module are left out (a failing disk must not feed itself). Never blocks: like every ``log_*`` call, a
    record is dropped (and counted on ``/log``) when the queue is full."""

    def __init__(self, recorder: SessionRecorder, clock_usec: Callable[[], int], level: int = logging.WARNING):
        super().__init__(level)
        self.recorder = recorder
        self.clock_usec = clock_usec

    def emit(self, record: logging.LogRecord) -> None:
        if record.name == __name__:
            return
        try:
            self.recorder.log_text(max(0, int(self.clock_usec())), record.levelno, record.name, record.getMessage(),
                                   record.pathname, record.lineno)
        except Exception:  # noqa: BLE001 - logging must never raise into the app
            self.handleError(record)
