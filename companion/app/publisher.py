"""From optimised keyframes to a steady stream of estimates for the autopilot.

Between keyframes the latest correction ``C`` of the telemetry pose (rotation at the vehicle, position offset
in world NED; a Kalman filter on it smooths and gates keyframe corrections,
:mod:`companion.core.correction_filter`) is carried forward with the telemetry motion:
``T_published(t) = apply_correction(C, T_telemetry(t))``. The health machine (:mod:`companion.core.health`) decides
whether anything is sent; when tracking is lost nothing is, and the next acquisition re-initialises with
``reset_counter`` + 1. After a tracking loss (not a link loss) the new graph starts from the last trusted
correction, carried over the gap with its uncertainty grown (:meth:`EstimatePublisher.reinit_seed`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from companion.core.correction_filter import (
    CorrectionFilter,
    CorrectionFilterConfig,
    GateOutcome,
    GateResult,
    apply_correction,
    correction_from_poses,
    pose_from_xi,
    xi_from_pose,
)
from companion.core.frames import Pose, euler_rpy_from_rotation, rotation_from_euler_rpy, wrap_angle_rad
from companion.core.graph import GraphSeed
from companion.core.health import (
    HealthConfig,
    HealthInputs,
    HealthMonitor,
    HealthState,
    HealthStatus,
    KeyframeHealth,
    ReinitCause,
)

from .pipeline import KeyframeOutput

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Estimate:
    """One vision estimate for the autopilot.

    ``time_usec``: the time the pose refers to (the telemetry sample it was carried forward to), on the
    app's monotonic clock. ``covariance_6x6``: x, y, z (m^2), roll, pitch, yaw (rad^2) — PX4's order.
    """

    time_usec: int
    T_world_body: Pose
    rpy_rad: tuple[float, float, float]
    covariance_6x6: np.ndarray
    reset_counter: int
    quality_percent: int

    def covariance_urt21(self) -> list[float]:
        """Upper-right triangle, row-major, 21 values (MAVLink's layout)."""
        iu = np.triu_indices(6)
        return [float(v) for v in self.covariance_6x6[iu]]


def correction_from_keyframe(
    T_opt: Pose, cov_px4: np.ndarray, T_telemetry: Pose, eps: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """``(xi, cov)`` of the correction of ``T_telemetry`` to ``T_opt`` (``correction_from_poses``) in the filter's
    (x, y, z, rx, ry, rz).

    ``cov_px4`` is the keyframe's covariance of (x, y, z, roll, pitch, yaw); telemetry is taken as exact here
    (its noise is the filter's random walk). First order, by a numerical Jacobian of (t, rpy) -> xi.
    """
    rpy0 = euler_rpy_from_rotation(T_opt.R)

    def xi_of(y: np.ndarray) -> np.ndarray:
        T = Pose(rotation_from_euler_rpy(*y[3:]), y[:3])
        return xi_from_pose(correction_from_poses(T, T_telemetry))

    y0 = np.concatenate([T_opt.t, rpy0])
    xi0 = xi_of(y0)
    J = np.zeros((6, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        J[:, k] = (xi_of(y0 + d) - xi0) / eps
    cov = J @ np.asarray(cov_px4, dtype=np.float64) @ J.T
    return xi0, 0.5 * (cov + cov.T)


@dataclass(frozen=True)
class KeyframeVerdict:
    gate: GateResult
    health: HealthStatus


class EstimatePublisher:
    """Correction filter + health state machine + carry-forward. Pure: time comes in with every call."""

    def __init__(self, filter_config: CorrectionFilterConfig, health_config: HealthConfig) -> None:
        self.filter = CorrectionFilter(filter_config)
        self.health = HealthMonitor(health_config)
        self.reset_counter = 0
        self._status: HealthStatus | None = None
        self._last_predict_usec: int | None = None
        self.implausible = 0
        self._last_accepted_usec: int | None = None  # the filter's last accepted keyframe
        self._accepted_before_loss_usec: int | None = None  # ... when tracking was last lost
        self._reinit_cause: ReinitCause | None = None  # of the pending re-initialisation
        self._keep_filter = False  # the pending re-initialisation was seeded with the filter's correction

    @property
    def status(self) -> HealthStatus | None:
        return self._status

    def _predict_to(self, time_usec: int) -> None:
        if self._last_predict_usec is not None and time_usec > self._last_predict_usec:
            self.filter.predict((time_usec - self._last_predict_usec) * 1e-6)
        if self._last_predict_usec is None or time_usec > self._last_predict_usec:
            self._last_predict_usec = time_usec

    def on_keyframe(self, out: KeyframeOutput, inputs: HealthInputs) -> KeyframeVerdict:
        """Fuse one keyframe: gate its correction, then tick health with it (``inputs.keyframe`` is filled in)."""
        self._predict_to(out.time_usec)
        d_pos, d_rot = out.T_world_body.distance_to(out.T_world_body_telemetry)
        cfg = self.filter.config
        max_fit = self.health.config.max_fit_rms_px
        implausible = d_pos > cfg.max_correction_position_m or np.degrees(d_rot) > cfg.max_correction_rotation_deg
        if implausible or out.fit_rms_px > max_fit:
            log.info(
                "keyframe %d refused: %.1f m / %.1f deg from the GPS/IMU pose (bound %.1f m / %.1f deg), "
                "fit %.2f px (bound %.1f px)",
                out.index,
                d_pos,
                np.degrees(d_rot),
                cfg.max_correction_position_m,
                cfg.max_correction_rotation_deg,
                out.fit_rms_px,
                max_fit,
            )
            self.implausible += 1
            gate = GateResult(
                GateOutcome.IMPLAUSIBLE, math.inf, 0, self.filter.rejected_total, self.filter.reinitialised_total
            )
            kf = KeyframeHealth(out.n_points, out.n_lines, math.inf, False)
            status = self.tick(
                HealthInputs(
                    inputs.time_usec, inputs.heartbeat_age_s, inputs.telemetry_age_s, inputs.prior_visible_fraction, kf
                )
            )
            return KeyframeVerdict(gate, status)
        xi, cov = correction_from_keyframe(out.T_world_body, out.covariance_6x6, out.T_world_body_telemetry)
        if out.reinitialised and not self._keep_filter:  # a new graph from GPS/IMU: forget the old correction
            self.filter = CorrectionFilter(self.filter.config)
        if out.reinitialised:
            self._keep_filter = False
        if not self.filter.initialised:  # start from "no correction, GPS/IMU uncertainty", then fuse
            self.filter.reset(*self._prior(out.T_world_body_telemetry))
        gate = self.filter.update(xi, cov)
        if gate.reset_required:
            # Many rejections in a row: the filter's correction is doubted, but so is this keyframe. Restart from
            # the GPS/IMU prior and fuse the keyframe against it; a keyframe the prior also refuses is dropped.
            self.filter.reset(*self._prior(out.T_world_body_telemetry))
            again = self.filter.update(xi, cov)
            gate = GateResult(
                again.outcome if not again.accepted else gate.outcome,
                again.mahalanobis_sq,
                gate.consecutive_rejections,
                self.filter.rejected_total,
                self.filter.reinitialised_total,
            )
            self.reset_counter += 1
        if gate.accepted:
            self._last_accepted_usec = out.time_usec
        trace = float(np.trace(out.covariance_6x6[:3, :3]))
        kf = KeyframeHealth(
            out.n_points, out.n_lines, trace if math.isfinite(trace) else math.inf, gate.accepted, out.fit_rms_px
        )
        status = self.tick(
            HealthInputs(
                inputs.time_usec, inputs.heartbeat_age_s, inputs.telemetry_age_s, inputs.prior_visible_fraction, kf
            )
        )
        return KeyframeVerdict(gate, status)

    def _prior(self, T_tel: Pose) -> tuple[np.ndarray, np.ndarray]:
        c = self.filter.config
        rp, yaw = np.radians(c.prior_sigma_roll_pitch_deg), np.radians(c.prior_sigma_yaw_deg)
        sig = np.array([c.prior_sigma_position_m] * 3 + [rp, rp, yaw])
        return correction_from_keyframe(T_tel, np.diag(sig**2), T_tel)

    def tick(self, inputs: HealthInputs) -> HealthStatus:
        """Advance health (every publish tick, and after each keyframe)."""
        if inputs.carried_sigma_position_m is None and self.filter.initialised:
            # Health keeps sending while the carried correction, its covariance grown with time, is trusted.
            self._predict_to(inputs.time_usec)
            sp, sy = self.filter.carried_sigmas()
            inputs = replace(inputs, carried_sigma_position_m=sp, carried_sigma_yaw_deg=sy)
        status = self.health.update(inputs)
        if any(ev.state is HealthState.LOST or (ev.state is HealthState.WAITING_FOR_AUTOPILOT and ev.previous in (
                HealthState.TRACKING, HealthState.DEGRADED)) for ev in status.events):
            self._accepted_before_loss_usec = self._last_accepted_usec
        if status.reinitialise:
            self.reset_counter += 1
            self._reinit_cause = status.reinit_cause
        self._status = status
        return status

    def reinit_seed(
        self, time_usec: int, T_world_body_telemetry: Pose, frame_continuous: bool = False
    ) -> GraphSeed | None:
        """Where the graph restarted now (after health asked for it) should begin; None: the bare GPS/IMU pose.

        After a tracking loss the filter's correction still describes the GPS/IMU error, which changes slowly:
        if the loss lasted at most ``carry_over_loss_s`` (from the last keyframe accepted before it), the seed
        is the filter's correction (which has fused the keyframes that reacquired the turbine, if its gate
        accepted them) with its covariance predicted to ``time_usec`` and propagated to the body pose at
        ``T_world_body_telemetry`` (isotropic: the largest position and attitude sigmas). The filter then keeps
        its state. After a link loss (the autopilot may have reset its local frame) or a longer gap: None, and
        the filter restarts; unless the caller knows the autopilot's frame stayed put over the link loss
        (``frame_continuous``: no EKF reset announced, the telemetry continued the motion it had before), which
        then counts as a tracking loss.
        """
        cause, self._reinit_cause = self._reinit_cause, None
        if cause is ReinitCause.LINK_LOST and frame_continuous:
            cause = ReinitCause.TRACKING_LOST
        self._keep_filter = False
        limit_s = self.filter.config.carry_over_loss_s
        before = self._accepted_before_loss_usec
        if cause is not ReinitCause.TRACKING_LOST or not self.filter.initialised or before is None or limit_s <= 0.0:
            return None
        age_s = (time_usec - before) * 1e-6
        if age_s > limit_s:
            log.info("correction not carried over a %.1f s loss (carry_over_loss_s = %.1f)", age_s, limit_s)
            return None
        self._predict_to(time_usec)
        cov = self._published_covariance(T_world_body_telemetry)
        sigma_t = math.sqrt(max(float(np.linalg.eigvalsh(cov[:3, :3]).max()), 1e-12))
        sigma_r = math.sqrt(max(float(np.linalg.eigvalsh(cov[3:, 3:]).max()), 1e-12))
        seed = GraphSeed(self.filter.correction, sigma_t, sigma_r)
        self._keep_filter = True
        log.info(
            "correction carried over a %.1f s loss: sigma %.2f m / %.2f deg",
            age_s,
            sigma_t,
            math.degrees(sigma_r),
        )
        return seed

    def estimate(self, time_usec: int, T_world_body_telemetry: Pose) -> Estimate | None:
        """The estimate to send now, or None when health forbids sending or no correction exists yet."""
        st = self._status
        if st is None or not st.send_allowed or not self.filter.initialised:
            return None
        self._predict_to(time_usec)
        T = self.filter.apply(T_world_body_telemetry)
        cov = self._published_covariance(T_world_body_telemetry)
        if not (np.all(np.isfinite(T.t)) and np.all(np.isfinite(cov))):
            log.warning("non-finite estimate suppressed at %d us", time_usec)
            return None
        rpy = euler_rpy_from_rotation(T.R)
        return Estimate(
            time_usec, T, (float(rpy[0]), float(rpy[1]), float(rpy[2])), cov, self.reset_counter, st.quality_percent
        )

    def _published_covariance(self, T_tel: Pose, eps: float = 1e-6) -> np.ndarray:
        """Covariance of (position, roll, pitch, yaw) of ``apply_correction(C, T_tel)``: the filter's covariance
        of C mapped to the vehicle, plus the persistent error that it cannot show (``persistent_model``)."""
        xi0 = self.filter.xi
        P = self.filter.covariance

        def f(xi: np.ndarray) -> np.ndarray:
            T = apply_correction(pose_from_xi(xi), T_tel)
            return np.concatenate([T.t, euler_rpy_from_rotation(T.R)])

        y0 = f(xi0)
        J = np.zeros((6, 6))
        for k in range(6):
            d = np.zeros(6)
            d[k] = eps
            dy = f(xi0 + d) - y0
            dy[3:] = wrap_angle_rad(dy[3:])
            J[:, k] = dy / eps
        cov = J @ P @ J.T + np.diag(self.filter.persistent_variances())
        return 0.5 * (cov + cov.T)
