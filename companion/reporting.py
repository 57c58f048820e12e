"""Reading a session log for people: run comparison (``companion compare``) and the inspection report
(``companion report``).

* :func:`load_run` -> :class:`RunData`: the small topics of a session (poses, keyframes, health, estimates
  sent, turbine skeleton), no images.
* :func:`compare_runs` -> :class:`Comparison` of two sessions: keyframes matched by frame time, the
  position / rotation difference of their optimised poses, each run's error against ground truth (when the
  log has ``/pose/groundtruth``), correspondences found and timing; :func:`write_comparison` writes
  ``compare.json`` and ``compare.png``.
* :func:`write_report` -> :class:`ReportResult`: ``report.html`` (self-contained: figures embedded as PNG
  data, also written alongside), ``summary.json`` and the figures: path in 3D around the turbine, error
  (ground truth) or published covariance over time, health timeline, keyframe latency histogram,
  detections per keyframe, and a few keyframes with their correspondences drawn on the camera frame.

Errors against ground truth: the ground truth (logged at frame times) is interpolated to each pose's own
time (lerp / slerp); no alignment (every track is ``T_world_body`` in the same local NED frame). Times in
figures are seconds since the session's first record. Plots use matplotlib's Agg backend.
"""

from __future__ import annotations

import base64
import html
import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import NDArray

from companion.core.frames import Pose, rotation_angle_rad
from companion.errors import LogError
from companion.io import log_schema as ls
from companion.io.log_schema import AnnotationRecord, HealthRecord, ImageRecord, KeyframeRecord
from companion.io.mcap_read import iter_messages, read_session

log = logging.getLogger(__name__)

FloatArray: TypeAlias = NDArray[np.float64]

#: Topics :func:`load_run` reads (everything but images, heatmaps and annotations).
RUN_TOPICS: tuple[str, ...] = (
    ls.TOPIC_POSE_TELEMETRY, ls.TOPIC_POSE_TELEMETRY_RAW, ls.TOPIC_POSE_GROUNDTRUTH, ls.TOPIC_POSE_PUBLISHED,
    ls.TOPIC_POSE_OPTIMISED,
    ls.TOPIC_KEYFRAME, ls.TOPIC_HEALTH, ls.TOPIC_ESTIMATE_SENT, ls.TOPIC_SCENE_TURBINE,
)

