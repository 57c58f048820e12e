"""Session-log vocabulary: topic names, schema names and the typed records the MCAP reader returns.

One session = one MCAP file (see :mod:`companion.io.mcap_log` for the writer and
:mod:`companion.io.mcap_read` for the reader). Visual channels use Foxglove's protobuf schemas so the
file opens in Foxglove with no set-up; records only this project reads (health, diagnostics, MAVLink
estimates, keyframes) are JSON with a JSON schema.

Conventions in the file:

* MCAP ``log_time`` = ``publish_time`` = the record's ``time_usec * 1000`` (integer nanoseconds on
  the autopilot's clock, the same clock as every other ``time_usec`` in the project).
* 3D data is in the ``ned`` frame (autopilot local NED, metres). The writer also publishes a static
  ``enu -> ned`` FrameTransform on ``/tf`` so Foxglove's 3D panel (z up) shows the turbine upright
  with display frame ``enu``.
* Image annotations are written in Foxglove's pixel convention (origin at the top-left *corner*) of
  the logged (possibly down-scaled) image; the reader converts back to our ``uv_px`` (pixel centres
  at integers, full-resolution camera pixels).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Final

import numpy as np
from numpy.typing import NDArray

from companion.core.frames import FloatArray, Pose, rotation_from_euler_rpy

#: Version of the layout below; written into the ``turbine_loc`` metadata record of every file.
FORMAT_VERSION: Final = "1"
#: Name of the MCAP metadata record that marks a file as one of ours.
SESSION_METADATA_NAME: Final = "turbine_loc"
#: Value of ``format`` in that metadata record.
SESSION_FORMAT: Final = "turbine-loc session"

# ---- topics -------------------------------------------------------------------------------------
TOPIC_CAMERA_IMAGE: Final = "/camera/image"  # foxglove.CompressedImage (JPEG) camera frames
TOPIC_CNN_HEATMAPS: Final = "/cnn/heatmaps"  # foxglove.CompressedImage, colourised CNN output (7, H, W)
TOPIC_CNN_PRIOR: Final = "/cnn/prior"  # foxglove.CompressedImage, colourised prior heatmaps
TOPIC_SEARCH_ANNOTATIONS: Final = "/search/annotations"  # foxglove.ImageAnnotations on /camera/image
TOPIC_POSE_TELEMETRY: Final = "/pose/telemetry"  # foxglove.PoseInFrame, autopilot GPS/IMU T_world_body
TOPIC_POSE_OPTIMISED: Final = "/pose/optimised"  # foxglove.PoseInFrame, graph estimate at keyframes
TOPIC_POSE_PUBLISHED: Final = "/pose/published"  # foxglove.PoseInFrame, what went to the autopilot
TOPIC_POSE_GROUNDTRUTH: Final = "/pose/groundtruth"  # foxglove.PoseInFrame, SITL truth
TOPIC_TF: Final = "/tf"  # foxglove.FrameTransform
TOPIC_SCENE_TURBINE: Final = "/scene/turbine"  # foxglove.SceneUpdate, turbine skeleton
TOPIC_SCENE_PATH: Final = "/scene/path"  # foxglove.SceneUpdate, keyframe path
TOPIC_HEALTH: Final = "/health"  # JSON turbine_loc.Health
TOPIC_DIAGNOSTICS: Final = "/diagnostics"  # JSON turbine_loc.Diagnostics
TOPIC_ESTIMATE_SENT: Final = "/mavlink/estimate_sent"  # JSON turbine_loc.EstimateSent
TOPIC_KEYFRAME: Final = "/keyframe"  # JSON turbine_loc.Keyframe

ALL_TOPICS: Final = (
    TOPIC_CAMERA_IMAGE,
    TOPIC_CNN_HEATMAPS,
    TOPIC_CNN_PRIOR,
    TOPIC_SEARCH_ANNOTATIONS,
    TOPIC_POSE_TELEMETRY,
    TOPIC_POSE_OPTIMISED,
    TOPIC_POSE_PUBLISHED,
    TOPIC_POSE_GROUNDTRUTH,
    TOPIC_TF,
    TOPIC_SCENE_TURBINE,
    TOPIC_SCENE_PATH,
    TOPIC_HEALTH,
    TOPIC_DIAGNOSTICS,
    TOPIC_ESTIMATE_SENT,
    TOPIC_KEYFRAME,
)

# ---- frames -------------------------------------------------------------------------------------
FRAME_NED: Final = "ned"
FRAME_ENU: Final = "enu"  # display frame for Foxglove (z up); parent of ``ned`` on /tf
FRAME_BODY: Final = "body"
FRAME_CAMERA: Final = "camera"

#: R_enu_ned: maps NED vectors to ENU (x_e = y_n, y_e = x_n, z_e = -z_n); a proper rotation.
R_ENU_NED: Final = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

# ---- schema names -------------------------------------------------------------------------------
SCHEMA_COMPRESSED_IMAGE: Final = "foxglove.CompressedImage"
SCHEMA_IMAGE_ANNOTATIONS: Final = "foxglove.ImageAnnotations"
SCHEMA_POSE_IN_FRAME: Final = "foxglove.PoseInFrame"
SCHEMA_FRAME_TRANSFORM: Final = "foxglove.FrameTransform"
SCHEMA_SCENE_UPDATE: Final = "foxglove.SceneUpdate"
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

#: JSON schemas (draft 2020-12) of the JSON channels, keyed by schema name.
JSON_SCHEMAS: Final[Mapping[str, Mapping[str, object]]] = {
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
)


def pose_to_json(T: Pose) -> dict[str, list[float]]:
    """``{"t": [x, y, z], "q_wxyz": [w, x, y, z]}`` of a pose."""
    return {"t": [float(v) for v in T.t], "q_wxyz": [float(v) for v in T.q_wxyz]}


def pose_from_json(d: Mapping[str, object]) -> Pose:
    return Pose.from_quat_wxyz(np.asarray(d["q_wxyz"], dtype=float), np.asarray(d["t"], dtype=float))
