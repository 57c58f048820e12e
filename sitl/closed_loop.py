"""``sitl fly --offline --fusion B|C``: the closed loop on simulated time, in-process and deterministic.

The same pipeline and publisher as :mod:`sitl.offline`, with the autopilot in the loop: the emulated EKF2
(:class:`sitl.ekf_fusion.VisionFusion`) fuses every estimate sent, and what the app then receives as telemetry
is the fused state, as from the mock autopilot live. The app's telemetry chain is :class:`AppTelemetry`: the
fusion-independent anchor (:class:`companion.core.gnss_anchor.GnssAnchor`, ``[anchor]``) and the position
smoother, fed like ``companion run`` feeds them from MAVSDK (ODOMETRY reset counter, GPS_RAW_INT at 5 Hz,
HIGHRES_IMU gyro, attitude, position).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from companion.app.perception import make_perception
from companion.app.pipeline import FrameSkipped, LocalisationPipeline
from companion.app.publisher import Estimate, EstimatePublisher
from companion.core.frames import Pose
from companion.core.gnss_anchor import AnchorConfig, GnssAnchor
from companion.core.health import HealthInputs
from companion.core.telemetry_filter import PositionSmoother, SmootherConfig
from companion.io.config import AppConfig
from companion.io.frame_source import Frame
from sitl.ekf_fusion import PX4_PROFILES, FusionConfig, VisionFusion
from sitl.mock_autopilot import EstimateMessage, ReceivedEstimate, VehicleState
from sitl.offline import FlightRecord, PosedSample, _after_health, frame_ticker
from sitl.scenario import Scenario
from sitl.sim_camera import SimCamera

log = logging.getLogger(__name__)

GNSS_PERIOD_USEC = 200_000  # GPS_RAW_INT at 5 Hz, as the mock streams it


def fusion_for_profile(profile: str) -> VisionFusion:
    """The emulated EKF2 with deploy/PX4.md's profile ``B`` or ``C`` (other parameters the mock's defaults)."""
    from sitl.mock_autopilot import DEFAULT_PARAMS

    return VisionFusion(FusionConfig.from_px4_params({**DEFAULT_PARAMS, **PX4_PROFILES[profile]}))


def received(est: Estimate, arrival_usec: int) -> ReceivedEstimate:
    """``est`` as the autopilot receives it as VISION_POSITION_ESTIMATE (no link delay, clocks aligned)."""
    return ReceivedEstimate(
        arrival_usec, EstimateMessage.VISION_POSITION_ESTIMATE, est.time_usec, est.time_usec, "MAV_FRAME_LOCAL_NED",
        (float(est.T_world_body.t[0]), float(est.T_world_body.t[1]), float(est.T_world_body.t[2])), est.rpy_rad,
        tuple(float(q) for q in est.T_world_body.q_wxyz),  # type: ignore[arg-type]
        tuple(est.covariance_urt21()), est.reset_counter, 1, 197)


class AppTelemetry:
    """The app's telemetry chain in-process: anchor, then the position smoother (as ``companion run``)."""

    def __init__(self, anchor: AnchorConfig | None, smoother: SmootherConfig) -> None:
        self.anchor = GnssAnchor(anchor) if anchor is not None else None
        self.smoother = PositionSmoother(smoother)
        self._next_fix_usec = 0

    def feed(self, t_usec: int, autopilot: VehicleState, gnss_ned_m: np.ndarray, gyro_frd_rad_s: np.ndarray,
             reset_counter: int) -> Pose:
        """One telemetry instant: the autopilot's state, the GNSS receiver's position and the gyro at
        ``t_usec`` (a fix is taken every :data:`GNSS_PERIOD_USEC`); returns the app's telemetry pose."""
        p, q = np.asarray(autopilot.pos_ned_m), np.asarray(autopilot.q_wxyz)
        a = self.anchor
        if a is not None:
            a.reset_counter(t_usec, reset_counter)
            a.gyro(t_usec, gyro_frd_rad_s)
            q = a.attitude(t_usec, q)
            p = a.position(t_usec, p, autopilot.vel_ned_m_s)
            if t_usec >= self._next_fix_usec:
                a.gnss(t_usec, gnss_ned_m)
                p = a.without_offset(autopilot.pos_ned_m)
                self._next_fix_usec = t_usec + GNSS_PERIOD_USEC
        ps = self.smoother.update(t_usec, p, np.asarray(autopilot.vel_ned_m_s))
        return Pose.from_quat_wxyz(q, ps)

    def sent(self, t_usec: int) -> None:
        """An estimate went out (``companion run`` tells the anchor the same)."""
        if self.anchor is not None:
            self.anchor.start()


@dataclass
class ClosedLoopRecord:
    """The autopilot's side of a closed-loop flight (flight time, µs)."""

    autopilot: list[PosedSample] = field(default_factory=list)
    fusion_stats: dict[str, float] = field(default_factory=dict)
    position_resets: int = 0
    yaw_resets: int = 0