#: What the baselines of ``summary.json`` (and ``sitl fly``'s report.json, same names) are.
BASELINE_DEFINITIONS: Mapping[str, str] = {
    "telemetry": "the autopilot's GPS/IMU pose as it sent it, unsmoothed, at each publish tick "
    f"({ls.TOPIC_POSE_TELEMETRY_RAW}); sessions without that topic use {ls.TOPIC_POSE_TELEMETRY}",
    "telemetry_smoothed": "what the companion alone makes of the autopilot's pose (position smoothed with "
    f"velocity, no images), at each publish tick ({ls.TOPIC_POSE_TELEMETRY})",
    "published": f"the estimates sent to the autopilot ({ls.TOPIC_POSE_PUBLISHED})",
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


def load_run(path: str | os.PathLike[str]) -> RunData:
    """Read the poses, keyframes, health and estimates of a session; LogError for a bad or empty file."""
    s = read_session(path, topics=RUN_TOPICS)
    tr = s.time_range_usec
    if tr is None:
        raise LogError(f"{path}: the session holds no records to report on")

    def track(topic: str) -> Track:
        t, poses = s.pose_track(topic)
        return Track.of(list(t), list(poses))

    raw_topic = ls.TOPIC_POSE_TELEMETRY_RAW if s.poses.get(ls.TOPIC_POSE_TELEMETRY_RAW) else ls.TOPIC_POSE_TELEMETRY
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


# ---- comparison ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KeyframePair:
    """One keyframe of run A matched to one of run B (times in microseconds; NaN where unknown)."""

    time_a_usec: int
    time_b_usec: int
    position_diff_m: float
    rotation_diff_deg: float
    error_a_m: float
    error_b_m: float
    rotation_error_a_deg: float
    rotation_error_b_deg: float
    correspondences_a: int
    correspondences_b: int
    latency_a_ms: float
    latency_b_ms: float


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


@dataclass(frozen=True)
class Comparison:
    """Difference of two runs A and B (see :func:`compare_runs`)."""

    a: RunMetrics
    b: RunMetrics
    max_dt_usec: int
    pairs: tuple[KeyframePair, ...]
    only_a_usec: tuple[int, ...]
    only_b_usec: tuple[int, ...]
    published_common: int
    published_max_position_diff_m: float
    published_max_rotation_diff_deg: float
    t0_usec: int = 0
    notes: tuple[str, ...] = field(default_factory=tuple)

    def diff_stats(self) -> dict[str, float | None]:
        dp = np.array([p.position_diff_m for p in self.pairs])
        dr = np.array([p.rotation_diff_deg for p in self.pairs])
        dc = np.array([p.correspondences_b - p.correspondences_a for p in self.pairs], dtype=float)
        return {
            "position_diff_max_m": float(dp.max()) if len(dp) else None,
            "position_diff_rms_m": float(np.sqrt(np.mean(dp**2))) if len(dp) else None,
            "rotation_diff_max_deg": float(dr.max()) if len(dr) else None,
            "rotation_diff_rms_deg": float(np.sqrt(np.mean(dr**2))) if len(dr) else None,
            "correspondences_diff_mean": float(dc.mean()) if len(dc) else None,
        }

    def to_json(self) -> dict[str, Any]:
        return _json_safe({
            "a": asdict(self.a),
            "b": asdict(self.b),
            "max_dt_usec": self.max_dt_usec,
            "keyframes_matched": len(self.pairs),
            "keyframes_only_a_usec": list(self.only_a_usec),
            "keyframes_only_b_usec": list(self.only_b_usec),
            "difference": self.diff_stats(),
            "published_common": self.published_common,
            "published_max_position_diff_m": self.published_max_position_diff_m,
            "published_max_rotation_diff_deg": self.published_max_rotation_diff_deg,
            "pairs": [asdict(p) for p in self.pairs],
            "notes": list(self.notes),
        })

    def format(self) -> str:
        """A human-readable table (for the terminal)."""

        def f(v: float | int | None, spec: str = ".3f") -> str:
            return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)

        a, b = self.a, self.b
        d = self.diff_stats()
        rows = [
            ("keyframes", f(a.keyframes, "d"), f(b.keyframes, "d")),
            ("published estimates", f(a.published, "d"), f(b.published, "d")),
            ("keyframe error RMSE [m]", f(a.keyframe_error.get("position_rmse_m")),
             f(b.keyframe_error.get("position_rmse_m"))),
            ("keyframe error RMSE [deg]", f(a.keyframe_error.get("rotation_rmse_deg")),
             f(b.keyframe_error.get("rotation_rmse_deg"))),
            ("published error RMSE [m]", f(a.published_error.get("position_rmse_m")),
             f(b.published_error.get("position_rmse_m"))),
            ("telemetry error RMSE [m]", f(a.telemetry_error.get("position_rmse_m")),
             f(b.telemetry_error.get("position_rmse_m"))),
            ("correspondences / keyframe", f(a.correspondences_mean, ".1f"), f(b.correspondences_mean, ".1f")),
            ("keyframe latency p50 [ms]", f(a.latency_p50_ms, ".1f"), f(b.latency_p50_ms, ".1f")),
            ("keyframe latency p99 [ms]", f(a.latency_p99_ms, ".1f"), f(b.latency_p99_ms, ".1f")),
        ]
        for k in sorted(set(a.stage_mean_ms) | set(b.stage_mean_ms)):
            rows.append((f"  {k} mean [ms]", f(a.stage_mean_ms.get(k), ".1f"), f(b.stage_mean_ms.get(k), ".1f")))
        lines = [f"A: {a.path}", f"B: {b.path}", f"{'':30s}{'A':>12s}{'B':>12s}"]
        lines += [f"{name:30s}{x:>12s}{y:>12s}" for name, x, y in rows]
        lines.append(
            f"matched keyframes {len(self.pairs)} (|dt| <= {self.max_dt_usec / 1e3:.0f} ms), only in A "
            f"{len(self.only_a_usec)}, only in B {len(self.only_b_usec)}"
        )
        lines.append(
            f"B - A keyframe pose: position max {f(d['position_diff_max_m'], '.3g')} m, rms "
            f"{f(d['position_diff_rms_m'], '.3g')} m; rotation max {f(d['rotation_diff_max_deg'], '.3g')} deg; "
            f"correspondences {f(d['correspondences_diff_mean'], '+.2f')} per keyframe"
        )
        if self.published_common:
            lines.append(
                f"published at the same ticks: {self.published_common}, max difference "
                f"{f(self.published_max_position_diff_m, '.3g')} m / "
                f"{f(self.published_max_rotation_diff_deg, '.3g')} deg"
            )
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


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
        published_error=error_series(run.groundtruth, run.published).stats(),
        telemetry_error=error_series(run.groundtruth, run.telemetry).stats(),
        telemetry_smoothed_error=error_series(run.groundtruth, run.telemetry_smoothed).stats(),
        correspondences_mean=_mean([_n_corr(k) for k in kfs]),
        points_mean=_mean([k.counts.get("points", 0) for k in kfs]),
        lines_mean=_mean([k.counts.get("lines", 0) for k in kfs]),
        latency_p50_ms=_percentile([k.latency_ms for k in kfs], 50),
        latency_p99_ms=_percentile([k.latency_ms for k in kfs], 99),
        stage_mean_ms={s: _mean([k.timings_ms.get(s, math.nan) for k in kfs]) for s in stages},
    )


