"""TUM trajectory export of a session, for ``evo_ape`` / ``evo_rpe``.

TUM format: one pose per line, ``timestamp_s tx ty tz qx qy qz qw`` (note: quaternion x, y, z, w —
scalar LAST, unlike our ``q_wxyz``), space separated, ``#`` comments. Poses are ``T_world_body``
in the autopilot's local NED frame (metres), timestamps the autopilot clock in seconds.

Time base: seconds since the session's ``time_origin_usec`` (its ``turbine_loc`` metadata; ``sitl fly
--offline`` records 0, the flight's start, so the files are in the time base of ``report.json`` and of
``sitl fly``'s own TUM files); ``companion export --time-origin-usec`` overrides it (e.g. a live ``sitl fly``'s
``session_time_origin_usec`` from report.json); otherwise the session clock itself.

Files written by :func:`export_tum` (a file only when its source is in the log):

* ``groundtruth.tum`` — ``/pose/groundtruth`` (SITL only)
* ``telemetry.tum``  — the GPS/IMU baseline the run scored: ``/pose/telemetry/raw`` (the autopilot's pose as it
  sent it; SITL offline), else ``/pose/telemetry``
* ``telemetry_smoothed.tum`` — ``/pose/telemetry`` (the app's smoothed telemetry, at publish ticks) when
  ``telemetry.tum`` is the raw one
* ``estimate.tum``   — ``/pose/received`` (live ``sitl fly``'s ``truth.mcap``: the estimates as the autopilot
  received them, at their arrival times, as report.json scores them), else ``/pose/published`` (the poses sent to
  the autopilot), else the ``/mavlink/estimate_sent`` records (position + roll/pitch/yaw)
* ``optimised.tum``  — ``/pose/optimised`` (the pose graph's keyframe poses when they were made)
* ``groundtruth_at_<name>.tum`` — the ground truth at each pose's own time of ``<name>.tum`` (lerp/slerp
  between the logged ground truth; poses farther than 0.5 s from ground truth are left out of both files): the
  association ``sitl fly`` and ``companion report`` score with. ``evo_ape`` pairs poses by nearest time
  (``--t_max_diff`` 10 ms), which on a 30 Hz grid against 15 Hz ground truth pairs other times and reports other
  numbers; with these files it pairs every pose with the truth at the same time.

Example: ``evo_ape tum groundtruth_at_estimate.tum estimate.tum`` (no alignment: both are in the same NED frame,
and an alignment would hide the drift we measure); ``--pose_relation angle_deg`` for the rotation.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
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
    time_origin_usec: int = 0
    #: scored trajectory name -> the ``evo_ape`` commands (translation, rotation) that score it
    evo_commands: Mapping[str, tuple[str, str]] = field(default_factory=dict)


#: Ground truth is interpolated across gaps up to this long (the same bound as ``companion report``).
GT_MAX_GAP_USEC = 500_000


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


def tum_lines(traj: Trajectory, time_origin_usec: int = 0) -> list[str]:
    """The TUM text lines (no newline) of a trajectory, stamps in seconds since ``time_origin_usec``."""
    out = []
    for t_abs, T in zip(traj.times_usec, traj.poses, strict=True):
        t_us = int(t_abs) - int(time_origin_usec)
        sign = "-" if t_us < 0 else ""
        t_us = abs(t_us)
        w, x, y, z = (float(v) for v in T.q_wxyz)
        tx, ty, tz = (float(v) for v in T.t)
        out.append(f"{sign}{t_us // 1_000_000}.{t_us % 1_000_000:06d} {tx:.6f} {ty:.6f} {tz:.6f} "
                   f"{x:.9f} {y:.9f} {z:.9f} {w:.9f}")
    return out


def write_tum(path: str | os.PathLike[str], traj: Trajectory, time_origin_usec: int = 0) -> int:
    """Write one TUM file (with a ``#`` header line); returns the number of poses."""
    p = Path(path)
    text = f"# {traj.name}: timestamp_s tx ty tz qx qy qz qw (T_world_body, local NED, m)\n"
    text += "".join(line + "\n" for line in tum_lines(traj, time_origin_usec))
    try:
        p.write_text(text, encoding="ascii")
    except OSError as exc:
        raise LogError(f"{p}: cannot write: {exc.strerror}") from None
    return len(traj.poses)


def session_trajectories(session: Session) -> dict[str, Trajectory]:
    """Trajectories of a :class:`~companion.io.mcap_read.Session`, by TUM file stem (see module doc)."""
    out: dict[str, Trajectory] = {}
    raw = bool(session.poses.get(ls.TOPIC_POSE_TELEMETRY_RAW))
    received = bool(session.poses.get(ls.TOPIC_POSE_RECEIVED))
    sources = {
        "groundtruth": ls.TOPIC_POSE_GROUNDTRUTH,
        "telemetry": ls.TOPIC_POSE_TELEMETRY_RAW if raw else ls.TOPIC_POSE_TELEMETRY,
        "telemetry_smoothed": ls.TOPIC_POSE_TELEMETRY if raw else "",
        "estimate": ls.TOPIC_POSE_RECEIVED if received else ls.TOPIC_POSE_PUBLISHED,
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


def groundtruth_at(gt: Trajectory, times_usec: ArrayLike, max_gap_usec: int = GT_MAX_GAP_USEC) -> Trajectory:
    """The ground truth at ``times_usec`` (lerp / slerp between its two neighbours, or its own pose at an equal
    stamp); times outside its span or inside a gap longer than ``max_gap_usec`` are left out."""
    from scipy.spatial.transform import Rotation, Slerp

    tq = np.asarray(times_usec, dtype=np.int64).reshape(-1)
    tg = np.asarray(gt.times_usec, dtype=np.int64)
    name = f"groundtruth_at_{len(tq)}"
    if len(tg) == 0 or len(tq) == 0:
        return Trajectory(name, np.zeros(0, np.int64), ())
    if len(tg) == 1:
        keep = tq == tg[0]
        return Trajectory(name, tq[keep], tuple(gt.poses[0] for _ in range(int(keep.sum()))))
    i1 = np.clip(np.searchsorted(tg, tq, side="left"), 1, len(tg) - 1)
    t0, t1 = tg[i1 - 1], tg[i1]
    keep = (tq == t0) | (tq == t1) | ((tq > t0) & (tq < t1) & (t1 - t0 <= max_gap_usec))
    tk = tq[keep]
    P = np.stack([p.t for p in gt.poses])
    pos = np.stack([np.interp(tk.astype(np.float64), tg.astype(np.float64), P[:, k]) for k in range(3)], axis=1)
    R = Slerp(tg.astype(np.float64), Rotation.from_matrix(np.stack([p.R for p in gt.poses])))(tk.astype(np.float64))
    Rm = R.as_matrix()
    return Trajectory(name, tk, tuple(Pose(Rm[k], pos[k]) for k in range(len(tk))))


#: The trajectories scored against ground truth (by ``sitl fly`` and ``companion report``).
SCORED = ("telemetry", "telemetry_smoothed", "estimate")


def _merged(paths: Sequence[str | os.PathLike[str]], topics: Sequence[str]) -> tuple[Session, int | None]:
    """One :class:`Session` of the pose topics of several files (a session and the files beside it, on one clock;
    a topic in a later file replaces the same topic of the earlier ones), and the first ``time_origin_usec`` their
    metadata records (None: none does)."""
    poses: dict[str, list[ls.PoseRecord]] = {}
    sent: list[ls.EstimateSentRecord] = []
    origin: int | None = None
    for p in paths:
        s = read_session(p, topics=topics)
        for topic, recs in s.poses.items():  # a later file's topic replaces an earlier one's (truth.mcap's truth)
            poses[topic] = list(recs)
        sent.extend(s.estimates_sent)
        meta = s.metadata.get(ls.SESSION_METADATA_NAME, {}).get(ls.META_TIME_ORIGIN_USEC)
        if origin is None and meta is not None:
            try:
                origin = int(meta)
            except ValueError:
                raise LogError(f"{p}: metadata {ls.META_TIME_ORIGIN_USEC} is not an integer: {meta!r}") from None
    merged = Session(path=str(paths[0]), poses={k: tuple(v) for k, v in poses.items()}, estimates_sent=tuple(sent))
    return merged, origin


def export_tum(
    log_path: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    time_origin_usec: int | None = None,
) -> TumExportResult:
    """Write the TUM files of a session log (module docstring) into ``out_dir`` (created), stamped in seconds since
    ``time_origin_usec`` (None: the session's own ``time_origin_usec`` metadata, else 0); LogError if the log holds
    no trajectory at all. ``log_path`` may list several files on one clock (a live ``sitl fly``'s ``session.mcap``
    and ``truth.mcap``): their pose topics are merged, and ``/pose/received`` (the estimates as the autopilot got
    them) is the estimate when present, as report.json scores it."""
    topics = [ls.TOPIC_POSE_GROUNDTRUTH, ls.TOPIC_POSE_TELEMETRY, ls.TOPIC_POSE_TELEMETRY_RAW, ls.TOPIC_POSE_PUBLISHED,
              ls.TOPIC_POSE_RECEIVED, ls.TOPIC_POSE_OPTIMISED, ls.TOPIC_ESTIMATE_SENT]
    paths = [log_path] if isinstance(log_path, str | os.PathLike) else list(log_path)
    if not paths:
        raise LogError("export: no session log given")
    session, origin = _merged(paths, topics)
    if time_origin_usec is None:
        time_origin_usec = 0 if origin is None else origin
    trajs = session_trajectories(session)
    gt = trajs.get("groundtruth")
    if gt is not None:
        for name in SCORED:
            if name in trajs:
                g = groundtruth_at(gt, trajs[name].times_usec)
                trajs[f"groundtruth_at_{name}"] = Trajectory(f"groundtruth_at_{name}", g.times_usec, g.poses)
    if not trajs:
        raise LogError(f"{paths[0]}: no pose topics to export ({', '.join(topics)})")
    d = Path(out_dir)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"{d}: cannot create directory: {exc.strerror}") from None
    files: dict[str, Path] = {}
    counts: dict[str, int] = {}
    for name, traj in trajs.items():
        files[name] = d / f"{name}.tum"
        counts[name] = write_tum(files[name], traj, time_origin_usec)
    cmds = {
        name: (f"evo_ape tum {files['groundtruth_at_' + name]} {files[name]}",
               f"evo_ape tum {files['groundtruth_at_' + name]} {files[name]} --pose_relation angle_deg")
        for name in SCORED if f"groundtruth_at_{name}" in files
    }
    return TumExportResult(out_dir=d, files=files, counts=counts, time_origin_usec=time_origin_usec,
                           evo_commands=cmds)
