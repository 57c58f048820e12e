"""What a frame and a keyframe put in the session log: functions shared by the live app, replay and the offline
flight, so that every session carries the same channels.

* :func:`log_frame`: per camera frame, the image, its calibration, the telemetry pose the pipeline took, the
  ``/tf`` tree ``enu -> ned -> base_link -> camera`` at the frame's time (Foxglove's 3D panel places the drone,
  the image and the camera frustum with it) and, in SITL, the ground truth.
* :func:`log_keyframe`: heatmaps, prior, correspondences (on the camera image and on the heatmaps, each in its
  own image's pixels), optimised pose, the keyframe record and the keyframe path.
* :func:`attach_log_handler`: the app's warnings onto ``/log``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics, rescale_uv_px
from companion.core.frames import Pose
from companion.core.graph import GraphSeed
from companion.io import log_schema as ls
from companion.io.mcap_log import RecorderLogHandler, SessionRecorder

from .pipeline import KeyframeOutput

#: The logger whose records go to ``/log`` (the whole package).
APP_LOGGER = "companion"


def attach_log_handler(
    rec: SessionRecorder, clock_usec: Callable[[], int], level: int = logging.WARNING
) -> RecorderLogHandler:
    """Put the package's log records of ``level`` and above on the session's ``/log`` (foxglove.Log), stamped
    with ``clock_usec()`` (the session clock). Remove it with :func:`detach_log_handler` before closing."""
    h = RecorderLogHandler(rec, clock_usec, level)
    logging.getLogger(APP_LOGGER).addHandler(h)
    rec.log_text(max(0, int(clock_usec())), logging.INFO, __name__,
                 f"session log started; the app's {logging.getLevelName(level)} records and above follow")
    return h


def detach_log_handler(handler: logging.Handler) -> None:
    logging.getLogger(APP_LOGGER).removeHandler(handler)


def log_frame(
    rec: SessionRecorder,
    time_usec: int,
    image: bytes | NDArray[np.uint8],
    T_world_body_telemetry: Pose,
    T_body_cam: Pose,
    cam: CameraIntrinsics,
    T_world_body_truth: Pose | None = None,
) -> None:
    """One camera frame: ``/camera/image``, ``/camera/calibration``, ``/pose/telemetry/frame`` and ``/tf`` (``enu
    -> ned``, ``ned -> base_link`` = the telemetry pose the pipeline took for this frame, ``base_link -> camera``
    = the mount), all at the frame's time; ``/pose/groundtruth`` when the simulator's truth is given. The static
    transforms are re-sent with every frame so that Foxglove finds them after any seek."""
    if rec.log_image(ls.TOPIC_CAMERA_IMAGE, time_usec, image):  # with each image kept (not with decimated ones)
        rec.log_camera_calibration(time_usec, cam.width_px, cam.height_px, cam.K, cam.dist)
    rec.log_pose(ls.TOPIC_POSE_TELEMETRY_FRAME, time_usec, T_world_body_telemetry)
    if rec.config.display_frame is not None:
        rec.log_transform(time_usec, Pose(ls.R_ENU_NED, np.zeros(3)), rec.config.display_frame, ls.FRAME_NED)
    rec.log_transform(time_usec, T_world_body_telemetry, ls.FRAME_NED, ls.FRAME_BODY)
    rec.log_transform(time_usec, T_body_cam, ls.FRAME_BODY, ls.FRAME_CAMERA)
    if T_world_body_truth is not None:
        rec.log_groundtruth(time_usec, T_world_body_truth)


def log_keyframe(
    rec: SessionRecorder,
    out: KeyframeOutput,
    camera_size_px: tuple[int, int],
    latency_ms: float,
    gate: str,
    path: list[np.ndarray],
    cam_hm: CameraIntrinsics | None = None,
) -> None:
    """Heatmaps, prior, correspondences (on ``/search/annotations`` scaled to the camera image, on
    ``/cnn/annotations`` in the heatmaps' own pixels), optimised pose, the keyframe record and, every 10 keyframes,
    the keyframe path. ``path`` is the caller's list of optimised positions (appended)."""
    t = out.time_usec
    rec.log_heatmaps(ls.TOPIC_CNN_HEATMAPS, t, out.heatmaps)
    rec.log_heatmaps(ls.TOPIC_CNN_PRIOR, t, out.prior)
    if cam_hm is not None:
        rec.log_camera_calibration(t, cam_hm.width_px, cam_hm.height_px, cam_hm.K, cam_hm.dist,
                                   topic=ls.TOPIC_CNN_CALIBRATION, scale=1.0)
    c = out.correspondences
    hm_size = (out.heatmaps.shape[2], out.heatmaps.shape[1])
    pred_hm = np.concatenate([c.point_pred_uv_px, c.line_pred_uv_px])
    meas_hm = np.concatenate([c.point_uv_px, c.line_uv_px])
    caption = f"kf {out.index}: {c.n_points}p {c.n_lines}l"
    pred, meas = rescale_uv_px(pred_hm, hm_size, camera_size_px), rescale_uv_px(meas_hm, hm_size, camera_size_px)
    rec.log_annotations(ls.TOPIC_SEARCH_ANNOTATIONS, t, pred, meas, text=caption)
    rec.log_annotations(ls.TOPIC_HEATMAP_ANNOTATIONS, t, pred_hm, meas_hm, text=caption, uv_scale=1.0)
    rec.log_pose(ls.TOPIC_POSE_OPTIMISED, t, out.T_world_body)
    rec.log_keyframe(
        t,
        out.index,
        out.T_world_body_telemetry,
        out.T_world_body,
        {
            "points": out.n_points,
            "lines": out.n_lines,
            "lines_occluded": out.n_lines_occluded,
            "degenerate": int(out.degenerate),
            "seq": out.seq,
            "reinitialised": int(out.reinitialised),
            "gate_accepted": int(gate not in ("rejected", "implausible")),
        },
        latency_ms,
        {
            "prior": out.timings.prior_ms,
            "cnn": out.timings.cnn_ms,
            "graph": out.timings.graph_ms,
            "search": out.timings.search_ms,  # the part of graph spent measuring (association, edges)
            "cpu": out.timings.cpu_ms,  # the keyframe thread's CPU time: what the wall times are beside load
            "fit_rms_px": out.fit_rms_px,
        },
    )
    path.append(out.T_world_body.t)
    if out.index % 10 == 0:
        rec.log_scene(ls.TOPIC_SCENE_PATH, t, path_m=np.array(path))


def log_reinit(rec: SessionRecorder, time_usec: int, seed: GraphSeed | None) -> None:
    """The estimator restarted (``/diagnostics`` "reinit"): from the bare GPS/IMU pose, or seeded with the carried
    correction (its sigmas in metres and degrees)."""
    values: dict[str, float | int | str | bool | None] = {"seeded": seed is not None}
    if seed is not None:
        values["sigma_translation_m"] = seed.sigma_translation_m
        values["sigma_rotation_deg"] = float(np.degrees(seed.sigma_rotation_rad))
        values["correction_m"] = float(np.linalg.norm(seed.correction.t))
    rec.log_diagnostics(time_usec, "reinit", values)