def match_times(ta: NDArray[np.int64], tb: NDArray[np.int64], max_dt_usec: int) -> list[tuple[int, int]]:
    """Index pairs (i, j) of mutually nearest times with ``|ta[i] - tb[j]| <= max_dt_usec`` (both sorted)."""
    if len(ta) == 0 or len(tb) == 0:
        return []

    def nearest(x: NDArray[np.int64], ref: NDArray[np.int64]) -> NDArray[np.int64]:
        j = np.clip(np.searchsorted(ref, x), 1, len(ref) - 1) if len(ref) > 1 else np.zeros(len(x), np.int64)
        if len(ref) == 1:
            return j
        left = np.abs(x - ref[j - 1]) <= np.abs(ref[j] - x)
        return np.where(left, j - 1, j)

    ja = nearest(ta, tb)
    ib = nearest(tb, ta)
    out = []
    for i, j in enumerate(ja):
        if ib[j] == i and abs(int(ta[i]) - int(tb[j])) <= max_dt_usec:
            out.append((i, int(j)))
    return out


def compare_runs(
    a_path: str | os.PathLike[str], b_path: str | os.PathLike[str], max_dt_s: float = 0.05
) -> Comparison:
    """Compare two sessions (e.g. a flight and its replay, or two configs on one log).

    Keyframes are matched by frame time (mutually nearest within ``max_dt_s``); their optimised poses are
    differenced, and each is scored against its own run's ground truth when present."""
    ra, rb = load_run(a_path), load_run(b_path)
    max_dt = round(max_dt_s * 1e6)
    ka = [k for k in ra.keyframes if k.T_world_body_optimised is not None]
    kb = [k for k in rb.keyframes if k.T_world_body_optimised is not None]
    ta = np.array([k.time_usec for k in ka], dtype=np.int64)
    tb = np.array([k.time_usec for k in kb], dtype=np.int64)
    pairs_idx = match_times(ta, tb, max_dt)

    def gt_err(run: RunData, k: KeyframeRecord) -> tuple[float, float]:
        assert k.T_world_body_optimised is not None
        tr = Track.of([k.time_usec], [k.T_world_body_optimised])
        e = error_series(run.groundtruth, tr)
        return (float(e.position_m[0]), float(e.rotation_deg[0])) if len(e.time_usec) else (math.nan, math.nan)

    pairs = []
    for i, j in pairs_idx:
        x, y = ka[i], kb[j]
        assert x.T_world_body_optimised is not None and y.T_world_body_optimised is not None
        dp, dr = x.T_world_body_optimised.distance_to(y.T_world_body_optimised)
        ea, eb = gt_err(ra, x), gt_err(rb, y)
        pairs.append(KeyframePair(x.time_usec, y.time_usec, dp, math.degrees(dr), ea[0], eb[0], ea[1], eb[1],
                                  _n_corr(x), _n_corr(y), x.latency_ms, y.latency_ms))
    matched_a = {i for i, _ in pairs_idx}
    matched_b = {j for _, j in pairs_idx}
    # published estimates at identical tick times (a replay keeps the recorded ticks)
    pa = {int(t): i for i, t in enumerate(ra.published.time_usec)}
    common = [(pa[int(t)], j) for j, t in enumerate(rb.published.time_usec) if int(t) in pa]
    pdp = [float(np.linalg.norm(ra.published.pos_ned_m[i] - rb.published.pos_ned_m[j])) for i, j in common]
    pdr = [math.degrees(rotation_angle_rad(ra.published.R[i], rb.published.R[j])) for i, j in common]
    notes = []
    if not pairs:
        notes.append("no keyframes matched in time: are these runs of the same flight?")
    if len(ra.groundtruth) == 0 or len(rb.groundtruth) == 0:
        notes.append("ground truth missing in " + " and ".join(
            n for n, r in (("A", ra), ("B", rb)) if len(r.groundtruth) == 0) + ": no errors for it")
    return Comparison(
        a=run_metrics(ra),
        b=run_metrics(rb),
        max_dt_usec=max_dt,
        pairs=tuple(pairs),
        only_a_usec=tuple(int(ta[i]) for i in range(len(ta)) if i not in matched_a),
        only_b_usec=tuple(int(tb[j]) for j in range(len(tb)) if j not in matched_b),
        published_common=len(common),
        published_max_position_diff_m=max(pdp, default=math.nan),
        published_max_rotation_diff_deg=max(pdr, default=math.nan),
        t0_usec=min(ra.t0_usec, rb.t0_usec),
        notes=tuple(notes),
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


def write_comparison(cmp: Comparison, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """``compare.json`` and ``compare.png`` (per-keyframe difference, errors, correspondences, latency)."""
    d = Path(out_dir)
    _mkdir(d)
    js = d / "compare.json"
    try:
        js.write_text(json.dumps(cmp.to_json(), indent=2))
    except OSError as exc:
        raise LogError(f"{js}: cannot write: {exc.strerror}") from None
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5))
    t = np.array([p.time_a_usec - cmp.t0_usec for p in cmp.pairs], dtype=np.float64) / 1e6
    ax = axes[0, 0]
    if len(t):
        ax.semilogy(t, np.maximum([p.position_diff_m for p in cmp.pairs], 1e-16), "b.-", lw=0.8,
                    label="position [m]")
        ax.semilogy(t, np.maximum([p.rotation_diff_deg for p in cmp.pairs], 1e-16), "m.-", lw=0.8,
                    label="rotation [deg]")
        ax.legend(fontsize=8)
    ax.set_title("B - A: optimised keyframe pose difference (0 drawn at 1e-16)")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    ax = axes[0, 1]
    ea = np.array([p.error_a_m for p in cmp.pairs])
    eb = np.array([p.error_b_m for p in cmp.pairs])
    if len(t) and (np.any(np.isfinite(ea)) or np.any(np.isfinite(eb))):
        ax.plot(t, ea, "b.-", lw=0.8, label="A")
        ax.plot(t, eb, "r.--", lw=0.8, label="B")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no ground truth", ha="center", va="center", transform=ax.transAxes)
    ax.set_title("keyframe position error vs ground truth [m]")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    ax = axes[1, 0]
    if len(t):
        ax.plot(t, [p.correspondences_a for p in cmp.pairs], "b.-", lw=0.8, label="A")
        ax.plot(t, [p.correspondences_b for p in cmp.pairs], "r.--", lw=0.8, label="B")
        ax.legend(fontsize=8)
    ax.set_title("correspondences per keyframe")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    ax = axes[1, 1]
    la = np.array([p.latency_a_ms for p in cmp.pairs])
    lb = np.array([p.latency_b_ms for p in cmp.pairs])
    la, lb = la[np.isfinite(la)], lb[np.isfinite(lb)]
    if len(la) or len(lb):
        both = np.concatenate([la, lb])
        bins = np.linspace(float(both.min()) - 1.0, float(both.max()) + 1.0, 30)
        ax.hist([la, lb], bins=bins, label=["A", "B"], color=["tab:blue", "tab:red"], alpha=0.8)
        ax.legend(fontsize=8)
    ax.set_title("keyframe latency [ms]")
    ax.grid(alpha=0.3)
    fig.suptitle(f"A: {Path(cmp.a.path).name}   B: {Path(cmp.b.path).name}", fontsize=10)
    fig.tight_layout()
    png = _save(fig, d / "compare.png")
    return {"json": js, "png": png}


