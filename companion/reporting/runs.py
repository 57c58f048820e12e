"""A session's small topics for people: pose tracks, errors against ground truth, headline metrics, shared by
the comparison and the report."""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import NDArray

from companion.core.frames import Pose
from companion.errors import LogError
from companion.io import log_schema as ls
from companion.io.log_schema import HealthRecord, KeyframeRecord
from companion.io.mcap_read import read_session

log = logging.getLogger(__name__)

FloatArray: TypeAlias = NDArray[np.float64]


#: Topics :func:`load_run` reads (everything but images, heatmaps and annotations).
RUN_TOPICS: tuple[str, ...] = (
    ls.TOPIC_POSE_TELEMETRY, ls.TOPIC_POSE_TELEMETRY_RAW, ls.TOPIC_POSE_GROUNDTRUTH, ls.TOPIC_POSE_PUBLISHED,
    ls.TOPIC_POSE_OPTIMISED, ls.TOPIC_POSE_RECEIVED,
    ls.TOPIC_KEYFRAME, ls.TOPIC_HEALTH, ls.TOPIC_ESTIMATE_SENT, ls.TOPIC_SCENE_TURBINE,
)

#: What the baselines of ``summary.json`` (and ``sitl fly``'s report.json, same names) are.
BASELINE_DEFINITIONS: Mapping[str, str] = {
    "telemetry": "the autopilot's GPS/IMU pose as it sent it, unsmoothed, at each publish tick "
    f"({ls.TOPIC_POSE_TELEMETRY_RAW}); sessions without that topic use {ls.TOPIC_POSE_TELEMETRY}",
    "telemetry_smoothed": "what the companion alone makes of the autopilot's pose (position smoothed with "
    f"velocity, no images), at each publish tick ({ls.TOPIC_POSE_TELEMETRY})",
    "published": f"the estimates as the autopilot received them, at their arrival ({ls.TOPIC_POSE_RECEIVED}, a live "
    f"sitl fly's truth.mcap), else as the companion sent them ({ls.TOPIC_POSE_PUBLISHED})",
    "method": "RMSE of the error against the ground truth interpolated (lerp/slerp) to each pose's own time, "
    "no alignment",
}
_ROW_NAMES = {"telemetry": "GPS/IMU telemetry (raw)", "telemetry_smoothed": "GPS/IMU telemetry smoothed by the app"}

#: Ground truth is interpolated across gaps up to this long (longer gaps: no error for poses inside).
GT_MAX_GAP_USEC = 500_000

HEALTH_COLOURS: Mapping[str, str] = {
    "WAITING_FOR_AUTOPILOT": "#9e9e9e",
    "WAITING_FOR_TURBINE": "#64b5f6",
    "TRACKING": "#43a047",
    "DEGRADED": "#fb8c00",
    "LOST": "#e53935",
}


# ---- loading ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Track:
    """A pose track: ``time_usec`` (N,) increasing, ``pos_ned_m`` (N, 3), ``R`` (N, 3, 3)."""

    time_usec: NDArray[np.int64]
    pos_ned_m: FloatArray
    R: FloatArray

    @staticmethod
    def of(times: Sequence[int], poses: Sequence[Pose]) -> Track:
        t = np.asarray(times, dtype=np.int64).reshape(-1)
        order = np.argsort(t, kind="stable")
        pos = np.array([poses[i].t for i in order], dtype=np.float64).reshape(-1, 3)
        R = np.array([poses[i].R for i in order], dtype=np.float64).reshape(-1, 3, 3)
        return Track(t[order], pos, R)

    def __len__(self) -> int:
        return len(self.time_usec)


@dataclass(frozen=True)
class RunData:
    """The small topics of one session (see :data:`RUN_TOPICS`)."""

    path: str
    metadata: Mapping[str, Mapping[str, str]]
    #: The GPS/IMU baseline: the autopilot's pose as it sent it (``/pose/telemetry/raw``, SITL) or, in a session
    #: without it, the app's smoothed telemetry (``/pose/telemetry``); :attr:`telemetry_source` says which.
    telemetry: Track
    groundtruth: Track
    published: Track
    optimised: Track
    keyframes: tuple[KeyframeRecord, ...]
    health: tuple[HealthRecord, ...]
    #: Published position standard deviation (N, 3), m, at ``published_cov_time_usec`` (from the estimates sent).
    published_pos_std_m: FloatArray
    published_cov_time_usec: NDArray[np.int64]
    reset_counters: NDArray[np.int64]
    skeleton_points_m: FloatArray | None
    skeleton_lines: tuple[tuple[int, int], ...]
    time_range_usec: tuple[int, int]
    #: ``/pose/telemetry``: what the companion alone makes of the autopilot's pose (position smoothed, no images)
    telemetry_smoothed: Track = field(default_factory=lambda: Track.of([], []))
    telemetry_source: str = ls.TOPIC_POSE_TELEMETRY
    #: ``/pose/received`` (live SITL, truth.mcap): the estimates as the autopilot received them
    received: Track = field(default_factory=lambda: Track.of([], []))

    @property
    def t0_usec(self) -> int:
        return self.time_range_usec[0]

    def config_section(self, name: str) -> dict[str, Any]:
        raw = self.metadata.get("config", {}).get(name)
        try:
            v = json.loads(raw) if raw else {}
        except json.JSONDecodeError:
            return {}
        return v if isinstance(v, dict) else {}


