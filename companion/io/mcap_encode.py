"""Encoding for the session recorder (:mod:`companion.io.mcap_log`): Foxglove protobuf builders, JSON
cleaning, image encoding and heatmap colourisation. Everything here runs in the recorder's writer thread
(or in tests); nothing here does I/O.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from enum import Enum, StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.frames import Pose
from companion.errors import ValidationError
from companion.io import log_schema as ls

#: One colour (RGB 0..255) per heatmap channel, in CHANNEL_NAMES order: 3 lines then 4 points.
HEATMAP_PALETTE: tuple[tuple[int, int, int], ...] = (
    (255, 40, 40),  # line_tower: red
    (255, 150, 0),  # line_tower_hub: orange
    (255, 240, 0),  # line_blade: yellow
    (0, 230, 255),  # point_base: cyan
    (40, 255, 40),  # point_top: green
    (60, 90, 255),  # point_hub: blue
    (255, 0, 255),  # point_tip: magenta
)

_RGBA_PREDICTED = (0.2, 0.6, 1.0, 1.0)
_RGBA_MEASURED = (0.1, 1.0, 0.2, 1.0)
_RGBA_RESIDUAL = (1.0, 0.9, 0.1, 1.0)
_RGBA_POLYLINE = (1.0, 0.2, 1.0, 0.8)
_RGBA_TURBINE = (0.92, 0.93, 0.94, 1.0)
_RGBA_PATH = (0.1, 0.8, 1.0, 1.0)


class ImageFormat(StrEnum):
    JPEG = "jpeg"
    PNG = "png"  # lossless: for bit-exact replay of synthetic frames (about 5-10x the size of JPEG)


class Compression(StrEnum):
    ZSTD = "zstd"
    LZ4 = "lz4"
    NONE = "none"




# ---- schema registry ------------------------------------------------------------------------------
def _protobuf_classes() -> dict[str, Any]:
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    return {
        ls.SCHEMA_COMPRESSED_IMAGE: CompressedImage,
        ls.SCHEMA_IMAGE_ANNOTATIONS: ImageAnnotations,
        ls.SCHEMA_POSE_IN_FRAME: PoseInFrame,
        ls.SCHEMA_FRAME_TRANSFORM: FrameTransform,
        ls.SCHEMA_SCENE_UPDATE: SceneUpdate,
        ls.SCHEMA_CAMERA_CALIBRATION: CameraCalibration,
        ls.SCHEMA_LOG: Log,
    }


def _schema_record(name: str) -> tuple[str, bytes, str]:
    """(schema encoding, schema data, message encoding) of one of our schema names."""
    if name in ls.JSON_SCHEMAS:
        return "jsonschema", json.dumps(ls.JSON_SCHEMAS[name]).encode(), "json"
    from mcap_protobuf.schema import build_file_descriptor_set

    cls = _protobuf_classes()[name]
    return "protobuf", build_file_descriptor_set(cls).SerializeToString(), "protobuf"


# ---- protobuf builders (run in the writer thread) -----------------------------------------------
def _timestamp(time_usec: int) -> Any:
    from google.protobuf.timestamp_pb2 import Timestamp

    return Timestamp(seconds=time_usec // 1_000_000, nanos=(time_usec % 1_000_000) * 1000)


def _fg_pose(T: Pose) -> Any:
    from foxglove_schemas_protobuf.Pose_pb2 import Pose as FgPose
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

    w, x, y, z = (float(v) for v in T.q_wxyz)
    tx, ty, tz = (float(v) for v in T.t)
    return FgPose(position=Vector3(x=tx, y=ty, z=tz), orientation=Quaternion(x=x, y=y, z=z, w=w))


def _fg_color(rgba: tuple[float, float, float, float]) -> Any:
    from foxglove_schemas_protobuf.Color_pb2 import Color

    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _kv(pairs: Mapping[str, str]) -> list[Any]:
    from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair

    return [KeyValuePair(key=k, value=v) for k, v in pairs.items()]


def _encode_rgb(rgb: NDArray[np.uint8], fmt: ImageFormat, jpeg_quality: int) -> bytes:
    import cv2

    bgr = rgb[:, :, ::-1] if rgb.ndim == 3 else rgb
    if fmt is ImageFormat.JPEG:
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(bgr), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    else:
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(bgr), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {fmt.value} image of shape {rgb.shape}")
    return bytes(buf)


def _sniff_format(data: bytes) -> str:
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    return ""


def colourise_heatmaps(stack: NDArray[np.floating[Any]]) -> NDArray[np.uint8]:
    """One RGB image (H, W, 3) uint8 from a heatmap stack (7, H, W) in 0..1: each channel painted in its
    :data:`HEATMAP_PALETTE` colour, overlapping channels combined by maximum (no saturation)."""
    if stack.ndim != 3 or stack.shape[0] != len(HEATMAP_PALETTE):
        raise ValidationError(f"heatmap stack must be ({len(HEATMAP_PALETTE)}, H, W), got {stack.shape}")
    s = np.clip(np.nan_to_num(stack.astype(np.float32, copy=False)), 0.0, 1.0)
    palette = np.asarray(HEATMAP_PALETTE, dtype=np.float32)  # (7, 3)
    out = np.empty((3, *s.shape[1:]), np.float32)  # colour-plane order: contiguous in-place maxima
    tmp = np.empty(s.shape[1:], np.float32)
    for k in range(3):
        np.multiply(s[0], palette[0, k], out=out[k])
        for c in range(1, s.shape[0]):
            np.multiply(s[c], palette[c, k], out=tmp)
            np.maximum(out[k], tmp, out=out[k])
    return np.ascontiguousarray(np.rint(out).astype(np.uint8).transpose(1, 2, 0))


def _json_clean(v: Any) -> Any:
    """JSON-safe copy: numpy scalars/arrays to Python, NaN/inf to None (JSON has no NaN)."""
    if isinstance(v, Mapping):
        return {str(k): _json_clean(x) for k, x in v.items()}
    if isinstance(v, np.ndarray):
        return [_json_clean(x) for x in v.tolist()]
    if isinstance(v, list | tuple):
        return [_json_clean(x) for x in v]
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, Enum):
        return str(v.name)
    return v if v is None or isinstance(v, str) else str(v)


def _json_bytes(d: Mapping[str, Any]) -> bytes:
    return json.dumps(_json_clean(d), allow_nan=False, separators=(",", ":")).encode()


def _points_array(a: ArrayLike, cols: int, name: str) -> NDArray[np.float64]:
    arr = np.array(a, dtype=np.float64)  # always a copy
    if arr.size == 0:
        return arr.reshape(0, cols)
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise ValidationError(f"{name} must have shape (N, {cols}), got {arr.shape}")
    return arr


def _palette_legend() -> str:
    from companion.core.heatmaps import CHANNEL_NAMES

    return ",".join(f"{n}:#{r:02x}{g:02x}{b:02x}" for n, (r, g, b) in zip(CHANNEL_NAMES, HEATMAP_PALETTE, strict=True))


# ---- message builders (pure: arrays in, serialised protobuf out; ``wall_usec`` is the message's timestamp) ------
#: Colours of the named paths of ``/scene/paths`` (RGBA 0..1).
PATH_COLOURS: Mapping[str, tuple[float, float, float, float]] = {
    "groundtruth": (1.0, 1.0, 1.0, 0.9),
    "telemetry": (1.0, 0.6, 0.0, 0.9),
    "published": (0.24, 0.86, 0.52, 1.0),
}


def annotations_message(
    wall_usec: int,
    pred: NDArray[np.float64],
    meas: NDArray[np.float64],
    polys: Sequence[NDArray[np.float64]],
    scale: float,
    caption: str,
) -> bytes:
    """foxglove.ImageAnnotations: predicted / measured points (``uv_px``, paired by row) joined by residual
    lines, polylines and a caption, in the pixels of an image ``scale`` times the ``uv_px`` image."""
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from foxglove_schemas_protobuf.Point2_pb2 import Point2
    from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
    from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation

    ts = _timestamp(wall_usec)

    def pts(a: NDArray[np.float64]) -> list[Any]:
        fg = (a + 0.5) * scale  # uv_px (centres at integers) -> Foxglove (corner origin)
        return [Point2(x=float(x), y=float(y)) for x, y in fg]

    def ann(kind: Any, p: NDArray[np.float64], rgba: Any, role: str, thick: float) -> Any:
        meta = {ls.ROLE_KEY: role, ls.UV_SCALE_KEY: repr(scale)}
        return PointsAnnotation(timestamp=ts, type=kind, points=pts(p), outline_color=_fg_color(rgba),
                                fill_color=_fg_color(rgba), thickness=thick, metadata=_kv(meta))

    P = PointsAnnotation.Type
    items = [
        ann(P.POINTS, pred, _RGBA_PREDICTED, ls.ROLE_PREDICTED, 5.0),
        ann(P.POINTS, meas, _RGBA_MEASURED, ls.ROLE_MEASURED, 5.0),
        ann(P.LINE_LIST, np.stack([pred, meas], axis=1).reshape(-1, 2), _RGBA_RESIDUAL, ls.ROLE_RESIDUAL, 1.5),
    ]
    items += [ann(P.LINE_STRIP, p, _RGBA_POLYLINE, ls.ROLE_POLYLINE, 1.5) for p in polys]
    texts = [TextAnnotation(timestamp=ts, position=Point2(x=4.0, y=14.0), text=caption, font_size=12.0,
                            text_color=_fg_color((1, 1, 1, 1)), background_color=_fg_color((0, 0, 0, 0.5)))]
    return bytes(ImageAnnotations(points=items, texts=texts).SerializeToString())


def scene_message(
    wall_usec: int,
    frame_id: str,
    skel: NDArray[np.float64] | None,
    lines: Sequence[tuple[int, int]],
    path: NDArray[np.float64] | None,
    line_thickness_m: float,
    named_paths: Mapping[str, NDArray[np.float64]],
) -> bytes:
    """foxglove.SceneUpdate: the turbine skeleton (thick lines, spheres at the landmarks), the keyframe path
    and named paths (entity ``path_<name>``), each a line strip."""
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

    ts = _timestamp(wall_usec)
    ident = _fg_pose(Pose())
    entities = []
    if skel is not None:
        p3 = [Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in skel]
        line = LinePrimitive(type=LinePrimitive.Type.LINE_LIST, pose=ident, thickness=line_thickness_m,
                             scale_invariant=False, points=p3, color=_fg_color(_RGBA_TURBINE),
                             indices=[k for ij in lines for k in ij])
        d = 2.0 * line_thickness_m
        spheres = [SpherePrimitive(pose=_fg_pose(Pose(np.eye(3), p)), size=Vector3(x=d, y=d, z=d),
                                   color=_fg_color((1.0, 0.5, 0.0, 1.0))) for p in skel]
        entities.append(SceneEntity(timestamp=ts, frame_id=frame_id, id=ls.ENTITY_TURBINE, lines=[line],
                                    spheres=spheres, metadata=_kv({ls.ROLE_KEY: ls.ENTITY_TURBINE})))
    strips = ([(ls.ENTITY_PATH, path, _RGBA_PATH)] if path is not None else []) + [
        (f"{ls.ENTITY_PATH}_{k}", v, PATH_COLOURS.get(k, _RGBA_PATH)) for k, v in named_paths.items()]
    for eid, pts, rgba in strips:
        p3 = [Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in pts]
        line = LinePrimitive(type=LinePrimitive.Type.LINE_STRIP, pose=ident, thickness=3.0,
                             scale_invariant=True, points=p3, color=_fg_color(rgba))
        entities.append(SceneEntity(timestamp=ts, frame_id=frame_id, id=eid, lines=[line],
                                    metadata=_kv({ls.ROLE_KEY: eid})))
    return bytes(SceneUpdate(entities=entities).SerializeToString())


def calibration_message(
    wall_usec: int, frame_id: str, width: int, height: int, K: NDArray[np.float64], model: str, D: Sequence[float]
) -> bytes:
    """foxglove.CameraCalibration of a pinhole camera ``K`` (3, 3) with distortion ``D`` (``model``)."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    P = np.zeros((3, 4))
    P[:, :3] = K
    msg = CameraCalibration(timestamp=_timestamp(wall_usec), frame_id=frame_id, width=int(width), height=int(height),
                            distortion_model=model, D=[float(v) for v in D], K=[float(v) for v in K.reshape(-1)],
                            R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=[float(v) for v in P.reshape(-1)])
    return bytes(msg.SerializeToString())


def log_message(wall_usec: int, level: int, name: str, message: str, file: str, line: int) -> bytes:
    """foxglove.Log of one :mod:`logging` record (``level`` a logging level)."""
    import logging

    from foxglove_schemas_protobuf.Log_pb2 import Log

    L = Log.Level
    lv = int(level)
    fg = (L.FATAL if lv >= logging.CRITICAL else L.ERROR if lv >= logging.ERROR else
          L.WARNING if lv >= logging.WARNING else L.INFO if lv >= logging.INFO else L.DEBUG)
    msg = Log(timestamp=_timestamp(wall_usec), level=fg, message=str(message), name=str(name), file=str(file),
              line=max(0, int(line)))
    return bytes(msg.SerializeToString())