def run_closed_loop(
    scenario: Scenario,
    config: AppConfig,
    profile: str,
    duration_s: float | None = None,
    show_progress: bool = False,
) -> tuple[FlightRecord, ClosedLoopRecord]:
    """Fly ``scenario`` on simulated time with the autopilot fusing the estimates (profile ``B`` or ``C``);
    ``show_progress``: a bar of the frames flown, on a terminal."""
    t_wall = time.perf_counter()
    camera = SimCamera(scenario)
    traj, errors = camera.trajectory, scenario.error_model()
    perception = make_perception(config.perception, config.camera, config.turbine.skeleton())
    pipeline = LocalisationPipeline.from_config(config, perception)
    publisher = EstimatePublisher(config.filter, config.health)
    fusion = fusion_for_profile(profile)
    anchor_cfg: AnchorConfig | None = getattr(config, "anchor", AnchorConfig())
    app_tel = AppTelemetry(anchor_cfg, config.smoother)
    gnss_at = getattr(errors, "gnss_at", None)  # the error model's raw GNSS, where it has one
    status_at = getattr(errors, "status_at", None)  # ... and its EKF's own resets
    memo: dict[str, object] = {"t": None, "next_fix": 0}

    def autopilot(t_usec: int) -> tuple[VehicleState, Pose]:
        """(what the autopilot publishes, the app's telemetry pose) at ``t_usec`` (non-decreasing)."""
        if memo["t"] == t_usec:
            return memo["out"]  # type: ignore[return-value]
        truth = traj.state_at(t_usec)
        s = errors.corrupt(truth)
        nav = VehicleState(s.pos_ned_m, s.vel_ned_m_s, s.q_wxyz, s.ang_vel_frd_rad_s, s.accel_frd_m_s2, True, True)
        if t_usec >= memo["next_fix"]:  # type: ignore[operator]
            fusion.on_gps(t_usec)
        out = fusion.correct(t_usec, nav)
        g = gnss_at(truth) if gnss_at is not None else None
        gnss = np.asarray(g.pos_ned_m) if g is not None and g.fix else (np.asarray(s.pos_ned_m) if g is None
                                                                          else np.full(3, np.nan))
        counter = fusion.reset_counter + (status_at(t_usec).reset_counter if status_at is not None else 0)
        result = (out, app_tel.feed(t_usec, out, gnss, np.asarray(s.ang_vel_frd_rad_s), counter % 256))
        memo.update(t=t_usec, out=result)
        if t_usec >= memo["next_fix"]:  # type: ignore[operator]
            memo["next_fix"] = t_usec + GNSS_PERIOD_USEC
        return result

    end_usec = traj.duration_usec if duration_s is None else min(traj.duration_usec, int(duration_s * 1e6))
    frame_dt = int(1e6 / scenario.camera.fps)
    pub_dt = int(1e6 / config.output.rate_hz)
    rec, loop = FlightRecord(), ClosedLoopRecord()
    next_pub, visible, reinit, t, seq = 0, 0.0, False, 0, 0
    tick, close_bar = frame_ticker(end_usec, frame_dt, f"fly (offline, fusion {profile})", show_progress)
    while t <= end_usec:
        f = camera.frame_at(t)
        frame = Frame(t, seq, f.rgb, None, {"T_world_cam": f.T_world_cam.as_matrix().tolist(), "blank": f.blank})
        rec.frames += 1
        t0 = time.perf_counter()
        _, tel = autopilot(t)
        if reinit:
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
        while next_pub < t + frame_dt and next_pub <= end_usec:
            ap, tel_p = autopilot(next_pub)
            status = publisher.tick(HealthInputs(next_pub, 0.0, 0.0, visible))
            reinit |= _after_health(status, rec)
            est = publisher.estimate(next_pub, tel_p)
            rec.publish_ticks += 1
            rec.groundtruth.append(PosedSample(next_pub, traj.pose_at(next_pub)))
            rec.telemetry.append(PosedSample(next_pub, errors.corrupt(traj.state_at(next_pub)).T_world_body))
            loop.autopilot.append(PosedSample(next_pub, Pose.from_quat_wxyz(ap.q_wxyz, ap.pos_ned_m)))
            if est is not None:
                fusion.on_estimate(received(est, next_pub))
                app_tel.sent(next_pub)
                rec.estimates.append(PosedSample(next_pub, est.T_world_body, est.covariance_6x6))
                rec.reset_counters.append(est.reset_counter)
            next_pub += pub_dt
        t += frame_dt
        seq += 1
        tick()
    close_bar()
    st = fusion.stats
    loop.fusion_stats = {k: float(v) for k, v in st.__dict__.items()}
    loop.position_resets, loop.yaw_resets = fusion.position_reset_count, fusion.yaw_reset_count
    rec.wall_s = time.perf_counter() - t_wall
    return rec, loop