_URT_DIAG = (0, 6, 11)  # x, y, z variances in MAVLink's 21-element upper-right triangle


def load_run(path: str | os.PathLike[str], extra: Sequence[str | os.PathLike[str]] = ()) -> RunData:
    """Read the poses, keyframes, health and estimates of a session; LogError for a bad or empty file. ``extra``:
    files on the session's clock whose pose topics are added (a live ``sitl fly``'s ``truth.mcap``)."""
    s = read_session(path, topics=RUN_TOPICS)
    tr = s.time_range_usec
    if tr is None:
        raise LogError(f"{path}: the session holds no records to report on")
    poses: dict[str, list[Any]] = {k: list(v) for k, v in s.poses.items()}
    for p in extra:
        for topic, recs in read_session(p, topics=RUN_TOPICS).poses.items():
            poses[topic] = list(recs)  # replaces the session's (truth.mcap's ground truth is the scored one)

    def track(topic: str) -> Track:
        recs = poses.get(topic, [])
        return Track.of([r.time_usec for r in recs], [r.pose for r in recs])

    raw_topic = ls.TOPIC_POSE_TELEMETRY_RAW if poses.get(ls.TOPIC_POSE_TELEMETRY_RAW) else ls.TOPIC_POSE_TELEMETRY
    est = s.estimates_sent
    cov = np.array([[e.covariance[k] for k in _URT_DIAG] for e in est], dtype=np.float64).reshape(-1, 3)
    scene = s.scenes.get(ls.TOPIC_SCENE_TURBINE, ())
    skel = next((r for r in scene if r.skeleton_points_m is not None), None)
    return RunData(
        path=str(path),
        metadata=s.metadata,
        telemetry=track(raw_topic),
        telemetry_smoothed=track(ls.TOPIC_POSE_TELEMETRY),
        telemetry_source=raw_topic,
        received=track(ls.TOPIC_POSE_RECEIVED),
        groundtruth=track(ls.TOPIC_POSE_GROUNDTRUTH),
        published=track(ls.TOPIC_POSE_PUBLISHED),
        optimised=track(ls.TOPIC_POSE_OPTIMISED),
        keyframes=tuple(sorted(s.keyframes, key=lambda k: k.time_usec)),
        health=tuple(sorted(s.health, key=lambda h: h.time_usec)),
        published_pos_std_m=np.sqrt(np.clip(cov, 0.0, None)),
        published_cov_time_usec=np.array([e.time_usec for e in est], dtype=np.int64),
        reset_counters=np.array([e.reset_counter for e in est], dtype=np.int64),
        skeleton_points_m=None if skel is None else skel.skeleton_points_m,
        skeleton_lines=() if skel is None else skel.skeleton_lines,
        time_range_usec=tr,
    )


# ---- errors against ground truth ---------------------------------------------------------------------
@dataclass(frozen=True)
class ErrorSeries:
    """Per-pose error against ground truth: ``time_usec`` (N,), ``position_m`` (N,), ``rotation_deg`` (N,)."""

    time_usec: NDArray[np.int64]
    position_m: FloatArray
    rotation_deg: FloatArray

    def stats(self) -> dict[str, float | int | None]:
        n = len(self.time_usec)
        if n == 0:
            return {"n": 0, "position_rmse_m": None, "position_max_m": None, "rotation_rmse_deg": None,
                    "rotation_max_deg": None}
        return {
            "n": n,
            "position_rmse_m": float(np.sqrt(np.mean(self.position_m**2))),
            "position_max_m": float(np.max(self.position_m)),
            "rotation_rmse_deg": float(np.sqrt(np.mean(self.rotation_deg**2))),
            "rotation_max_deg": float(np.max(self.rotation_deg)),
        }


