"""The session MCAP of an offline flight (``sitl fly --offline``): the same channels as ``companion run`` records,
plus what only the simulator knows.

The companion's channels come from the same helpers as the live app (:mod:`companion.app.session_log`), so a
session opens against the shipped Foxglove layout whichever way it was flown. The session clock is the flight
time (microseconds since the flight's start, the time base of ``report.json`` and the TUM files), and
``time_origin_usec`` is 0: ``companion export`` of this session writes exactly the trajectories the run scored.

SITL only (truth never reaches the companion's estimator; it is only logged):

* ``/pose/groundtruth`` (the truth report.json scores against: :meth:`sitl.scenario.Scenario.scoring_trajectory`,
  the flight relative to the surveyed turbine) and ``/pose/telemetry/raw`` (the autopilot's pose before the
  companion smooths it) at every publish tick, the same grid the report scores;
* ``/error/estimate`` (each estimate sent: position error, rotation error, position NEES with the covariance
  sent) and ``/error/telemetry`` (the raw telemetry's error), so Foxglove's Plot panel shows what ``flight.png``
  shows.

A live ``sitl fly`` gets the same SITL channels in a file beside the companion's session
(:func:`write_truth_session`, ``truth.mcap``): the companion never sees the truth.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.app.pipeline import KeyframeOutput, LocalisationPipeline
from companion.app.publisher import Estimate
from companion.app.runner import config_metadata
from companion.app.session_log import attach_log_handler, detach_log_handler, log_frame, log_keyframe
from companion.core.frames import Pose
from companion.core.health import HealthStatus
from companion.io import log_schema as ls
from companion.io.config import AppConfig
from companion.io.mcap_log import RecorderConfig, RecorderStats, SessionRecorder
from sitl.flight import Trajectory as Flight
from sitl.scenario import Scenario

if TYPE_CHECKING:
    from sitl.offline import FlightRecord

log = logging.getLogger(__name__)


class _PathLog:
    """``/scene/paths``: the ground truth, raw telemetry and published paths at 5 Hz, the whole of each re-sent
    every second (Foxglove keeps the latest message per entity), so the 3D panel draws them as the flight goes."""

    SAMPLE_USEC = 200_000
    SEND_USEC = 1_000_000

    def __init__(self) -> None:
        self.paths: dict[str, list[NDArray[np.float64]]] = {"groundtruth": [], "telemetry": [], "published": []}
        self.last_sample: int | None = None
        self.last_send: int | None = None

    def add(self, rec: SessionRecorder, t: int, truth: Pose, raw: Pose, published: Pose | None) -> None:
        if self.last_sample is None or t - self.last_sample >= 0.99 * self.SAMPLE_USEC:  # 6 ticks of 33.3 ms
            self.last_sample = t
            self.paths["groundtruth"].append(truth.t)
            self.paths["telemetry"].append(raw.t)
            if published is not None:
                self.paths["published"].append(published.t)
        if self.last_send is None or t - self.last_send >= 0.99 * self.SEND_USEC:
            self.last_send = t
            rec.log_scene(ls.TOPIC_SCENE_PATHS, t, paths_m={k: np.array(v).reshape(-1, 3)
                                                             for k, v in self.paths.items() if v})


class OfflineSession:
    """Records one offline flight; call :meth:`frame`, :meth:`keyframe`, :meth:`health` and :meth:`tick` in flight
    order, then :meth:`close`. The recorder's queue is unbounded in practice (an offline flight runs faster than
    real time and must lose nothing; the memory held is at most a few seconds of frames)."""

    def __init__(self, path: Path, config: AppConfig, pipeline: LocalisationPipeline, scenario: Scenario) -> None:
        rc = replace(config.log.recorder, fsync=False, queue_max_messages=100_000, queue_max_bytes=1 << 30)
        self.rec = SessionRecorder(
            path,
            rc,
            session={"app": "sitl fly --offline", "scenario": scenario.name, ls.META_TIME_ORIGIN_USEC: "0"},
            session_clock_now_usec=0,
            session_clock="flight time (sitl fly --offline)",
        )
        self.rec.add_metadata("config", config_metadata(config))
        self.rec.add_metadata("model", {"path": str(config.perception.model), "mode": config.perception.mode.value})
        self.pipeline = pipeline
        #: the truth report.json scores against (relative to the surveyed turbine: Scenario.scoring_trajectory)
        self.truth = scenario.scoring_trajectory()
        self.now_usec = 0
        self._path: list[NDArray[np.float64]] = []
        self._paths = _PathLog()
        self._camera_size = (config.camera.width_px, config.camera.height_px)
        self.rec.log_scene(ls.TOPIC_SCENE_TURBINE, 0, pipeline.skeleton.points_ned_m)
        self._handler = attach_log_handler(self.rec, lambda: self.now_usec)

    def frame(self, time_usec: int, rgb: NDArray[np.uint8], T_world_body_telemetry: Pose) -> None:
        self.now_usec = time_usec
        p = self.pipeline
        log_frame(self.rec, time_usec, rgb, T_world_body_telemetry, p.T_body_cam, p.cam)

    def keyframe(self, out: KeyframeOutput, gate_outcome: str, latency_ms: float) -> None:
        log_keyframe(self.rec, out, self._camera_size, latency_ms, gate_outcome, self._path, self.pipeline.cam_hm)

    def health(self, status: HealthStatus) -> None:
        for ev in status.events:
            self.rec.log_health(ev.time_usec, ev.state, status.quality_percent, ev.reason)

    def tick(self, time_usec: int, T_raw: Pose, T_telemetry: Pose, est: Estimate | None) -> None:
        """One publish tick: truth, raw and smoothed telemetry, the estimate sent (if any) and the errors."""
        self.now_usec = time_usec
        rec = self.rec
        T_truth = self.truth.pose_at(time_usec)
        rec.log_groundtruth(time_usec, T_truth)
        rec.log_pose(ls.TOPIC_POSE_TELEMETRY_RAW, time_usec, T_raw)
        rec.log_pose(ls.TOPIC_POSE_TELEMETRY, time_usec, T_telemetry)
        rec.log_pose_error(ls.TOPIC_ERROR_TELEMETRY, time_usec, T_truth, T_raw)
        self._paths.add(rec, time_usec, T_truth, T_raw, None if est is None else est.T_world_body)
        if est is None:
            return
        rec.log_pose(ls.TOPIC_POSE_PUBLISHED, est.time_usec, est.T_world_body)
        rec.log_estimate_sent(est.time_usec, est.T_world_body.t, est.rpy_rad, est.covariance_urt21(),
                              est.reset_counter)
        rec.log_pose_error(ls.TOPIC_ERROR_ESTIMATE, est.time_usec, T_truth, est.T_world_body, est.covariance_6x6)

    def close(self) -> RecorderStats:
        detach_log_handler(self._handler)
        st = self.rec.close(timeout_s=120.0)
        if st.total_dropped or st.error:
            log.warning("%s: %d messages dropped (%s)", self.rec.name, st.total_dropped, st.error or "queue full")
        return st


def write_truth_session(
    path: Path, session_path: Path, start_usec: int, rec: FlightRecord, flight: Flight
) -> RecorderStats | None:
    """A live flight's ground-truth companion file (``truth.mcap``), to open in Foxglove together with the
    companion's ``session.mcap`` (open both files at once): ``/pose/received`` and ``/error/estimate`` for each
    estimate as the autopilot received it (its arrival time, the pose and covariance it got), ``/pose/groundtruth``
    (on the telemetry grid and at every arrival),
    ``/error/telemetry`` and ``/pose/telemetry/raw`` at 30 Hz, on the session's clock (``start_usec`` + flight
    time) and with the session's wall-clock offset, so both files share one time axis. None (and a warning) when
    the session is unreadable. ``companion export session.mcap truth.mcap`` then writes exactly the trajectories
    report.json scored."""
    from companion.errors import TurbineLocError
    from companion.io.mcap_read import read_metadata

    try:
        meta = read_metadata(session_path).get(ls.SESSION_METADATA_NAME, {})
        offset = int(meta[ls.META_LOG_TIME_OFFSET_USEC])
    except (TurbineLocError, KeyError, ValueError) as exc:
        log.warning("%s: no ground-truth file beside it: %s", session_path, exc)
        return None
    with SessionRecorder(
        path,
        RecorderConfig(fsync=False, queue_max_messages=1_000_000, queue_max_bytes=1 << 30, display_frame=None),
        session={"app": "sitl fly (ground truth beside the companion's session)", "session": session_path.name,
                 ls.META_TIME_ORIGIN_USEC: str(start_usec)},
        session_clock="host monotonic (the companion session's)",
        log_time_offset_usec=offset,
    ) as out:
        gt = {s.t_usec: flight.pose_at(s.t_usec) for s in rec.telemetry}  # the truth report.json scores with
        paths = _PathLog()
        ests = sorted(rec.estimates, key=lambda e: e.t_usec)
        k = 0
        for s in rec.telemetry:
            t = start_usec + s.t_usec
            out.log_pose(ls.TOPIC_POSE_TELEMETRY_RAW, t, s.T_world_body)
            while k + 1 < len(ests) and ests[k + 1].t_usec <= s.t_usec:
                k += 1
            pub = ests[k].T_world_body if ests and abs(ests[k].t_usec - s.t_usec) < 100_000 else None
            if s.t_usec in gt:
                out.log_pose_error(ls.TOPIC_ERROR_TELEMETRY, t, gt[s.t_usec], s.T_world_body)
                paths.add(out, t, gt[s.t_usec], s.T_world_body, pub)
        # the truth on the telemetry grid and at every arrival, in time order: the exact pose report.json scores with
        for t_f in sorted(set(gt) | {s.t_usec for s in ests}):
            out.log_groundtruth(start_usec + t_f, gt[t_f] if t_f in gt else flight.pose_at(t_f))
        for s in ests:
            out.log_pose(ls.TOPIC_POSE_RECEIVED, start_usec + s.t_usec, s.T_world_body)
            out.log_pose_error(ls.TOPIC_ERROR_ESTIMATE, start_usec + s.t_usec, flight.pose_at(s.t_usec),
                               s.T_world_body, s.covariance_6x6)
    return out.stats()