# ---- the inspection report ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ReportResult:
    out_dir: Path
    html: Path
    summary_json: Path
    figures: Mapping[str, Path]
    summary: Mapping[str, Any]


def health_intervals(run: RunData) -> list[tuple[str, int, int, str]]:
    """(state, start_usec, end_usec, reason) from the health transitions to the end of the session."""
    h = run.health
    end = run.time_range_usec[1]
    out = []
    for i, r in enumerate(h):
        stop = h[i + 1].time_usec if i + 1 < len(h) else end
        out.append((r.state, r.time_usec, max(stop, r.time_usec), r.reason))
    return out


def summarise(run: RunData) -> dict[str, Any]:
    """The numbers of ``summary.json`` (see :func:`write_report`)."""
    m = run_metrics(run)
    t0, t1 = run.time_range_usec
    durations: dict[str, float] = {}
    for state, a, b, _ in health_intervals(run):
        durations[state] = durations.get(state, 0.0) + (b - a) / 1e6
    kfs = run.keyframes
    min_corr = int(run.config_section("health").get("min_correspondences", 6))
    session = run.metadata.get(ls.SESSION_METADATA_NAME, {})
    turbine = run.config_section("turbine")
    perception = run.config_section("perception")
    return _json_safe({
        "log": run.path,
        "app": session.get("app"),
        "created_unix_s": session.get("created_unix_s"),
        "turbine": turbine.get("name"),
        "perception": perception.get("mode"),
        "model": run.metadata.get("model", {}).get("path"),
        "start_usec": t0,
        "duration_s": (t1 - t0) / 1e6,
        "keyframes": len(kfs),
        "published_estimates": len(run.published),
        "publish_rate_hz": publish_rate_hz(run.published.time_usec),
        "reset_counter_max": int(run.reset_counters.max()) if len(run.reset_counters) else 0,
        "has_groundtruth": len(run.groundtruth) > 0,
        "error_vs_groundtruth": {
            "telemetry": m.telemetry_error,
            "telemetry_smoothed": m.telemetry_smoothed_error,
            "published": m.published_error,
            "optimised_keyframes": m.keyframe_error,
            "definitions": {**BASELINE_DEFINITIONS, "telemetry_source": run.telemetry_source},
        } if len(run.groundtruth) else None,
        "published_position_std_m": {
            "median": _percentile(np.linalg.norm(run.published_pos_std_m, axis=1), 50)
            if len(run.published_pos_std_m) else None,
            "p95": _percentile(np.linalg.norm(run.published_pos_std_m, axis=1), 95)
            if len(run.published_pos_std_m) else None,
        },
        "keyframe_latency_ms": {
            "p50": m.latency_p50_ms,
            "p95": _percentile([k.latency_ms for k in kfs], 95),
            "p99": m.latency_p99_ms,
            "max": _percentile([k.latency_ms for k in kfs], 100),
        },
        "stage_mean_ms": m.stage_mean_ms,
        "correspondences_per_keyframe": {
            "mean": m.correspondences_mean,
            "points_mean": m.points_mean,
            "lines_mean": m.lines_mean,
            "min": min((_n_corr(k) for k in kfs), default=None),
            "below_min": sum(1 for k in kfs if _n_corr(k) < min_corr),
            "min_required": min_corr,
        },
        "health_seconds": durations,
        "health_events": [
            {"t_s": (h.time_usec - t0) / 1e6, "state": h.state, "quality_percent": h.quality_percent,
             "reason": h.reason} for h in run.health
        ],
    })


