"""What a keyframe puts in the session log: one function shared by the live app and replay."""

from __future__ import annotations

import numpy as np

from companion.core.graph import GraphSeed
from companion.io import log_schema as ls
from companion.io.mcap_log import SessionRecorder

from .pipeline import KeyframeOutput


def log_keyframe(
    rec: SessionRecorder,
    out: KeyframeOutput,
    camera_size_px: tuple[int, int],
    latency_ms: float,
    gate: str,
    path: list[np.ndarray],
) -> None:
    """Heatmaps, prior, correspondences (scaled to the camera image), optimised pose, the keyframe record and,
    every 10 keyframes, the keyframe path. ``path`` is the caller's list of optimised positions (appended)."""
    t = out.time_usec
    rec.log_heatmaps(ls.TOPIC_CNN_HEATMAPS, t, out.heatmaps)
    rec.log_heatmaps(ls.TOPIC_CNN_PRIOR, t, out.prior)
    c = out.correspondences
    scale = np.array([camera_size_px[0] / out.heatmaps.shape[2], camera_size_px[1] / out.heatmaps.shape[1]])
    pred = np.concatenate([c.point_pred_uv_px, c.line_pred_uv_px]) * scale
    meas = np.concatenate([c.point_uv_px, c.line_uv_px]) * scale
    rec.log_annotations(ls.TOPIC_SEARCH_ANNOTATIONS, t, pred, meas, text=f"kf {out.index}: {c.n_points}p {c.n_lines}l")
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
