"""TUM trajectory export of a session, for ``evo_ape`` / ``evo_rpe``.

TUM format: one pose per line, ``timestamp_s tx ty tz qx qy qz qw`` (note: quaternion x, y, z, w —
scalar LAST, unlike our ``q_wxyz``), space separated, ``#`` comments. Poses are ``T_world_body``
in the autopilot's local NED frame (metres), timestamps the autopilot clock in seconds.

Files written by :func:`export_tum` (a file only when its source is in the log):

* ``groundtruth.tum`` — ``/pose/groundtruth`` (SITL only)
* ``telemetry.tum``  — ``/pose/telemetry`` (the autopilot's own GPS/IMU estimate)
* ``estimate.tum``   — ``/pose/published`` (the poses sent to the autopilot), or, if that topic is
  absent, the ``/mavlink/estimate_sent`` records (position + roll/pitch/yaw)
* ``optimised.tum``  — ``/pose/optimised`` (the pose graph's keyframe poses when they were made)

Example: ``evo_ape tum groundtruth.tum estimate.tum -a`` (or without ``-a``: both are in NED).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.frames import Pose
from companion.errors import LogError, ValidationError
from companion.io import log_schema as ls
from companion.io.mcap_read import Session, read_session


@dataclass(frozen=True)
class Trajectory:
    """Timestamps (N,) int64 microseconds, strictly increasing, and the matching ``T_world_body``."""

    name: str
    times_usec: NDArray[np.int64]
    poses: tuple[Pose, ...]


@dataclass(frozen=True)
class TumExportResult:
    out_dir: Path
    files: Mapping[str, Path]  # trajectory name -> file
    counts: Mapping[str, int]  # trajectory name -> poses written


def make_trajectory(name: str, times_usec: ArrayLike, poses: Sequence[Pose]) -> Trajectory:
    """Sort by time and keep the last pose of repeated timestamps (evo needs increasing stamps)."""
    t = np.asarray(times_usec, dtype=np.int64).reshape(-1)
    if len(t) != len(poses):
        raise ValidationError(f"{name}: {len(t)} timestamps for {len(poses)} poses")
    order = np.argsort(t, kind="stable")
    t_sorted = t[order]
    keep = np.ones(len(t_sorted), dtype=bool)
    keep[:-1] = t_sorted[1:] != t_sorted[:-1]  # last of each run of equal stamps
    idx = order[keep]
    return Trajectory(name, t[idx], tuple(poses[int(i)] for i in idx))


def tum_lines(traj: Trajectory) -> list[str]:
    """The TUM text lines (no newline) of a trajectory."""
    out = []
    for t_us, T in zip(traj.times_usec, traj.poses, strict=True):
        w, x, y, z = (float(v) for v in T.q_wxyz)
        tx, ty, tz = (float(v) for v in T.t)
        out.append(f"{int(t_us) // 1_000_000}.{int(t_us) % 1_000_000:06d} {tx:.6f} {ty:.6f} {tz:.6f} "
                   f"{x:.9f} {y:.9f} {z:.9f} {w:.9f}")
    return out


def write_tum(path: str | os.PathLike[str], traj: Trajectory) -> int:
    """Write one TUM file (with a ``#`` header line); returns the number of poses."""
    p = Path(path)
    text = f"# {traj.name}: timestamp_s tx ty tz qx qy qz qw (T_world_body, local NED, m)\n"
    text += "".join(line + "\n" for line in tum_lines(traj))
    try:
        p.write_text(text, encoding="ascii")
    except OSError as exc:
        raise LogError(f"{p}: cannot write: {exc.strerror}") from None
    return len(traj.poses)


def session_trajectories(session: Session) -> dict[str, Trajectory]:
    """Trajectories of a :class:`~companion.io.mcap_read.Session`, by TUM file stem (see module doc)."""
    out: dict[str, Trajectory] = {}
    sources = {
        "groundtruth": ls.TOPIC_POSE_GROUNDTRUTH,
        "telemetry": ls.TOPIC_POSE_TELEMETRY,
        "estimate": ls.TOPIC_POSE_PUBLISHED,
        "optimised": ls.TOPIC_POSE_OPTIMISED,
    }
    for name, topic in sources.items():
        t, poses = session.pose_track(topic)
        if len(t):
            out[name] = make_trajectory(name, t, poses)
    if "estimate" not in out and session.estimates_sent:
        recs = [r for r in session.estimates_sent if np.all(np.isfinite(r.pos_ned_m)) and
                np.all(np.isfinite(r.rpy_rad))]
        if recs:
            out["estimate"] = make_trajectory("estimate", [r.time_usec for r in recs],
                                              [r.T_world_body for r in recs])
    return dict(sorted(out.items(), key=lambda kv: list(sources).index(kv[0])))


def export_tum(log_path: str | os.PathLike[str], out_dir: str | os.PathLike[str]) -> TumExportResult:
    """Write ``groundtruth.tum`` / ``telemetry.tum`` / ``estimate.tum`` / ``optimised.tum`` of a session
    log into ``out_dir`` (created); LogError if the log holds no trajectory at all."""
    topics = [ls.TOPIC_POSE_GROUNDTRUTH, ls.TOPIC_POSE_TELEMETRY, ls.TOPIC_POSE_PUBLISHED,
              ls.TOPIC_POSE_OPTIMISED, ls.TOPIC_ESTIMATE_SENT]
    session = read_session(log_path, topics=topics)
    trajs = session_trajectories(session)
    if not trajs:
        raise LogError(f"{log_path}: no pose topics to export ({', '.join(topics)})")
    d = Path(out_dir)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"{d}: cannot create directory: {exc.strerror}") from None
    files: dict[str, Path] = {}
    counts: dict[str, int] = {}
    for name, traj in trajs.items():
        files[name] = d / f"{name}.tum"
        counts[name] = write_tum(files[name], traj)
    return TumExportResult(out_dir=d, files=files, counts=counts)