def _figure_path3d(run: RunData, path: Path) -> Path:
    plt = _plt()
    fig = plt.figure(figsize=(13, 6))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    tracks = (
        (run.groundtruth, "ground truth", "k", "-"),
        (run.telemetry, "telemetry (GPS/IMU)", "tab:red", "-"),
        (run.published, "published", "tab:green", "-"),
        (run.optimised, "optimised keyframes", "tab:blue", "o"),
    )
    skel = run.skeleton_points_m
    if skel is not None:
        for n, (i, j) in enumerate(run.skeleton_lines):
            xs, ys, zs = skel[[i, j], 1], skel[[i, j], 0], -skel[[i, j], 2]
            kw = {"label": "turbine"} if n == 0 else {}
            ax.plot(xs, ys, zs, color="0.55", lw=3, **kw)
            ax2.plot(xs, ys, color="0.55", lw=3, **kw)
    pts_all = [skel] if skel is not None else []
    for tr, label, colour, style in tracks:
        if not len(tr):
            continue
        p = tr.pos_ned_m
        pts_all.append(p)
        if style == "o":
            ax.scatter(p[:, 1], p[:, 0], -p[:, 2], color=colour, s=10, label=label)
            ax2.scatter(p[:, 1], p[:, 0], color=colour, s=10, label=label)
        else:
            ax.plot(p[:, 1], p[:, 0], -p[:, 2], color=colour, lw=1.0, label=label)
            ax2.plot(p[:, 1], p[:, 0], color=colour, lw=1.0, label=label)
    if pts_all:  # equal scale on all axes so the turbine looks like one
        allp = np.concatenate(pts_all)
        c = 0.5 * (allp.min(axis=0) + allp.max(axis=0))
        r = 0.5 * float(np.max(allp.max(axis=0) - allp.min(axis=0))) + 1.0
        ax.set_xlim(c[1] - r, c[1] + r)
        ax.set_ylim(c[0] - r, c[0] + r)
        ax.set_zlim(-c[2] - r, -c[2] + r)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("up [m]")
    ax.set_title("flight path around the turbine (3D)")
    ax.legend(loc="upper left", fontsize=8)
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.set_xlabel("east [m]")
    ax2.set_ylabel("north [m]")
    ax2.set_title("seen from above")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _figure_error(run: RunData, path: Path) -> Path:
    plt = _plt()
    t0 = run.t0_usec
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(11, 6), sharex=True)
    if len(run.groundtruth):
        for tr, label, colour, style in ((run.telemetry, "telemetry", "tab:red", "-"),
                                         (run.published, "published", "tab:green", "-"),
                                         (run.optimised, "optimised keyframes", "tab:blue", "o")):
            e = error_series(run.groundtruth, tr)
            if not len(e.time_usec):
                continue
            ts = (e.time_usec - t0) / 1e6
            kw: dict[str, Any] = {"ms": 3, "ls": "none", "marker": "o"} if style == "o" else {"lw": 0.9}
            ax1.plot(ts, e.position_m, color=colour, label=label, **kw)
            ax2.plot(ts, e.rotation_deg, color=colour, label=label, **kw)
        ax1.set_ylabel("position error [m]")
        ax2.set_ylabel("rotation error [deg]")
        ax1.set_title("error against ground truth")
    else:
        ts = (run.published_cov_time_usec - t0) / 1e6
        if len(ts):
            for k, (axis, colour) in enumerate(zip("NED", ("tab:blue", "tab:orange", "tab:green"), strict=True)):
                ax1.plot(ts, run.published_pos_std_m[:, k], color=colour, lw=0.9, label=f"sigma {axis}")
            ax2.plot(ts, run.reset_counters, "k-", lw=0.9, label="reset counter")
        ax1.set_ylabel("published position std [m]")
        ax2.set_ylabel("reset counter")
        from matplotlib.ticker import MaxNLocator

        ax2.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax1.set_title("no ground truth: published covariance over time")
    _shade_health(ax1, run)
    _shade_health(ax2, run)
    ax2.set_xlabel("time [s]")
    for a in (ax1, ax2):
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return _save(fig, path)


