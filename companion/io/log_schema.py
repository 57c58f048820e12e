"""Session-log vocabulary: topic names, schema names and the typed records the MCAP reader returns.

One session = one MCAP file (see :mod:`companion.io.mcap_log` for the writer and
:mod:`companion.io.mcap_read` for the reader). Visual channels use Foxglove's protobuf schemas so the
file opens in Foxglove with no set-up; records only this project reads (health, diagnostics, MAVLink
estimates, keyframes) are JSON with a JSON schema.

Conventions in the file:

* Two clocks (format version 2). Every record has a ``time_usec`` on the **session clock**: the clock the
  companion stamps camera frames and publish ticks with (host-monotonic in ``companion run``, flight time in
  ``sitl fly --offline``). MCAP ``publish_time`` = ``time_usec * 1000`` keeps it (and JSON records carry it as
  ``time_usec``). MCAP ``log_time`` and the ``timestamp`` fields of Foxglove's messages are **wall-clock**
  (Unix epoch, ns): ``time_usec + log_time_offset_usec``, one offset for the whole session, taken when the
  recorder opened (``time.time() - session clock`` then) and written into the ``turbine_loc`` metadata record.
  One offset, not a wall-clock read per message, so a clock step (NTP) never reorders a channel: log times are
  monotonic per channel whenever the session clock is. Version-1 files had ``log_time`` = ``publish_time``.
* 3D data is in the ``ned`` frame (autopilot local NED, metres). ``/tf`` carries ``enu -> ned`` (static, so
  Foxglove's 3D panel (z up) shows the turbine upright with display frame ``enu``), ``ned -> base_link`` (the
  body FRD pose at each camera frame) and ``base_link -> camera`` (the camera mount, OpenCV axes), re-sent with
  every frame so that a seek finds them; ``/camera/calibration`` holds the camera's intrinsics.
* Image annotations are written in Foxglove's pixel convention (origin at the top-left *corner*) of the image
  they are drawn on: ``/search/annotations`` on ``/camera/image`` (the logged, possibly down-scaled camera
  image), ``/cnn/annotations`` on the heatmaps (their own resolution). The reader converts back to our ``uv_px``
  (pixel centres at integers) of the full-resolution camera image and of the heatmaps respectively.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

from companion.core.frames import FloatArray, Pose, rotation_from_euler_rpy

#: Version of the layout below; written into the ``turbine_loc`` metadata record of every file.
FORMAT_VERSION: Final = "2"
#: Versions the reader reads (1: log_time = publish_time = the session clock).
READABLE_FORMAT_VERSIONS: Final = ("1", "2")
#: The shipped Foxglove layout (Foxglove: Layouts -> Import from file): every topic it names is in the sessions of
#: ``companion run`` and ``sitl fly`` (the error plots need a SITL session).
FOXGLOVE_LAYOUT: Final = Path(__file__).resolve().parents[1] / "data" / "foxglove" / "turbine-loc.layout.json"
#: Name of the MCAP metadata record that marks a file as one of ours.
SESSION_METADATA_NAME: Final = "turbine_loc"
#: Value of ``format`` in that metadata record.
SESSION_FORMAT: Final = "turbine-loc session"

# ---- topics -------------------------------------------------------------------------------------
TOPIC_CAMERA_IMAGE: Final = "/camera/image"  # foxglove.CompressedImage (JPEG) camera frames
TOPIC_CAMERA_CALIBRATION: Final = "/camera/calibration"  # foxglove.CameraCalibration of /camera/image
TOPIC_CNN_HEATMAPS: Final = "/cnn/heatmaps"  # foxglove.CompressedImage, colourised CNN output (7, H, W)
TOPIC_CNN_PRIOR: Final = "/cnn/prior"  # foxglove.CompressedImage, colourised prior heatmaps
TOPIC_CNN_CALIBRATION: Final = "/cnn/calibration"  # foxglove.CameraCalibration of the heatmaps' resolution
TOPIC_SEARCH_ANNOTATIONS: Final = "/search/annotations"  # foxglove.ImageAnnotations on /camera/image
TOPIC_HEATMAP_ANNOTATIONS: Final = "/cnn/annotations"  # foxglove.ImageAnnotations on /cnn/heatmaps, /cnn/prior
#: foxglove.PoseInFrame: the GPS/IMU pose the app uses (position smoothed), at each publish tick
TOPIC_POSE_TELEMETRY: Final = "/pose/telemetry"
#: foxglove.PoseInFrame: the same, interpolated to each camera frame's time (what the pipeline took)
TOPIC_POSE_TELEMETRY_FRAME: Final = "/pose/telemetry/frame"
#: foxglove.PoseInFrame: the autopilot's pose as it sent it (unsmoothed), at each publish tick; SITL offline only
TOPIC_POSE_TELEMETRY_RAW: Final = "/pose/telemetry/raw"
TOPIC_POSE_OPTIMISED: Final = "/pose/optimised"  # foxglove.PoseInFrame, graph estimate at keyframes
TOPIC_POSE_PUBLISHED: Final = "/pose/published"  # foxglove.PoseInFrame, what went to the autopilot
TOPIC_POSE_GROUNDTRUTH: Final = "/pose/groundtruth"  # foxglove.PoseInFrame, SITL truth
#: foxglove.PoseInFrame, live SITL (truth.mcap): each estimate as the autopilot received it, at its arrival time
TOPIC_POSE_RECEIVED: Final = "/pose/received"
TOPIC_TF: Final = "/tf"  # foxglove.FrameTransform
TOPIC_SCENE_TURBINE: Final = "/scene/turbine"  # foxglove.SceneUpdate, turbine skeleton
TOPIC_SCENE_PATH: Final = "/scene/path"  # foxglove.SceneUpdate, keyframe path
#: foxglove.SceneUpdate, SITL: ground truth, raw telemetry and published paths (entities path_<name>), every second
TOPIC_SCENE_PATHS: Final = "/scene/paths"
TOPIC_HEALTH: Final = "/health"  # JSON turbine_loc.Health
TOPIC_DIAGNOSTICS: Final = "/diagnostics"  # JSON turbine_loc.Diagnostics
TOPIC_ESTIMATE_SENT: Final = "/mavlink/estimate_sent"  # JSON turbine_loc.EstimateSent
TOPIC_KEYFRAME: Final = "/keyframe"  # JSON turbine_loc.Keyframe
TOPIC_LOG: Final = "/log"  # foxglove.Log: the app's log records (warnings and above by default)
TOPIC_ERROR_ESTIMATE: Final = "/error/estimate"  # JSON turbine_loc.PoseError, SITL only: each published estimate
TOPIC_ERROR_TELEMETRY: Final = "/error/telemetry"  # JSON turbine_loc.PoseError, SITL only: raw telemetry per tick

ALL_TOPICS: Final = (
    TOPIC_CAMERA_IMAGE,
    TOPIC_CAMERA_CALIBRATION,
    TOPIC_CNN_HEATMAPS,
    TOPIC_CNN_PRIOR,
    TOPIC_CNN_CALIBRATION,
    TOPIC_SEARCH_ANNOTATIONS,
    TOPIC_HEATMAP_ANNOTATIONS,
    TOPIC_POSE_TELEMETRY,
    TOPIC_POSE_TELEMETRY_FRAME,
    TOPIC_POSE_TELEMETRY_RAW,
    TOPIC_POSE_OPTIMISED,
    TOPIC_POSE_PUBLISHED,
    TOPIC_POSE_GROUNDTRUTH,
    TOPIC_POSE_RECEIVED,
    TOPIC_TF,
    TOPIC_SCENE_TURBINE,
    TOPIC_SCENE_PATH,
    TOPIC_SCENE_PATHS,
    TOPIC_HEALTH,
    TOPIC_DIAGNOSTICS,
    TOPIC_ESTIMATE_SENT,
    TOPIC_KEYFRAME,
    TOPIC_LOG,
    TOPIC_ERROR_ESTIMATE,
    TOPIC_ERROR_TELEMETRY,
)

# ---- frames -------------------------------------------------------------------------------------
FRAME_NED: Final = "ned"
FRAME_ENU: Final = "enu"  # display frame for Foxglove (z up); parent of ``ned`` on /tf
FRAME_BODY: Final = "base_link"  # body FRD (ROS REP 105 name, what Foxglove users expect)
FRAME_CAMERA: Final = "camera"

#: R_enu_ned: maps NED vectors to ENU (x_e = y_n, y_e = x_n, z_e = -z_n); a proper rotation.
R_ENU_NED: Final = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

# ---- schema names -------------------------------------------------------------------------------
SCHEMA_COMPRESSED_IMAGE: Final = "foxglove.CompressedImage"
SCHEMA_IMAGE_ANNOTATIONS: Final = "foxglove.ImageAnnotations"
SCHEMA_POSE_IN_FRAME: Final = "foxglove.PoseInFrame"
SCHEMA_FRAME_TRANSFORM: Final = "foxglove.FrameTransform"
SCHEMA_SCENE_UPDATE: Final = "foxglove.SceneUpdate"
SCHEMA_CAMERA_CALIBRATION: Final = "foxglove.CameraCalibration"
SCHEMA_LOG: Final = "foxglove.Log"
SCHEMA_POSE_ERROR: Final = "turbine_loc.PoseError"
SCHEMA_HEALTH: Final = "turbine_loc.Health"
SCHEMA_DIAGNOSTICS: Final = "turbine_loc.Diagnostics"
SCHEMA_ESTIMATE_SENT: Final = "turbine_loc.EstimateSent"
SCHEMA_KEYFRAME: Final = "turbine_loc.Keyframe"

#: Keys used inside Foxglove messages' ``metadata`` so the reader can tell parts apart.
ROLE_KEY: Final = "turbine_loc.role"
UV_SCALE_KEY: Final = "turbine_loc.uv_scale"
ROLE_PREDICTED: Final = "predicted"
ROLE_MEASURED: Final = "measured"
ROLE_RESIDUAL: Final = "residual"
ROLE_POLYLINE: Final = "polyline"
ENTITY_TURBINE: Final = "turbine"
ENTITY_PATH: Final = "path"

_NUM = {"type": ["number", "null"]}
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}

#: Metadata keys of the ``turbine_loc`` record for the time base (see the module docstring).
META_LOG_TIME_OFFSET_USEC: Final = "log_time_offset_usec"
META_SESSION_CLOCK: Final = "session_clock"
#: Session-clock time (us) the TUM exports count from (``sitl fly``: the flight's start); absent: 0.
META_TIME_ORIGIN_USEC: Final = "time_origin_usec"

#: JSON schemas (draft 2020-12) of the JSON channels, keyed by schema name.
JSON_SCHEMAS: Final[Mapping[str, Mapping[str, object]]] = {
    SCHEMA_POSE_ERROR: {
        "title": SCHEMA_POSE_ERROR,
        "description": "Error of a pose against the simulator's ground truth at the same time (SITL only): "
        "position error norm (m) and its NED components, rotation angle of R_gt^T R (deg), position NEES "
        "e^T P^-1 e with the covariance sent (3 on average if honest; null without one) and the sent "
        "position sigma sqrt(trace P / 3) (m).",
        "type": "object",
        "properties": {
            "time_usec": {"type": "integer"},
            "translation_m": _NUM,
            "error_ned_m": _VEC3,
            "rotation_deg": _NUM,
            "position_nees": _NUM,
            "position_sigma_m": _NUM,
        },
        "required": ["time_usec", "translation_m", "error_ned_m", "rotation_deg"],
    },
    SCHEMA_HEALTH: {
        "title": SCHEMA_HEALTH,
        "type": "object",
        "properties": {
            "time_usec": {"type": "integer"},
            "state": {"type": "string"},
            "quality_percent": _NUM,
            "reason": {"type": "string"},
        },
        "required": ["time_usec", "state", "quality_percent", "reason"],
    },
    SCHEMA_DIAGNOSTICS: {
        "title": SCHEMA_DIAGNOSTICS,
        "type": "object",
        "properties": {
            "time_usec": {"type": "integer"},
            "name": {"type": "string"},
            "values": {"type": "object", "additionalProperties": {"type": ["number", "string", "boolean", "null"]}},
        },
        "required": ["time_usec", "name", "values"],
    },
    SCHEMA_ESTIMATE_SENT: {
        "title": SCHEMA_ESTIMATE_SENT,
        "description": "One MAVLink VISION_POSITION_ESTIMATE as sent (local NED, body FRD).",
        "type": "object",
        "properties": {
            "time_usec": {"type": "integer"},
            "pos_ned_m": _VEC3,
            "rpy_rad": _VEC3,
            "covariance": {"type": "array", "items": _NUM, "minItems": 21, "maxItems": 21},
            "reset_counter": {"type": "integer"},
        },
        "required": ["time_usec", "pos_ned_m", "rpy_rad", "covariance", "reset_counter"],
    },
    SCHEMA_KEYFRAME: {
        "title": SCHEMA_KEYFRAME,
        "type": "object",
        "properties": {
            "time_usec": {"type": "integer"},
            "index": {"type": "integer"},
            "telemetry": {"type": "object"},
            "optimised": {"type": ["object", "null"]},
            "counts": {"type": "object", "additionalProperties": {"type": "integer"}},
            "latency_ms": _NUM,
            "timings_ms": {"type": "object", "additionalProperties": _NUM},
        },
        "required": ["time_usec", "index", "telemetry", "counts", "latency_ms"],
    },
}


# ---- typed records (what the reader returns, per channel) ---------------------------------------
@dataclass(frozen=True)
class ImageRecord:
    """A camera frame or a colourised heatmap image (foxglove.CompressedImage).

    ``data`` is the encoded image (``format`` ``"jpeg"`` or ``"png"``).
    """

    topic: str
    time_usec: int
    frame_id: str
    format: str
    data: bytes

    def decode_rgb(self) -> NDArray[np.uint8]:
        """The image as RGB uint8 (H, W, 3); raises LogError if the bytes are not a valid image."""
        import cv2

        from companion.errors import LogError

        img = cv2.imdecode(np.frombuffer(self.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise LogError(f"{self.topic} at {self.time_usec} us: image data is not a decodable {self.format}")
        return np.ascontiguousarray(img[:, :, ::-1])


@dataclass(frozen=True)
class AnnotationRecord:
    """Correspondences drawn over the camera image (foxglove.ImageAnnotations).

    ``predicted_uv_px`` (N, 2) and ``measured_uv_px`` (N, 2) are paired row by row (the projected model
    point and the image measurement it was matched to); ``polylines_uv_px`` holds free polylines,
    each (K, 2) (e.g. the projected prior skeleton). All in full-resolution camera ``uv_px``.
    """

    topic: str
    time_usec: int
    predicted_uv_px: FloatArray
    measured_uv_px: FloatArray
    polylines_uv_px: tuple[FloatArray, ...] = ()


@dataclass(frozen=True)
class PoseRecord:
    """A pose ``T_frame_body`` in ``frame_id`` (foxglove.PoseInFrame)."""

    topic: str
    time_usec: int
    frame_id: str
    pose: Pose


@dataclass(frozen=True)
class TransformRecord:
    """A transform ``T_parent_child`` (foxglove.FrameTransform)."""

    topic: str
    time_usec: int
    parent_frame_id: str
    child_frame_id: str
    T_parent_child: Pose


@dataclass(frozen=True)
class SceneRecord:
    """A 3D scene update (foxglove.SceneUpdate): turbine skeleton and/or keyframe path in ``frame_id``.

    ``skeleton_points_m`` (K, 3) with ``skeleton_lines`` index pairs into it; ``path_m`` (M, 3).
    Either part is None when that message did not carry it.
    """

    topic: str
    time_usec: int
    frame_id: str
    skeleton_points_m: FloatArray | None = None
    skeleton_lines: tuple[tuple[int, int], ...] = ()
    path_m: FloatArray | None = None
    #: named paths (entity ``path_<name>``), e.g. ``{"groundtruth": (M, 3)}``
    named_paths_m: Mapping[str, FloatArray] = field(default_factory=dict)


@dataclass(frozen=True)
class HealthRecord:
    """Localisation health: state name, quality 0..100 and a human-readable reason."""

    time_usec: int
    state: str
    quality_percent: float
    reason: str
    topic: str = TOPIC_HEALTH


@dataclass(frozen=True)
class DiagnosticsRecord:
    """Named key/value diagnostics (timings, queue depths, counters)."""

    time_usec: int
    name: str
    values: Mapping[str, float | int | str | bool | None]
    topic: str = TOPIC_DIAGNOSTICS


@dataclass(frozen=True)
class EstimateSentRecord:
    """One VISION_POSITION_ESTIMATE as sent: position (3,) NED m, roll/pitch/yaw (3,) rad, the 21-element
    upper-triangular covariance (row-major, MAVLink order; NaN where the sender put NaN), reset counter."""

    time_usec: int
    pos_ned_m: FloatArray
    rpy_rad: FloatArray
    covariance: FloatArray
    reset_counter: int
    topic: str = TOPIC_ESTIMATE_SENT

    @property
    def T_world_body(self) -> Pose:
        r, p, y = (float(v) for v in self.rpy_rad)
        return Pose(rotation_from_euler_rpy(r, p, y), self.pos_ned_m)


@dataclass(frozen=True)
class KeyframeRecord:
    """One keyframe: telemetry pose, optimised pose (None if the graph had none yet), counts and timing.

    ``counts`` e.g. ``{"points": 3, "lines": 14, "inliers": 15}``; ``latency_ms`` frame-to-estimate
    latency; ``timings_ms`` per stage (``{"cnn": 41.0, "search": 3.2, "graph": 7.5}``).
    """

    time_usec: int
    index: int
    T_world_body_telemetry: Pose
    T_world_body_optimised: Pose | None
    counts: Mapping[str, int] = field(default_factory=dict)
    latency_ms: float = float("nan")
    timings_ms: Mapping[str, float] = field(default_factory=dict)
    topic: str = TOPIC_KEYFRAME


@dataclass(frozen=True)
class PoseErrorRecord:
    """Error of a pose against ground truth (SITL): norm and NED components (m), rotation (deg), position NEES
    and sigma with the covariance sent (NaN without one)."""

    time_usec: int
    translation_m: float
    error_ned_m: FloatArray
    rotation_deg: float
    position_nees: float
    position_sigma_m: float
    topic: str = TOPIC_ERROR_ESTIMATE


@dataclass(frozen=True)
class LogLineRecord:
    """One line of the app's log (foxglove.Log): level name (``WARNING`` ...), logger name, message."""

    time_usec: int
    level: str
    name: str
    message: str
    topic: str = TOPIC_LOG


@dataclass(frozen=True)
class CalibrationRecord:
    """The logged images' camera intrinsics (foxglove.CameraCalibration): size, K (3, 3), distortion."""

    time_usec: int
    frame_id: str
    width_px: int
    height_px: int
    K: FloatArray
    dist: tuple[float, ...]
    distortion_model: str
    topic: str = TOPIC_CAMERA_CALIBRATION


LogRecord = (
    ImageRecord
    | AnnotationRecord
    | PoseRecord
    | TransformRecord
    | SceneRecord
    | HealthRecord
    | DiagnosticsRecord
    | EstimateSentRecord
    | KeyframeRecord
    | PoseErrorRecord
    | LogLineRecord
    | CalibrationRecord
)


def pose_to_json(T: Pose) -> dict[str, list[float]]:
    """``{"t": [x, y, z], "q_wxyz": [w, x, y, z]}`` of a pose."""
    return {"t": [float(v) for v in T.t], "q_wxyz": [float(v) for v in T.q_wxyz]}


def pose_from_json(d: Mapping[str, object]) -> Pose:
    return Pose.from_quat_wxyz(np.asarray(d["q_wxyz"], dtype=float), np.asarray(d["t"], dtype=float))
