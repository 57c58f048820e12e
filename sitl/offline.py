"""``sitl fly --offline``: the companion's pipeline driven in-process on simulated time.

The same :class:`~companion.app.pipeline.LocalisationPipeline` and
:class:`~companion.app.publisher.EstimatePublisher` as ``companion run``, fed with rendered frames and
GPS/IMU-corrupted telemetry at exact simulated times: deterministic for a scenario seed, and as fast as the
CPU allows (no real-time pacing), for long flights and sweeps.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

from companion.app.perception import make_perception
from companion.app.pipeline import FrameSkipped, KeyframeOutput, LocalisationPipeline
from companion.app.publisher import EstimatePublisher
from companion.core.frames import FloatArray, Pose
from companion.core.health import HealthInputs, HealthStatus
from companion.core.telemetry_filter import PositionSmoother
from companion.io.config import AppConfig
from companion.io.frame_source import Frame
from sitl.scenario import Scenario
from sitl.sim_camera import SimCamera

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PosedSample:
    """A pose at a flight time (microseconds since the flight's start)."""

    t_usec: int
    T_world_body: Pose
    #: Estimates only: the covariance sent with it, x, y, z (m^2), roll, pitch, yaw (rad^2); None: unknown.
    covariance_6x6: FloatArray | None = None


@dataclass
class FlightRecord:
    """What a flight produced, in flight time: the inputs to scoring (live and offline runs alike)."""

    groundtruth: list[PosedSample] = field(default_factory=list)
    telemetry: list[PosedSample] = field(default_factory=list)
    estimates: list[PosedSample] = field(default_factory=list)
    reset_counters: list[int] = field(default_factory=list)
    keyframe_latency_ms: list[float] = field(default_factory=list)
    keyframes: int = 0
    frames: int = 0
    publish_ticks: int = 0
    health_events: list[str] = field(default_factory=list)
    wall_s: float = 0.0


def run_offline(
    scenario: Scenario, config: AppConfig, duration_s: float | None = None, keep_outputs: bool = False
) -> tuple[FlightRecord, list[KeyframeOutput]]:
    """Fly ``scenario`` on simulated time with the companion pipeline configured by ``config``."""
    t_wall = time.perf_counter()
    camera = SimCamera(scenario)
    traj, errors = camera.trajectory, scenario.error_model()
    perception = make_perception(config.perception, config.camera, config.turbine.skeleton())
    pipeline = LocalisationPipeline.from_config(config, perception)
    publisher = EstimatePublisher(config.filter, config.health)
    smoother = PositionSmoother(config.smoother)

    def telemetry(t_usec: int) -> tuple[Pose, Pose]:
        """(raw telemetry pose, the pose the app uses: position smoothed with velocity) at ``t_usec``."""
        s = errors.corrupt(traj.state_at(t_usec))
        return s.T_world_body, Pose(s.T_world_body.R, smoother.update(t_usec, s.pos_ned_m, s.vel_ned_m_s))

    end_usec = traj.duration_usec if duration_s is None else min(traj.duration_usec, int(duration_s * 1e6))
    frame_dt = int(1e6 / scenario.camera.fps)
    pub_dt = int(1e6 / config.output.rate_hz)
    rec = FlightRecord()
    outputs: list[KeyframeOutput] = []
    next_pub = 0
    visible = 0.0
    reinit = False
    t = 0
    seq = 0
    while t <= end_usec:
        _, tel = telemetry(t)
        f = camera.frame_at(t)
        frame = Frame(t, seq, f.rgb, None, {"T_world_cam": f.T_world_cam.as_matrix().tolist(), "blank": f.blank})
        rec.frames += 1
        t0 = time.perf_counter()
        if reinit:  # health asked for it since the last frame: before this one, as companion run does
            reinit = False
            pipeline.reinitialise(publisher.reinit_seed(t, tel))
        out = pipeline.process(frame, tel)
        if isinstance(out, FrameSkipped):
            visible = out.prior_visible_fraction
        else:
            visible = pipeline.prior_visible_fraction(out.T_world_body)
            verdict = publisher.on_keyframe(out, HealthInputs(t, 0.0, 0.0, visible))
            rec.keyframes += 1
            rec.keyframe_latency_ms.append((time.perf_counter() - t0) * 1e3)
            reinit |= _after_health(verdict.health, rec)
            if keep_outputs:
                outputs.append(out)
        # publish ticks until the next frame
        while next_pub < t + frame_dt and next_pub <= end_usec:
            gt_p = traj.pose_at(next_pub)
            raw_p, tel_p = telemetry(next_pub)
            status = publisher.tick(HealthInputs(next_pub, 0.0, 0.0, visible))
            reinit |= _after_health(status, rec)
            est = publisher.estimate(next_pub, tel_p)
            rec.publish_ticks += 1
            rec.groundtruth.append(PosedSample(next_pub, gt_p))
            rec.telemetry.append(PosedSample(next_pub, raw_p))
            if est is not None:
                rec.estimates.append(PosedSample(next_pub, est.T_world_body, est.covariance_6x6))
                rec.reset_counters.append(est.reset_counter)
            next_pub += pub_dt
        t += frame_dt
        seq += 1
    rec.wall_s = time.perf_counter() - t_wall
    return rec, outputs


def _after_health(status: HealthStatus, rec: FlightRecord) -> bool:
    """Record the health events; whether the pipeline must re-initialise."""
    for ev in status.events:
        rec.health_events.append(f"{ev.time_usec / 1e6:7.2f}s {ev.previous.name} -> {ev.state.name}: {ev.reason}")
    return status.reinitialise