def _shade_health(ax: Any, run: RunData) -> None:
    for state, a, b, _ in health_intervals(run):
        if state in ("LOST", "DEGRADED"):
            ax.axvspan((a - run.t0_usec) / 1e6, (b - run.t0_usec) / 1e6, color=HEALTH_COLOURS[state], alpha=0.12,
                       lw=0)


def _figure_health(run: RunData, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 2.6))
    t0 = run.t0_usec
    seen: set[str] = set()
    for state, a, b, _ in health_intervals(run):
        colour = HEALTH_COLOURS.get(state, "#cccccc")
        ax.barh(0, (b - a) / 1e6, left=(a - t0) / 1e6, height=0.6, color=colour,
                label=None if state in seen else state.lower().replace("_", " "))
        seen.add(state)
    ax2 = ax.twinx()
    if run.health:
        ts = [(h.time_usec - t0) / 1e6 for h in run.health] + [(run.time_range_usec[1] - t0) / 1e6]
        q = [h.quality_percent for h in run.health] + [run.health[-1].quality_percent]
        ax2.step(ts, q, "k-", where="post", lw=1.0)
    ax2.set_ylim(0, 105)
    ax2.set_ylabel("quality [%]")
    ax.set_yticks([])
    ax.set_xlim(0, max((run.time_range_usec[1] - t0) / 1e6, 1e-3))
    ax.set_xlabel("time [s]")
    ax.set_title("localisation health", loc="right")
    if seen:
        ax.legend(fontsize=8, loc="lower left", ncol=5, bbox_to_anchor=(0.0, 1.02), frameon=False)
    else:
        ax.text(0.5, 0.5, "no health records", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    return _save(fig, path)


def _figure_latency(run: RunData, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    lat = np.array([k.latency_ms for k in run.keyframes], dtype=np.float64)
    lat = lat[np.isfinite(lat)]
    if len(lat):
        ax.hist(lat, bins=min(40, max(5, len(lat) // 2)), color="tab:blue", alpha=0.85)
        for q, style in ((50, "--"), (99, ":")):
            v = float(np.percentile(lat, q))
            ax.axvline(v, color="k", ls=style, lw=1.0, label=f"p{q} {v:.0f} ms")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no keyframes", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("frame-to-estimate latency [ms]")
    ax.set_ylabel("keyframes")
    ax.set_title("keyframe latency")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _figure_detections(run: RunData, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 3.5))
    kfs = run.keyframes
    if kfs:
        ts = np.array([(k.time_usec - run.t0_usec) / 1e6 for k in kfs])
        pts = np.array([k.counts.get("points", 0) for k in kfs])
        lines = np.array([k.counts.get("lines", 0) for k in kfs])
        w = 0.6 * float(np.median(np.diff(ts))) if len(ts) > 1 else 0.2
        ax.bar(ts, lines, width=w, color="tab:orange", label="line samples")
        ax.bar(ts, pts, width=w, bottom=lines, color="tab:blue", label="points")
        ax.axhline(int(run.config_section("health").get("min_correspondences", 6)), color="tab:red", ls="--",
                   lw=1.0, label="minimum for a good keyframe")
        ax.legend(fontsize=8, loc="upper right")
    else:
        ax.text(0.5, 0.5, "no keyframes", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("correspondences")
    ax.set_title("detections per keyframe")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _save(fig, path)


def _figure_gallery(run: RunData, path: Path, n: int = 4) -> Path | None:
    """A few keyframes (evenly spread) with their correspondences on the camera frame."""
    kfs = run.keyframes
    if not kfs:
        return None
    pick = sorted({kfs[int(round(i))].time_usec for i in np.linspace(0, len(kfs) - 1, min(n, len(kfs)))})
    want = set(pick)
    images: dict[int, ImageRecord] = {}
    ann: dict[int, AnnotationRecord] = {}
    for rec in iter_messages(run.path, [ls.TOPIC_CAMERA_IMAGE, ls.TOPIC_SEARCH_ANNOTATIONS]):
        if rec.time_usec in want:
            if isinstance(rec, ImageRecord) and rec.time_usec not in images:
                images[rec.time_usec] = rec
            elif isinstance(rec, AnnotationRecord):
                ann[rec.time_usec] = rec
    pick = [t for t in pick if t in images]
    if not pick:
        return None
    cam_w = run.config_section("camera").get("width_px")
    plt = _plt()
    cols = min(2, len(pick))
    rows = (len(pick) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6.0 * cols, 4.6 * rows), squeeze=False)
    by_time = {k.time_usec: k for k in kfs}
    for ax in axes.ravel():
        ax.axis("off")
    for ax, t in zip(axes.ravel(), pick, strict=False):
        rgb = images[t].decode_rgb()
        s = rgb.shape[1] / float(cam_w) if cam_w else 1.0
        ax.imshow(rgb)
        a = ann.get(t)
        if a is not None and len(a.measured_uv_px):
            pr, me = a.predicted_uv_px * s, a.measured_uv_px * s
            for p, q in zip(pr, me, strict=True):
                ax.plot([p[0], q[0]], [p[1], q[1]], color="yellow", lw=0.8)
            ax.scatter(pr[:, 0], pr[:, 1], s=8, color="#3399ff", label="predicted")
            ax.scatter(me[:, 0], me[:, 1], s=8, color="#22ff44", label="measured")
        k = by_time[t]
        ax.set_title(f"keyframe {k.index} at {(t - run.t0_usec) / 1e6:.1f} s: {k.counts.get('points', 0)} points, "
                     f"{k.counts.get('lines', 0)} line samples", fontsize=9)
    fig.tight_layout()
    return _save(fig, path, dpi=80)


_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.15em; margin-top: 1.6em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; font-size: 0.92em; } td, th { padding: 3px 10px; text-align: left; }
tr:nth-child(even) { background: #f5f5f5; } .num { text-align: right; font-variant-numeric: tabular-nums; }
img { max-width: 100%; } .muted { color: #777; font-size: 0.88em; }
"""


def _fmt(v: Any, spec: str = ".2f", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{format(v, spec)}{unit}"


def _html(summary: Mapping[str, Any], figures: Mapping[str, Path], titles: Mapping[str, str]) -> str:
    e = html.escape
    s = summary
    rows = [
        ("Turbine", e(str(s.get("turbine") or "n/a"))),
        ("Recorded by", e(str(s.get("app") or "n/a"))),
        ("Duration", _fmt(s.get("duration_s"), ".1f", " s")),
        ("Perception", e(str(s.get("perception") or "n/a"))),
        ("Keyframes", str(s.get("keyframes"))),
        ("Estimates published", f"{s.get('published_estimates')} at {_fmt(s.get('publish_rate_hz'), '.1f', ' Hz')}"),
        ("Re-initialisations (reset counter)", str(s.get("reset_counter_max"))),
        ("Keyframe latency p50 / p99", f"{_fmt(s['keyframe_latency_ms']['p50'], '.0f')} / "
                                       f"{_fmt(s['keyframe_latency_ms']['p99'], '.0f')} ms"),
        ("Correspondences per keyframe (mean / min)",
         f"{_fmt(s['correspondences_per_keyframe']['mean'], '.1f')} / "
         f"{_fmt(s['correspondences_per_keyframe']['min'], 'd')}"),
        ("Keyframes below the minimum", str(s["correspondences_per_keyframe"]["below_min"])),
    ]
    err = s.get("error_vs_groundtruth")
    if err:
        for name in ("telemetry", "telemetry_smoothed", "published", "optimised_keyframes"):
            st = err.get(name) or {}
            if not st.get("n"):
                continue
            label = _ROW_NAMES.get(name, name.replace("_", " "))
            rows.append((f"Error vs ground truth, {label} (RMSE / max)",
                         f"{_fmt(st.get('position_rmse_m'), '.3f')} / {_fmt(st.get('position_max_m'), '.3f')} m, "
                         f"{_fmt(st.get('rotation_rmse_deg'), '.2f')} deg RMSE"))
    else:
        ps = s.get("published_position_std_m") or {}
        rows.append(("Published position std (median / p95)",
                     f"{_fmt(ps.get('median'), '.3f')} / {_fmt(ps.get('p95'), '.3f')} m"))
    hs = s.get("health_seconds") or {}
    rows.append(("Time per health state", ", ".join(f"{k.lower().replace('_', ' ')} {v:.1f} s"
                                                    for k, v in hs.items()) or "n/a"))
    table = "\n".join(f"<tr><td>{k}</td><td class='num'>{v}</td></tr>" for k, v in rows)
    events = "\n".join(
        f"<tr><td class='num'>{ev['t_s']:.2f} s</td><td>{e(str(ev['state']))}</td>"
        f"<td class='num'>{_fmt(ev['quality_percent'], '.0f')} %</td><td>{e(str(ev['reason']))}</td></tr>"
        for ev in s.get("health_events", [])
    ) or "<tr><td colspan='4'>none recorded</td></tr>"
    sections = []
    for key, p in figures.items():
        data = base64.b64encode(p.read_bytes()).decode("ascii")
        sections.append(f"<h2>{e(titles.get(key, key))}</h2>\n<img alt='{e(key)}' src='data:image/png;base64,{data}'>"
                        f"\n<p class='muted'>also saved as {e(p.name)}</p>")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>turbine-loc inspection report</title>
<style>{_CSS}</style></head><body>
<h1>Inspection flight report</h1>
<p class="muted">{e(str(s.get('log')))}</p>
<h2>Summary</h2>
<table>{table}</table>
<h2>Health events</h2>
<table><tr><th>time</th><th>state</th><th>quality</th><th>reason</th></tr>{events}</table>
{''.join(sections)}
<p class="muted">Times are seconds since the start of the log. Positions in the autopilot's local NED frame
(plotted east / north / up). Generated by turbine-loc <code>companion report</code>.</p>
</body></html>
"""


_TITLES = {
    "path3d": "Flight path around the turbine",
    "error": "Error over time",
    "health": "Health timeline",
    "latency": "Keyframe latency",
    "detections": "Detections per keyframe",
    "keyframes": "Keyframes with their correspondences",
}


def write_report(log_path: str | os.PathLike[str], out_dir: str | os.PathLike[str]) -> ReportResult:
    """Write ``report.html``, ``summary.json`` and the figures (PNG) for one session into ``out_dir``."""
    run = load_run(log_path)
    d = Path(out_dir)
    _mkdir(d)
    figs: dict[str, Path] = {
        "path3d": _figure_path3d(run, d / "path3d.png"),
        "error": _figure_error(run, d / ("error.png" if len(run.groundtruth) else "covariance.png")),
        "health": _figure_health(run, d / "health.png"),
        "latency": _figure_latency(run, d / "latency.png"),
        "detections": _figure_detections(run, d / "detections.png"),
    }
    gallery = _figure_gallery(run, d / "keyframes.png")
    if gallery is not None:
        figs["keyframes"] = gallery
    titles = dict(_TITLES)
    if not len(run.groundtruth):
        titles["error"] = "Published covariance over time (no ground truth in this log)"
    summary = summarise(run)
    summary["figures"] = {k: p.name for k, p in figs.items()}
    sj, hp = d / "summary.json", d / "report.html"
    try:
        sj.write_text(json.dumps(summary, indent=2))
        hp.write_text(_html(summary, figs, titles), encoding="utf-8")
    except OSError as exc:
        raise LogError(f"{d}: cannot write the report: {exc.strerror}") from None
    return ReportResult(out_dir=d, html=hp, summary_json=sj, figures=figs, summary=summary)


__all__ = [
    "Comparison", "ErrorSeries", "KeyframePair", "ReportResult", "RunData", "RunMetrics", "Track", "compare_runs",
    "error_series", "load_run", "match_times", "publish_rate_hz", "run_metrics", "summarise", "write_comparison",
    "write_report",
]