def error_series(gt: Track, track: Track, max_gap_usec: int = GT_MAX_GAP_USEC) -> ErrorSeries:
    """Error of ``track`` against ``gt`` interpolated at the track's times (poses outside the ground truth's
    span or inside a gap longer than ``max_gap_usec`` are left out)."""
    from scipy.spatial.transform import Rotation

    empty = ErrorSeries(np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    if len(gt) == 0 or len(track) == 0:
        return empty
    t = track.time_usec
    if len(gt) == 1:
        keep = t == gt.time_usec[0]
        i0 = np.zeros(len(t), dtype=np.int64)
        i1 = i0
        alpha = np.zeros(len(t))
    else:
        i1 = np.clip(np.searchsorted(gt.time_usec, t, side="left"), 1, len(gt) - 1)
        i0 = i1 - 1
        t0, t1 = gt.time_usec[i0], gt.time_usec[i1]
        exact0, exact1 = t == t0, t == t1
        keep = exact0 | exact1 | ((t > t0) & (t < t1) & (t1 - t0 <= max_gap_usec))
        alpha = np.where(t1 > t0, (t - t0) / np.maximum(t1 - t0, 1), 0.0)
        alpha = np.where(exact1, 1.0, np.where(exact0, 0.0, alpha))
    if not np.any(keep):
        return empty
    i0, i1, a = i0[keep], i1[keep], alpha[keep]
    p_gt = (1.0 - a)[:, None] * gt.pos_ned_m[i0] + a[:, None] * gt.pos_ned_m[i1]
    R0 = Rotation.from_matrix(gt.R[i0])
    rel = (R0.inv() * Rotation.from_matrix(gt.R[i1])).as_rotvec()
    R_gt = R0 * Rotation.from_rotvec(rel * a[:, None])
    R_err = R_gt.inv() * Rotation.from_matrix(track.R[keep])
    return ErrorSeries(t[keep], np.linalg.norm(track.pos_ned_m[keep] - p_gt, axis=1),
                       np.degrees(R_err.magnitude()))


def publish_rate_hz(times_usec: NDArray[np.int64], gap_usec: int = 500_000) -> float | None:
    """Messages per second while sending: intervals longer than ``gap_usec`` (not sending) are left out."""
    if len(times_usec) < 2:
        return None
    d = np.diff(np.sort(times_usec))
    ok = d < gap_usec
    span = float(d[ok].sum()) / 1e6
    return None if span <= 0 else float(ok.sum()) / span


def _percentile(values: Sequence[float] | FloatArray, q: float) -> float | None:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(np.percentile(v, q)) if len(v) else None


def _mean(values: Sequence[float] | FloatArray) -> float | None:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(np.mean(v)) if len(v) else None


def _json_safe(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    if isinstance(v, np.ndarray):
        return _json_safe(v.tolist())
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(float(v)) else None
    return v



@dataclass(frozen=True)
class RunMetrics:
    """Headline numbers of one run (None: not in the log)."""

    path: str
    keyframes: int
    published: int
    keyframe_error: Mapping[str, float | int | None]
    published_error: Mapping[str, float | int | None]
    telemetry_error: Mapping[str, float | int | None]
    telemetry_smoothed_error: Mapping[str, float | int | None]
    correspondences_mean: float | None
    points_mean: float | None
    lines_mean: float | None
    latency_p50_ms: float | None
    latency_p99_ms: float | None
    stage_mean_ms: Mapping[str, float | None]




def _n_corr(k: KeyframeRecord) -> int:
    return int(k.counts.get("points", 0)) + int(k.counts.get("lines", 0))


def run_metrics(run: RunData) -> RunMetrics:
    kfs = run.keyframes
    stages = sorted({s for k in kfs for s in k.timings_ms if s != "gate"})
    return RunMetrics(
        path=run.path,
        keyframes=len(kfs),
        published=len(run.published),
        keyframe_error=error_series(run.groundtruth, run.optimised).stats(),
        published_error=error_series(run.groundtruth, run.received if len(run.received) else run.published).stats(),
        telemetry_error=error_series(run.groundtruth, run.telemetry).stats(),
        telemetry_smoothed_error=error_series(run.groundtruth, run.telemetry_smoothed).stats(),
        correspondences_mean=_mean([_n_corr(k) for k in kfs]),
        points_mean=_mean([k.counts.get("points", 0) for k in kfs]),
        lines_mean=_mean([k.counts.get("lines", 0) for k in kfs]),
        latency_p50_ms=_percentile([k.latency_ms for k in kfs], 50),
        latency_p99_ms=_percentile([k.latency_ms for k in kfs], 99),
        stage_mean_ms={s: _mean([k.timings_ms.get(s, math.nan) for k in kfs]) for s in stages},
    )



def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _mkdir(d: Path) -> None:
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"{d}: cannot create directory: {exc.strerror}") from None


def _save(fig: Any, path: Path, dpi: int = 100) -> Path:
    plt = _plt()
    try:
        fig.savefig(path, dpi=dpi)
    except OSError as exc:
        raise LogError(f"{path}: cannot write: {exc.strerror}") from None
    finally:
        plt.close(fig)
    return path
