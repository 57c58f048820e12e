"""Scoring a flight: absolute pose error (APE) of telemetry and estimate against the ground truth.

Translation APE is computed with ``evo`` (``evo.core.metrics.APE`` on ``PoseTrajectory3D``; rotation APE with
the same definition in vectorised numpy, as evo's is slow) **without alignment**: all
three trajectories are ``T_world_body`` in the same autopilot local NED frame, so an SE(3)/Sim(3) alignment
would hide exactly the drift we measure. For each scored pose the ground truth is taken at that pose's own
timestamp (the ground-truth flight is a pure function of time; a recorded ground truth is interpolated, slerp
and lerp). Translation APE is the position error in metres; rotation APE the angle of
``R_gt^T R_est`` in degrees.

TUM files (``timestamp_s tx ty tz qx qy qz qw``) use :mod:`companion.io.tum` (:func:`write_tum`), the same
writer as ``companion export``; :func:`read_tum` reads them back.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

from companion.core.frames import FloatArray, Pose, euler_rpy_from_rotation, wrap_angle_rad
from companion.errors import DataError, ValidationError
from companion.io import tum
from companion.io.tum import make_trajectory, write_tum
from sitl.flight import Trajectory as Flight
from sitl.flight import TrajectorySamples
from sitl.scenario import Goals

log = logging.getLogger(__name__)

__all__ = [
    "ApeSeries",
    "GoalCheck",
    "PairedMetric",
    "Score",
    "ape_series",
    "check_goals",
    "covariance_consistency",
    "groundtruth_at",
    "plot_flight",
    "read_tum",
    "rotation_error_deg",
    "score",
    "stamped_from_samples",
    "write_tum",
]

Stamped = tum.Trajectory


@dataclass(frozen=True)
class PairedMetric:
    """One metric for the GPS/IMU telemetry alone and for the vision estimate (None: nothing to score)."""

    telemetry: float | None
    estimate: float | None


@dataclass(frozen=True)
class ApeSeries:
    """Per-pose errors: ``time_usec`` (N,), ``translation_m`` (N,), ``rotation_deg`` (N,)."""

    time_usec: NDArray[np.int64]
    translation_m: FloatArray
    rotation_deg: FloatArray

    def rmse(self) -> tuple[float | None, float | None]:
        if len(self.time_usec) == 0:
            return None, None
        return float(np.sqrt(np.mean(self.translation_m**2))), float(np.sqrt(np.mean(self.rotation_deg**2)))


@dataclass(frozen=True)
class Score:
    """The accuracy part of ``report.json`` (see :meth:`to_report`)."""

    ape_translation_rmse_m: PairedMetric
    ape_rotation_rmse_deg: PairedMetric
    translation_improvement: float | None  # telemetry RMSE / estimate RMSE
    telemetry_poses: int
    estimate_poses: int
    method: str = "evo APE, no alignment, ground truth at each pose's timestamp"

    def to_report(self) -> dict[str, Any]:
        """JSON-ready dict: ``{"ape_translation_rmse_m": {"telemetry": .., "estimate": ..}, ...}``."""
        return asdict(self)


@dataclass(frozen=True)
class GoalCheck:
    """One pass/fail goal: the measured value, the limit, and whether it passed (None value: not measured)."""

    name: str
    value: float | None
    limit: float
    passed: bool


# ---- trajectories ---------------------------------------------------------------------------------
def stamped_from_samples(name: str, samples: TrajectorySamples) -> Stamped:
    """A TUM trajectory (``T_world_body``) of flight or telemetry samples."""
    poses = [Pose.from_quat_wxyz(q, p) for q, p in zip(samples.q_wxyz, samples.pos_ned_m, strict=True)]
    return make_trajectory(name, samples.time_usec, poses)


def _arrays(traj: Stamped) -> tuple[NDArray[np.int64], FloatArray, FloatArray]:
    """(time_usec (N,), t (N, 3), R (N, 3, 3))."""
    if not traj.poses:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3))
    return (
        np.asarray(traj.times_usec, dtype=np.int64),
        np.stack([p.t for p in traj.poses]),
        np.stack([p.R for p in traj.poses]),
    )


def groundtruth_at(gt: Flight | Stamped, time_usec: ArrayLike) -> tuple[NDArray[np.bool_], FloatArray, FloatArray]:
    """Ground truth at the given times: ``(valid (N,), t (N, 3), R (N, 3, 3))``.

    A :class:`sitl.flight.Trajectory` is evaluated exactly (valid within the flight); a recorded trajectory is
    interpolated (slerp/lerp; valid within its time range).
    """
    tq = np.asarray(time_usec, dtype=np.int64).reshape(-1)
    if isinstance(gt, Flight):
        s = gt.sample(tq)
        R = Rotation.from_quat(s.q_wxyz[:, [1, 2, 3, 0]]).as_matrix()
        return (tq >= 0) & (tq <= gt.duration_usec), s.pos_ned_m, R
    tg, pg, Rg = _arrays(gt)
    if len(tg) < 2:
        raise ValidationError(f"ground truth {gt.name!r} needs at least 2 poses, has {len(tg)}")
    valid = (tq >= tg[0]) & (tq <= tg[-1])
    tc = np.clip(tq, tg[0], tg[-1]).astype(np.float64)
    pos = np.stack([np.interp(tc, tg.astype(np.float64), pg[:, k]) for k in range(3)], axis=1)
    R = Slerp(tg.astype(np.float64), Rotation.from_matrix(Rg))(tc).as_matrix()
    return valid, pos, R


def ape_series(gt: Flight | Stamped, traj: Stamped) -> ApeSeries:
    """Per-pose APE (no alignment) of ``traj`` against the ground truth at ``traj``'s own timestamps.

    Poses outside the ground truth's time range are left out. Uses ``evo``'s APE on the matched pairs.
    """
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    t, p, R = _arrays(traj)
    if len(t) == 0:
        return ApeSeries(t, np.zeros(0), np.zeros(0))
    valid, pg, Rg = groundtruth_at(gt, t)
    t, p, R, pg, Rg = t[valid], p[valid], R[valid], pg[valid], Rg[valid]
    if len(t) == 0:
        return ApeSeries(t, np.zeros(0), np.zeros(0))
    stamps = t.astype(np.float64) / 1e6

    def se3(Rs: FloatArray, ts: FloatArray) -> list[FloatArray]:
        out = []
        for Ri, ti in zip(Rs, ts, strict=True):
            M = np.eye(4)
            M[:3, :3], M[:3, 3] = Ri, ti
            out.append(M)
        return out

    ref = PoseTrajectory3D(poses_se3=se3(Rg, pg), timestamps=stamps)
    est = PoseTrajectory3D(poses_se3=se3(R, p), timestamps=stamps)
    ape_t = metrics.APE(metrics.PoseRelation.translation_part)
    ape_t.process_data((ref, est))
    return ApeSeries(t, np.asarray(ape_t.error, dtype=np.float64), rotation_error_deg(Rg, R))


def rotation_error_deg(R_ref: FloatArray, R_est: FloatArray) -> FloatArray:
    """Angle of ``R_ref^T R_est`` per pose, degrees, (N,) from (N, 3, 3) each.

    The same quantity as evo's ``APE(PoseRelation.rotation_angle_deg)`` (checked in the tests), vectorised:
    evo takes ~1 ms per pose for it.
    """
    rel = Rotation.from_matrix(np.einsum("nji,njk->nik", R_ref, R_est))
    return np.degrees(rel.magnitude())


def score(gt: Flight | Stamped, telemetry: Stamped, estimate: Stamped) -> Score:
    """APE translation/rotation RMSE of the telemetry and of the estimate against the ground truth."""
    tel, est = ape_series(gt, telemetry), ape_series(gt, estimate)
    (tt, tr), (et, er) = tel.rmse(), est.rmse()
    improvement = None if tt is None or et is None or et <= 0.0 else tt / et
    sc = Score(PairedMetric(tt, et), PairedMetric(tr, er), improvement, len(tel.time_usec), len(est.time_usec))
    log.info("APE translation RMSE: telemetry %s m, estimate %s m", _fmt(tt), _fmt(et))
    return sc


#: chi-square 95 % quantiles for 3 (position) and 1 (yaw) degrees of freedom.
_CHI2_95 = {3: 7.8147, 1: 3.8415}
#: ... and the 3-sigma ones (probability 0.9973)
_CHI2_3SIGMA = {3: 14.156, 1: 9.0}


def covariance_consistency(
    gt: Flight, time_usec: Sequence[int], T_world_body: Sequence[Pose], covariance_6x6: Sequence[FloatArray | None]
) -> dict[str, float | int | None]:
    """Does the covariance sent with each estimate cover its actual error? (NEES against the ground truth).

    ``covariance_6x6``: x, y, z (m^2), roll, pitch, yaw (rad^2), as the autopilot received it (None: unknown).
    Returns the mean normalised estimation error squared of the position (consistent: 3) and of the yaw
    (consistent: 1), the fraction of estimates beyond their chi-square 95 % bound (consistent: 0.05) and the
    median position sigma sent (m, per axis). An autopilot weighs the estimate by this covariance, so a mean
    NEES far above its degrees of freedom means it trusts the estimate more than it deserves.
    """
    nees_p: list[float] = []
    nees_y: list[float] = []
    sig: list[float] = []
    for t, T, C in zip(time_usec, T_world_body, covariance_6x6, strict=True):
        if C is None or not np.all(np.isfinite(C)):
            continue
        G = gt.pose_at(int(t))
        d = T.t - G.t
        dyaw = float(euler_rpy_from_rotation(T.R)[2] - euler_rpy_from_rotation(G.R)[2])
        dyaw = wrap_angle_rad(dyaw)  # yaw error (rad), as the covariance has it
        try:
            nees_p.append(float(d @ np.linalg.solve(C[:3, :3], d)))
        except np.linalg.LinAlgError:
            continue
        nees_y.append(dyaw**2 / float(C[5, 5]) if C[5, 5] > 0.0 else math.inf)
        sig.append(math.sqrt(float(np.trace(C[:3, :3])) / 3.0))
    if not nees_p:
        return {"n": 0, "position_nees_mean": None, "position_beyond_95": None, "yaw_nees_mean": None,
                "yaw_beyond_95": None, "position_sigma_median_m": None, "beyond_3sigma": None}
    p, y = np.array(nees_p), np.array(nees_y)
    return {
        "n": len(p),
        "position_nees_mean": float(p.mean()),
        "position_beyond_95": float(np.mean(p > _CHI2_95[3])),
        "yaw_nees_mean": float(y.mean()),
        "yaw_beyond_95": float(np.mean(y > _CHI2_95[1])),
        "position_sigma_median_m": float(np.median(sig)),
        # estimates whose position or yaw error lies beyond 3 sigma of the covariance sent (consistent: 0.27 %)
        "beyond_3sigma": int(np.sum((p > _CHI2_3SIGMA[3]) | (y > _CHI2_3SIGMA[1]))),
    }


def autopilot_accuracy(gt: Flight | Stamped, autopilot: Stamped) -> dict[str, float | None]:
    """Closed loop: how far the autopilot's own (fused) pose is from the truth: APE RMSE (translation m, rotation
    deg), the largest horizontal error (m) and that largest error after the first 10 s (the start of fusion)."""
    a = ape_series(gt, autopilot)
    tr, rr = a.rmse()
    if len(a.time_usec) == 0:
        return {"ape_translation_rmse_m": None, "ape_rotation_rmse_deg": None, "horizontal_max_m": None,
                "horizontal_max_after_10s_m": None}
    _, p, _ = _arrays(autopilot)
    valid, pg, _ = groundtruth_at(gt, _arrays(autopilot)[0])
    h = np.linalg.norm(p[valid][:, :2] - pg[valid][:, :2], axis=1)
    late = a.time_usec >= a.time_usec[0] + 10_000_000
    return {"ape_translation_rmse_m": tr, "ape_rotation_rmse_deg": rr, "horizontal_max_m": float(h.max()),
            "horizontal_max_after_10s_m": float(h[late].max()) if late.any() else None}


def check_goals(
    goals: Goals,
    sc: Score,
    publish_rate_hz: float | None = None,
    configured_rate_hz: float | None = None,
    keyframe_latency_p99_ms: float | None = None,
) -> list[GoalCheck]:
    """Judge a run against the scenario's goals (a goal with no measured value fails)."""
    checks: list[GoalCheck] = []

    def add(name: str, value: float | None, limit: float | None, smaller_is_better: bool = True) -> None:
        if limit is None:
            return
        ok = value is not None and math.isfinite(value) and (value <= limit if smaller_is_better else value >= limit)
        checks.append(GoalCheck(name, value, limit, bool(ok)))

    add("estimate_translation_rmse_m", sc.ape_translation_rmse_m.estimate, goals.estimate_translation_rmse_m)
    add("estimate_rotation_rmse_deg", sc.ape_rotation_rmse_deg.estimate, goals.estimate_rotation_rmse_deg)
    add("improvement_factor", sc.translation_improvement, goals.min_improvement_factor, smaller_is_better=False)
    if goals.publish_rate_tolerance is not None and configured_rate_hz:
        dev = None if publish_rate_hz is None else abs(publish_rate_hz - configured_rate_hz) / configured_rate_hz
        add("publish_rate_deviation", dev, goals.publish_rate_tolerance)
    add("keyframe_latency_p99_ms", keyframe_latency_p99_ms, goals.keyframe_latency_p99_ms)
    return checks


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


