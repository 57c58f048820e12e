"""``sitl fly --offline --fusion B|C``: the closed loop on simulated time, in-process and deterministic.

The same pipeline and publisher as :mod:`sitl.offline`, with the autopilot in the loop: the emulated EKF2
(:class:`sitl.ekf_fusion.VisionFusion`) fuses every estimate sent, and what the app then receives as telemetry
is the fused state, as from the mock autopilot live. The app's telemetry takes ``companion run``'s path
(:class:`companion.app.runner.CompanionApp`): the autopilot's streams at the mock's rates
(:class:`sitl.mock_autopilot.StreamRates`: ATTITUDE_QUATERNION and HIGHRES_IMU 50 Hz, LOCAL_POSITION_NED and
ODOMETRY 30 Hz, GPS_RAW_INT 5 Hz), each sample stamped with its own time, through the
:class:`~companion.app.telemetry_intake.TelemetryIntake` (the plausibility gate first, then the
fusion-independent anchor, :class:`companion.core.gnss_anchor.GnssAnchor`, as the intake's transforms, then the
position smoother and the buffer); the ODOMETRY ``reset_counter`` and the gyro go to the anchor, a counter change
also to the gate (``expect_step``); each frame takes its pose from the buffer at its capture time, and each
publish tick asks the intake's guard and its ``pose_to_publish``. What the live path has and this one has not:
the link (no latency, no loss, one clock).

:class:`AppTelemetry` is the chain without the intake (anchor, then smoother, fed once per call), for the
stand-in loop of ``tests/sitl/test_closed_loop.py``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

from companion.app.perception import make_perception
from companion.app.pipeline import FrameSkipped, KeyframeOutput, LocalisationPipeline
from companion.app.publisher import Estimate, EstimatePublisher
from companion.app.telemetry_intake import TelemetryIntake
from companion.core.frames import Pose
from companion.core.gnss_anchor import AnchorConfig, GnssAnchor
from companion.core.telemetry_filter import PositionSmoother, SmootherConfig
from companion.io.config import AppConfig
from companion.io.frame_source import Frame
from companion.io.telemetry import AttitudeSample, PositionSample, TelemetryBuffer
from sitl.ekf_fusion import PX4_PROFILES, FusionConfig, VisionFusion
from sitl.mock_autopilot import EstimateMessage, ReceivedEstimate, StreamRates, VehicleState
from sitl.offline import (
    FlightRecord,
    PosedSample,
    _after_health,
    frame_ticker,
    gnss_fix_type,
    health_inputs,
    tick_estimate,
)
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


class _ClosedLoopTelemetry:
    """The fused autopilot's streams on simulated time into ``companion run``'s telemetry chain (module docstring).

    Samples are produced in time order; at one instant in the order ODOMETRY (the reset counter), HIGHRES_IMU,
    ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GPS_RAW_INT, so that the anchor has the gyro at the attitude's time
    and the position at the fix's. The autopilot's state at an instant is computed once (the emulated EKF2 runs
    its horizon then), GNSS fixes reach the EKF at the GPS_RAW_INT times, as the mock sends them.
    """

    def __init__(self, scenario_traj: object, errors: object, config: AppConfig, fusion: VisionFusion,
                 rates: StreamRates | None = None) -> None:
        r = rates or StreamRates()
        self._traj, self._errors, self.fusion = scenario_traj, errors, fusion
        self._gnss_at = getattr(errors, "gnss_at", None)  # the error model's raw GNSS, where it has one
        self._status_at = getattr(errors, "status_at", None)  # ... and its EKF's own resets
        self._hz = {"odo": r.odometry_hz, "imu": r.highres_imu_hz, "att": r.attitude_quaternion_hz,
                    "pos": r.local_position_ned_hz, "gps": r.gps_raw_int_hz}
        self._k = dict.fromkeys(self._hz, 0)
        self._now = 0
        self._state: tuple[int, VehicleState, VehicleState] | None = None  # (t, nav, fused) of the last instant
        anchor_cfg: AnchorConfig = getattr(config, "anchor", AnchorConfig())
        self.anchor = GnssAnchor(anchor_cfg)
        self.intake = TelemetryIntake(TelemetryBuffer(), PositionSmoother(config.smoother), config.telemetry,
                                      config.output.max_telemetry_age_s, clock=lambda: self._now,
                                      attitude_transform=self._anchored_attitude,
                                      position_transform=self._anchored_position)

    def _anchored_attitude(self, s: AttitudeSample) -> AttitudeSample:
        q = self.anchor.attitude(s.time_usec, np.asarray(s.q_wxyz))
        return replace(s, q_wxyz=(float(q[0]), float(q[1]), float(q[2]), float(q[3])))

    def _anchored_position(self, s: PositionSample) -> PositionSample:
        p = self.anchor.position(s.time_usec, np.asarray(s.pos_ned_m), np.asarray(s.vel_ned_m_s))
        return replace(s, pos_ned_m=(float(p[0]), float(p[1]), float(p[2])))

    def _t(self, name: str) -> int:
        hz = self._hz[name]
        return int(round(self._k[name] * 1e6 / hz)) if hz > 0 else 2**62

    def state(self, t_usec: int) -> tuple[VehicleState, VehicleState]:
        """(the GPS/IMU solution, what the autopilot publishes) at ``t_usec`` (non-decreasing)."""
        if self._state is None or self._state[0] != t_usec:
            s = self._errors.corrupt(self._traj.state_at(t_usec))  # type: ignore[attr-defined]
            nav = VehicleState(s.pos_ned_m, s.vel_ned_m_s, s.q_wxyz, s.ang_vel_frd_rad_s, s.accel_frd_m_s2, True,
                               True)
            if self._t("gps") == t_usec:  # GPS_RAW_INT goes out now: the EKF takes the same fix
                self.fusion.on_gps(t_usec)
            self._state = (t_usec, nav, self.fusion.correct(t_usec, nav))
        return self._state[1], self._state[2]

    def feed(self, until_usec: int) -> None:
        """Every sample of every stream up to ``until_usec``, in time order (class docstring)."""
        while True:
            t = min(self._t(n) for n in self._hz)
            if t > until_usec:
                break
            self._now = t
            nav, ap = self.state(t)
            if self._t("odo") == t:
                counter = self.fusion.reset_counter
                if self._status_at is not None:
                    counter += self._status_at(t).reset_counter
                resets = self.anchor.resets
                self.anchor.reset_counter(t, counter % 256)
                if self.anchor.resets != resets:  # as companion run: an announced step is no fault for the gate
                    self.intake.expect_step()
                self._k["odo"] += 1
            if self._t("imu") == t:
                self.anchor.gyro(t, np.asarray(nav.ang_vel_frd_rad_s))
                self._k["imu"] += 1
            if self._t("att") == t:
                q = ap.q_wxyz
                self.intake.on_attitude(AttitudeSample(t, (float(q[0]), float(q[1]), float(q[2]), float(q[3])), t))
                self._k["att"] += 1
            if self._t("pos") == t:
                p, v = ap.pos_ned_m, ap.vel_ned_m_s
                self.intake.on_position(PositionSample(t, (float(p[0]), float(p[1]), float(p[2])),
                                                       (float(v[0]), float(v[1]), float(v[2])), t))
                self._k["pos"] += 1
            if self._t("gps") == t:
                self.anchor.gnss(t, self._gnss(t, nav))
                self._k["gps"] += 1
        self._now = until_usec

    def _gnss(self, t_usec: int, nav: VehicleState) -> np.ndarray:
        """The GPS_RAW_INT fix at ``t_usec``: the error model's raw GNSS (NaN without a fix), else the GPS/IMU
        solution (as the mock sends it)."""
        if self._gnss_at is None:
            return np.asarray(nav.pos_ned_m, dtype=np.float64)
        g = self._gnss_at(self._traj.state_at(t_usec))  # type: ignore[attr-defined]
        return np.asarray(g.pos_ned_m, dtype=np.float64) if g.fix else np.full(3, np.nan)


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
    tel_chain = _ClosedLoopTelemetry(traj, errors, config, fusion)
    intake = tel_chain.intake

    end_usec = traj.duration_usec if duration_s is None else min(traj.duration_usec, int(duration_s * 1e6))
    frame_dt = int(1e6 / scenario.camera.fps)
    pub_dt = int(1e6 / config.output.rate_hz)
    rec, loop = FlightRecord(), ClosedLoopRecord()
    next_pub, visible, reinit, t, seq = 0, 0.0, False, 0, 0
    last_sent: int | None = None
    tick, close_bar = frame_ticker(end_usec, frame_dt, f"fly (offline, fusion {profile})", show_progress)
    while t <= end_usec:
        tel_chain.feed(t)
        f = camera.frame_at(t)
        rec.frames += 1
        tel = intake.buffer.pose_at(t).T_world_body
        out: KeyframeOutput | FrameSkipped | None = None
        t0 = time.perf_counter()
        if tel is not None:  # as companion run: a frame without a telemetry pose is not processed
            frame = Frame(t, seq, f.rgb, None, f.meta())
            if reinit:
                reinit = False
                pipeline.reinitialise(publisher.reinit_seed(t, tel))
            out = pipeline.process(frame, tel, gnss_fix_type(errors, t))
        if isinstance(out, FrameSkipped):
            visible = out.prior_visible_fraction
        elif out is not None:
            visible = pipeline.prior_visible_fraction(out.T_world_body)
            verdict = publisher.on_keyframe(out, health_inputs(intake, t, visible))
            rec.keyframes += 1
            rec.keyframe_latency_ms.append((time.perf_counter() - t0) * 1e3)
            reinit |= _after_health(verdict.health, rec)
        while next_pub < t + frame_dt and next_pub <= end_usec:
            tel_chain.feed(next_pub)
            _, ap = tel_chain.state(next_pub)
            status = publisher.tick(health_inputs(intake, next_pub, visible))
            reinit |= _after_health(status, rec)
            est, lookup = tick_estimate(intake, publisher, next_pub, last_sent, rec)
            if lookup is not None and lookup.T_world_body is not None:
                rec.telemetry_smoothed.append(PosedSample(next_pub, lookup.T_world_body))
            rec.publish_ticks += 1
            rec.groundtruth.append(PosedSample(next_pub, traj.pose_at(next_pub)))
            rec.telemetry.append(PosedSample(next_pub, errors.corrupt(traj.state_at(next_pub)).T_world_body))
            loop.autopilot.append(PosedSample(next_pub, Pose.from_quat_wxyz(ap.q_wxyz, ap.pos_ned_m)))
            if est is not None:
                fusion.on_estimate(received(est, next_pub))
                tel_chain.anchor.start()
                last_sent = est.time_usec
                rec.estimates_sent += 1
                rec.estimates.append(PosedSample(est.time_usec, est.T_world_body, est.covariance_6x6))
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