# ---- TUM ------------------------------------------------------------------------------------------
def read_tum(path: str | os.PathLike[str], name: str | None = None) -> Stamped:
    """Read a TUM file (``timestamp_s tx ty tz qx qy qz qw``; ``#`` comments) as ``T_world_body`` poses."""
    p = Path(path)
    try:
        lines = p.read_text(encoding="ascii").splitlines()
    except FileNotFoundError:
        raise DataError(f"{p}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{p}: cannot read: {exc}") from None
    times: list[int] = []
    poses: list[Pose] = []
    for i, line in enumerate(lines, 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        try:
            vals = [float(x) for x in parts]
            if len(vals) != 8:
                raise ValueError(f"expected 8 values, got {len(vals)}")
            t_us = int(round(Decimal(parts[0]) * 1_000_000))  # exact for the 6 decimals we write
            poses.append(Pose.from_quat_wxyz([vals[7], vals[4], vals[5], vals[6]], vals[1:4]))
            times.append(t_us)
        except (ValueError, ArithmeticError, ValidationError) as exc:
            raise DataError(f"{p}:{i}: bad TUM line: {exc}") from None
    return make_trajectory(name or p.stem, times, poses)


# ---- plot -----------------------------------------------------------------------------------------
def plot_flight(
    path: str | os.PathLike[str],
    gt: Flight | Stamped,
    telemetry: Stamped,
    estimate: Stamped,
    title: str = "",
    gaps_s: Sequence[tuple[float, float]] = (),
) -> Path:
    """PNG with the three paths in 3D (north, east, up) and the translation/rotation APE over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if isinstance(gt, Flight):
        tg = np.arange(0, gt.duration_usec + 1, 100_000, dtype=np.int64)
        pg = gt.sample(tg).pos_ned_m
    else:
        _, pg, _ = _arrays(gt)
    _, pt, _ = _arrays(telemetry)
    _, pe, _ = _arrays(estimate)
    tel, est = ape_series(gt, telemetry), ape_series(gt, estimate)

    fig = plt.figure(figsize=(13, 5.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    for pts, label, style in ((pg, "ground truth", "k-"), (pt, "telemetry (GPS/IMU)", "r-"), (pe, "estimate", "g-")):
        if len(pts):
            ax.plot(pts[:, 1], pts[:, 0], -pts[:, 2], style, lw=1.0, label=label)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("up [m]")
    ax.legend(loc="upper left", fontsize=8)
    ax1 = fig.add_subplot(2, 2, 2)
    ax2 = fig.add_subplot(2, 2, 4, sharex=ax1)
    for series, label, c in ((tel, "telemetry", "r"), (est, "estimate", "g")):
        if len(series.time_usec):
            ts = series.time_usec / 1e6
            ax1.plot(ts, series.translation_m, c, lw=0.8, label=label)
            ax2.plot(ts, series.rotation_deg, c, lw=0.8, label=label)
    for a, b in gaps_s:
        for axis in (ax1, ax2):
            axis.axvspan(a, b, color="0.85", zorder=0)
    ax1.set_ylabel("translation APE [m]")
    ax2.set_ylabel("rotation APE [deg]")
    ax2.set_xlabel("time [s]")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
