"""Kalman filter (filterpy) on the pose correction between telemetry and the pose graph.

The graph's optimised body pose at a keyframe, ``T_opt`` (``T_world_body``), and the telemetry body pose
at the same time, ``T_tel``, define the correction ``C`` (:func:`correction_from_poses`): a rotation applied
at the vehicle, ``C.R = R_opt @ R_tel^T`` (world frame), and a position offset in world NED,
``C.t = p_opt - p_tel``. Between keyframes the corrected pose is :func:`apply_correction`
``(C.R @ R_tel, p_tel + C.t)`` (:meth:`CorrectionFilter.apply`).

**The frame offset has a state of its own.** ``C`` is the offset between the autopilot's frame and the
turbine's, and it is modelled as a real GNSS/INS errs, not as one simulated drift shape: ``C = b + w``,

- ``b``, a constant part: the GNSS error frozen into the local origin at the first fix, the turbine's survey
  error and the nacelle's yaw (``prior_sigma_*``: what a fresh filter believes), allowed a slow random walk
  (``random_walk_*``);
- ``w``, a first-order Gauss-Markov wander (``wander_sigma_*`` stationary sigma, ``wander_tau_s`` time
  constant): the GNSS error's slow change with satellite geometry and multipath, the heading's with the
  magnetometer near the steel tower. Its variance over a carry of ``dt`` grows as
  ``sigma^2 (1 - exp(-2 dt / tau))``, bounded, where a random walk's grows without bound.

The filter holds ``(b, w)`` (12 states); a keyframe measures ``b + w``. By default an accepted keyframe's
correction is adopted with its covariance (``fuse_keyframes = false``): the graph's estimate of a keyframe already
holds every earlier keyframe through its chain, so fusing it again as an independent measurement would shrink
the covariance far below the error. The filter then gates each keyframe against the carried correction, and
carries it between and after keyframes, its covariance grown by the process model above.

Why not the pose product ``T_opt @ T_tel^-1``: it rotates the telemetry *position* about the local origin
too, so its translation holds ``(I - C.R) p_tel``, which changes as the vehicle moves (a 2.5 deg heading
correction at 100 m from home is 4.4 m; 1 m of flight changes it by 4 cm). An autopilot's position error
(GNSS) and heading error (compass, gyros) are independent: they are two separate slow drifts, which is what
this correction holds, so a correction carried over a loss of tracking stays right however far the drone
flew meanwhile.

**Vector order.** ``C`` is represented by the 6-vector ``xi = (x, y, z, rx, ry, rz)``: its position offset
``C.t`` in metres (world NED) then the rotation vector of ``C.R`` in radians. Covariances are 6x6 in
that order. GTSAM's Pose3 covariances are rotation-first and in the body frame:
:func:`correction_measurement` converts them.

Measurements whose squared Mahalanobis distance to the prediction exceeds ``gate_chi2`` (6 degrees of
freedom) are rejected and counted; ``max_consecutive_rejections`` rejections in a row mean the filter
is wrong, not the measurements: it re-initialises on the latest one and says so, so the caller can bump
the estimate's ``reset_counter``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from companion.core.frames import FloatArray, Pose, so3_exp, so3_log
from companion.core.persistent_error import PersistentErrorConfig, PersistentErrorEstimator
from companion.errors import ValidationError, require_finite

log = logging.getLogger(__name__)

#: chi-square 99 % quantile for 6 degrees of freedom.
CHI2_6DOF_99 = 16.8119
#: ``CorrectionFilterConfig.persistent_model`` values.
PERSISTENT_MODELS = ("constant", "adaptive")
#: A correction whose position offset is within this of zero (m) comes from a keyframe whose position is the
#: telemetry's (the graph's pass-through, ``[graph] image_position_floor_m``): exactly zero there, never for an
#: image position.
PASS_THROUGH_POSITION_M = 1e-9


@dataclass(frozen=True)
class CorrectionFilterConfig:
    """Random-walk strengths (per sqrt second), gate and re-initialisation rule."""

    random_walk_translation_m_per_sqrt_s: float = 0.05
    random_walk_rotation_deg_per_sqrt_s: float = 0.05
    #: The Gauss-Markov wander of the offset (module doc): stationary 1 sigma (position per axis; roll and
    #: pitch; yaw) and time constant. 0 sigmas: no wander state (the offset is the random walk alone).
    #: Figures: a single-frequency GNSS receiver's position error wanders by about a metre with correlation
    #: times of 30 s to several minutes (u-blox NEO-M9N: 1.5 m CEP; the time constant PX4's EKF2 assumes for
    #: nothing, so one is stated here: 60 s); the compass heading by 1-3 deg, more within ~20 m of a steel tower.
    wander_sigma_position_m: float = 1.0
    wander_sigma_roll_pitch_deg: float = 0.1
    wander_sigma_yaw_deg: float = 2.0
    wander_tau_s: float = 60.0
    #: How an accepted keyframe enters the state. The graph's estimate of a keyframe already holds every earlier
    #: keyframe's information (its chain), so fusing it as an independent measurement counts that information
    #: again at every keyframe and the covariance shrinks far faster than the error: ``false`` (adopt) takes the
    #: accepted correction and its covariance as the state, and the filter only gates and carries it; ``true``
    #: fuses (the earlier behaviour, smoother, and over-confident without ``persistent_sigma_*``).
    fuse_keyframes: bool = False
    gate_chi2: float = CHI2_6DOF_99
    max_consecutive_rejections: int = 5
    #: Plausibility bound: a keyframe whose optimised pose lies further than this from the GPS/IMU pose (at the
    #: vehicle: position difference, rotation angle) is refused outright, whatever its covariance says. GPS/IMU
    #: drift over an inspection is metres and degrees; a larger "correction" is a wrong match.
    max_correction_position_m: float = 8.0
    max_correction_rotation_deg: float = 8.0
    #: What a fresh filter believes before its first keyframe: zero correction with the GPS/IMU pose's
    #: uncertainty (1 sigma, at the vehicle: position; roll and pitch; yaw). A first keyframe is then fused, not
    #: adopted, so directions it cannot see (a tower-only view) stay at the GPS/IMU pose.
    prior_sigma_position_m: float = 3.0
    prior_sigma_roll_pitch_deg: float = 0.5
    prior_sigma_yaw_deg: float = 3.0
    #: After a tracking loss (not a link loss), the new graph starts from the GPS/IMU pose corrected by this
    #: filter's correction, with the uncertainty the random walks have grown it to, if the loss lasted at most
    #: this long (seconds, from the last keyframe accepted before it); the filter keeps its state, so the first
    #: keyframes after the loss are gated against it. 0: restart from the bare GPS/IMU pose, as the paper does.
    carry_over_loss_s: float = 60.0
    #: 1-sigma of the error that persists over many keyframes (at the vehicle: position per axis; roll and
    #: pitch; yaw): the network's consistent offsets and the directions the images fix weakly. Neither the
    #: graph nor this filter can show it, as both take keyframes as independent measurements, so it is added
    #: in quadrature to the published covariance and to a carried correction's sigmas (0: none). Defaults:
    #: measured with the shipped v1 network on 9 SITL flights (3 scenarios x 3 seeds), where the covariance
    #: without them claimed 0.2 m against 0.4-0.9 m of actual error per axis (mean NEES 63 instead of 3).
    persistent_sigma_position_m: float = 0.6
    persistent_sigma_roll_pitch_deg: float = 0.18
    persistent_sigma_yaw_deg: float = 0.6
    #: Where that persistent error comes from (``results/nees.md``): ``constant``, the ``persistent_sigma_*`` above
    #: in every flight;
    #: ``adaptive``, estimated in flight from the innovations of the accepted keyframes (covariance matching,
    #: :mod:`companion.core.persistent_error`: the window, floors and ceilings below), and none on the position
    #: of a keyframe whose position is the receiver's and better than the images (the graph's RTK pass-through,
    #: a declared position sigma below the position floor: the receiver's sigma and
    #: the graph's check are in its covariance already), whose position covariance then does not grow between
    #: keyframes either (the published position is the receiver's at every instant).
    persistent_model: str = "adaptive"
    persistent_window_s: float = 30.0
    persistent_lag_s: float = 6.0
    persistent_min_pairs: int = 10
    persistent_floor_position_m: float = 0.6
    persistent_floor_roll_pitch_deg: float = 0.18
    persistent_floor_yaw_deg: float = 0.6
    persistent_ceiling_position_m: float = 1.2
    persistent_ceiling_roll_pitch_deg: float = 0.5
    persistent_ceiling_yaw_deg: float = 1.5
    #: A receiver position's own persistent error (m, per axis), added to the class sigma it brings: the turbine's
    #: RTK survey and the reference point of its model, 2-3 cm (an RTK survey's 1-2 cm), which a receiver's
    #: accuracy figure (ZED-F9P: 0.01 m + 1 ppm CEP) does not hold. Without it, offshore_large rtk sent 8 % of its
    #: estimates beyond their 95 % bound (results/nees.md).
    persistent_floor_receiver_position_m: float = 0.03

    def __post_init__(self) -> None:
        vals = [
            self.random_walk_translation_m_per_sqrt_s,
            self.random_walk_rotation_deg_per_sqrt_s,
            self.gate_chi2,
            self.max_correction_position_m,
            self.max_correction_rotation_deg,
            self.prior_sigma_position_m,
            self.prior_sigma_roll_pitch_deg,
            self.prior_sigma_yaw_deg,
            self.wander_tau_s,
        ]
        require_finite("correction filter config", vals)
        if min(vals) <= 0.0:
            raise ValidationError("correction filter random walks and gate_chi2 must be positive")
        for name in (
            "wander_sigma_position_m",
            "wander_sigma_roll_pitch_deg",
            "wander_sigma_yaw_deg",
            "carry_over_loss_s",
            "persistent_sigma_position_m",
            "persistent_sigma_roll_pitch_deg",
            "persistent_sigma_yaw_deg",
            "persistent_floor_receiver_position_m",
        ):
            v = getattr(self, name)
            require_finite(f"correction filter {name}", v)
            if v < 0.0:
                raise ValidationError(f"correction filter {name} must be >= 0, got {v}")
        if self.persistent_model not in PERSISTENT_MODELS:
            raise ValidationError(
                f"correction filter persistent_model must be one of {', '.join(PERSISTENT_MODELS)}, "
                f"got {self.persistent_model!r}"
            )
        self.persistent_config()  # validates the window, floors and ceilings
        if self.max_consecutive_rejections < 1:
            raise ValidationError(
                f"correction filter max_consecutive_rejections must be >= 1, got {self.max_consecutive_rejections}"
            )

    def persistent_config(self) -> PersistentErrorConfig:
        """The adaptive persistent-error estimate's settings (``persistent_model = "adaptive"``)."""
        return PersistentErrorConfig(
            window_s=self.persistent_window_s,
            lag_s=self.persistent_lag_s,
            min_pairs=self.persistent_min_pairs,
            floor_position_m=self.persistent_floor_position_m,
            floor_roll_pitch_deg=self.persistent_floor_roll_pitch_deg,
            floor_yaw_deg=self.persistent_floor_yaw_deg,
            ceiling_position_m=self.persistent_ceiling_position_m,
            ceiling_roll_pitch_deg=self.persistent_ceiling_roll_pitch_deg,
            ceiling_yaw_deg=self.persistent_ceiling_yaw_deg,
        )


class GateOutcome(Enum):
    INITIALISED = "initialised"  # first measurement (filter was empty): taken as the state
    ACCEPTED = "accepted"
    REJECTED = "rejected"
    REINITIALISED = "reinitialised"  # too many rejections in a row: restarted on this measurement
    IMPLAUSIBLE = "implausible"  # beyond the plausibility bound: refused, never a re-initialisation


@dataclass(frozen=True)
class GateResult:
    """Outcome of one :meth:`CorrectionFilter.update`.

    ``mahalanobis_sq`` is NaN for INITIALISED. ``consecutive_rejections`` counts this one when rejected (for
    REINITIALISED: the run of rejections that forced it). ``reset_required`` is True for REINITIALISED: the
    correction jumped, the caller increments the estimate's reset_counter.
    """

    outcome: GateOutcome
    mahalanobis_sq: float
    consecutive_rejections: int
    rejected_total: int
    reinitialised_total: int

    @property
    def accepted(self) -> bool:
        return self.outcome not in (GateOutcome.REJECTED, GateOutcome.IMPLAUSIBLE)

    @property
    def reset_required(self) -> bool:
        return self.outcome is GateOutcome.REINITIALISED


def xi_from_pose(C: Pose) -> FloatArray:
    """``(x, y, z, rx, ry, rz)`` of a correction pose."""
    return np.concatenate([C.t, so3_log(C.R)])


def pose_from_xi(xi: np.ndarray) -> Pose:
    """Inverse of :func:`xi_from_pose`."""
    v = np.asarray(xi, dtype=np.float64).reshape(6)
    return Pose(so3_exp(v[3:]), v[:3])


def correction_from_poses(T_opt: Pose, T_telemetry: Pose) -> Pose:
    """The correction of ``T_telemetry`` to ``T_opt`` (both ``T_world_body`` at the same time; module doc):
    rotation ``R_opt @ R_tel^T``, position offset ``p_opt - p_tel`` (m, world NED)."""
    return Pose(T_opt.R @ T_telemetry.R.T, T_opt.t - T_telemetry.t)


def apply_correction(C: Pose, T_world_body_telemetry: Pose) -> Pose:
    """``T_world_body`` corrected by ``C``: rotation ``C.R @ R_tel``, position ``p_tel + C.t``.

    Inverse of :func:`correction_from_poses`: ``apply_correction(correction_from_poses(A, B), B) == A``.
    """
    return Pose(C.R @ T_world_body_telemetry.R, T_world_body_telemetry.t + C.t)


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _so3_right_jacobian_inv(phi: FloatArray) -> FloatArray:
    th = float(np.linalg.norm(phi))
    W = _skew(phi)
    if th < 1e-6:
        return np.eye(3) + 0.5 * W + W @ W / 12.0
    return np.eye(3) + 0.5 * W + (1.0 / th**2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))) * W @ W


def correction_measurement(
    T_opt: Pose, cov_opt_rot_first: np.ndarray, T_telemetry: Pose
) -> tuple[FloatArray, FloatArray]:
    """``(xi, cov)`` of the correction :func:`correction_from_poses` ``(T_opt, T_telemetry)`` for
    :meth:`CorrectionFilter.update`.

    ``cov_opt_rot_first`` is the 6x6 marginal covariance of ``T_opt`` as GTSAM gives it: tangent order
    (rotation rad, translation m), right (body-frame) perturbation ``T_opt exp(d)``, ``d = (w, v)``. Telemetry
    is treated as exact here (its noise is in the random walk). First order: ``C.t`` moves by ``R_opt v``;
    ``C.R`` becomes ``C.R exp(R_tel w)``, so ``log C.R`` moves by ``Jr^-1(log C.R) R_tel w``.
    """
    cov = np.asarray(cov_opt_rot_first, dtype=np.float64)
    if cov.shape != (6, 6):
        raise ValidationError(f"pose covariance must be 6x6, got shape {cov.shape}")
    require_finite("pose covariance", cov)
    C = correction_from_poses(T_opt, T_telemetry)
    J = np.zeros((6, 6))  # d(x, y, z, rx, ry, rz) / d(w, v)
    J[:3, 3:] = T_opt.R
    J[3:, :3] = _so3_right_jacobian_inv(so3_log(C.R)) @ T_telemetry.R
    return xi_from_pose(C), J @ cov @ J.T


def _check_measurement(xi: np.ndarray, cov: np.ndarray) -> tuple[FloatArray, FloatArray]:
    z = np.asarray(xi, dtype=np.float64)
    if z.shape != (6,):
        raise ValidationError(f"correction_xi must have shape (6,), got {z.shape}")
    require_finite("correction_xi", z)
    R = np.asarray(cov, dtype=np.float64)
    if R.shape != (6, 6):
        raise ValidationError(f"correction covariance must be 6x6, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValidationError("correction covariance must be finite")
    R = 0.5 * (R + R.T)
    try:
        np.linalg.cholesky(R)
    except np.linalg.LinAlgError:
        raise ValidationError("correction covariance must be positive definite") from None
    return z, R


#: Measurement matrix of the 12-state filter: a keyframe measures ``b + w``.
_H = np.hstack([np.eye(6), np.eye(6)])


class CorrectionFilter:
    """Kalman filter on the correction ``xi = (x, y, z, rx, ry, rz) = b + w``: a constant part with a slow
    random walk plus a Gauss-Markov wander (see module doc)."""

    def __init__(self, config: CorrectionFilterConfig | None = None) -> None:
        # filterpy imports scipy.stats (1.7-3.3 s at load 18-25): imported here, not at module level, so that
        # loading a config or the graph (which import this module's dataclasses) does not pay for it
        from filterpy.kalman import KalmanFilter

        self.config = config or CorrectionFilterConfig()
        self._kf = KalmanFilter(dim_x=12, dim_z=6)
        self._kf.F = np.eye(12)
        self._kf.H = _H.copy()
        self._initialised = False
        self._consecutive = 0
        self.rejected_total = 0
        self.reinitialised_total = 0
        self._time_s = 0.0  # the sum of predict()'s dt: the innovations' clock
        self._persistent = PersistentErrorEstimator(self.config.persistent_config(), self.drift_variance)
        self._position_from_receiver = False  # ... whose position was the telemetry's (pass-through)

    # ---- state ------------------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self._initialised

    @property
    def xi(self) -> FloatArray:
        """Current correction ``(x, y, z, rx, ry, rz)``, ``b + w`` (zeros before the first measurement)."""
        if not self._initialised:
            return np.zeros(6)
        return (_H @ np.asarray(self._kf.x, dtype=np.float64).reshape(12)).copy()

    @property
    def wander_xi(self) -> FloatArray:
        """The Gauss-Markov part ``w`` of the correction (zeros before the first measurement)."""
        if not self._initialised:
            return np.zeros(6)
        return np.asarray(self._kf.x, dtype=np.float64).reshape(12)[6:].copy()

    @property
    def correction(self) -> Pose:
        """The correction ``C`` (identity before the first measurement)."""
        return pose_from_xi(self.xi)

    @property
    def covariance(self) -> FloatArray:
        """6x6 state covariance, ``(x, y, z, rx, ry, rz)`` order (infinite diagonal before initialisation)."""
        if not self._initialised:
            return np.diag(np.full(6, np.inf))
        P = _H @ np.asarray(self._kf.P, dtype=np.float64) @ _H.T
        return 0.5 * (P + P.T)

    def carried_sigmas(self) -> tuple[float, float]:
        """(m, deg): the 1-sigma of the largest position axis and of the yaw that the corrected pose carries now,
        the persistent error (``persistent_sigma_*``) included (inf before the first measurement). For health's
        graceful degradation (:class:`companion.core.health.HealthInputs`); position and yaw map one to one to
        the vehicle (``apply_correction``), so no vehicle pose is needed."""
        if not self._initialised:
            return math.inf, math.inf
        P = self.covariance
        extra = self.persistent_variances()
        var_p = float(np.linalg.eigvalsh(P[:3, :3]).max()) + float(extra[:3].max())
        var_y = float(P[5, 5]) + float(extra[5])
        return math.sqrt(max(var_p, 0.0)), math.degrees(math.sqrt(max(var_y, 0.0)))

    def persistent_variances(self) -> FloatArray:
        """The persistent error's variances (x, y, z m^2; roll, pitch, yaw rad^2, at the vehicle) to add to the
        covariance this filter's correction carries (``persistent_model``)."""
        c = self.config
        if c.persistent_model == "constant":
            rp, yaw = math.radians(c.persistent_sigma_roll_pitch_deg), math.radians(c.persistent_sigma_yaw_deg)
            return np.array([c.persistent_sigma_position_m] * 3 + [rp, rp, yaw]) ** 2
        s = self._persistent.sigmas()
        pos = c.persistent_floor_receiver_position_m if self._position_from_receiver else float(s[0])
        return np.array([pos, pos, pos, s[1], s[1], s[2]]) ** 2

    def drift_variance(self, dt_s: float) -> FloatArray:
        """The variance (xi order) this filter's process model gives the change of the true offset over ``dt_s``:
        the random walk's ``q dt`` plus the wander's ``2 sigma^2 (1 - exp(-dt / tau))``."""
        q, s2 = self._process_variances()
        return q * dt_s + 2.0 * s2 * (1.0 - math.exp(-dt_s / self.config.wander_tau_s))

    def _process_variances(self) -> tuple[FloatArray, FloatArray]:
        """(xi order) the random walk's variance per second of ``b`` and the wander's stationary variance of ``w``."""
        c = self.config
        q = np.concatenate(
            [
                np.full(3, c.random_walk_translation_m_per_sqrt_s**2),
                np.full(3, np.radians(c.random_walk_rotation_deg_per_sqrt_s) ** 2),
            ]
        )
        rp, yaw = math.radians(c.wander_sigma_roll_pitch_deg), math.radians(c.wander_sigma_yaw_deg)
        return q, np.array([c.wander_sigma_position_m] * 3 + [rp, rp, yaw]) ** 2

    def _from_receiver(self, z: FloatArray, R: FloatArray) -> bool:
        """Whether a keyframe's position is the receiver's, vouched for better than the images: its correction has
        no position offset (the graph's pass-through) and its declared position sigma is below the persistent
        position floor (an RTK class, not a graph that kept the bare GPS/IMU pose of a standard receiver)."""
        return bool(
            np.max(np.abs(z[:3])) <= PASS_THROUGH_POSITION_M
            and float(np.max(np.diag(R)[:3])) < self.config.persistent_floor_position_m**2
        )

    @property
    def persistent_estimator(self) -> PersistentErrorEstimator:
        """The adaptive estimate (fed whatever ``persistent_model`` says; used only when ``adaptive``)."""
        return self._persistent

    def apply(self, T_world_body_telemetry: Pose) -> Pose:
        """The telemetry pose corrected by the current correction (:func:`apply_correction`)."""
        return apply_correction(self.correction, T_world_body_telemetry)

    # ---- filter steps -----------------------------------------------------------------------------
    def reset(self, correction_xi: np.ndarray, cov: np.ndarray) -> None:
        """Start again from ``correction_xi`` with covariance ``cov`` (6x6, xi order): all of it in the constant
        part ``b``, the wander ``w`` at zero and known (``cov`` covers the sum; ``w``'s uncertainty grows from
        there with its process noise). The persistent-error estimate pairs no keyframe across it."""
        z, R = _check_measurement(correction_xi, cov)
        self._set_state(z, R)
        self._persistent.break_chain()
        self._position_from_receiver = False  # a prior or a forced restart; update() says when it is the receiver's

    def _set_state(self, z: FloatArray, R: FloatArray) -> None:
        self._kf.x = np.concatenate([z, np.zeros(6)]).reshape(12, 1)
        P = np.zeros((12, 12))
        P[:6, :6] = R
        self._kf.P = P
        self._initialised = True
        self._consecutive = 0

    def predict(self, dt_s: float) -> None:
        """Prediction over ``dt_s`` seconds: random walk of ``b``, Gauss-Markov decay of ``w`` (no-op before the
        first measurement)."""
        require_finite("dt_s", dt_s)
        if dt_s < 0.0:
            raise ValidationError(f"correction filter dt_s must be >= 0, got {dt_s}")
        self._time_s += dt_s
        if not self._initialised or dt_s == 0.0:
            return
        c = self.config
        q, s2 = self._process_variances()
        phi = math.exp(-dt_s / c.wander_tau_s)
        F = np.eye(12)
        F[6:, 6:] *= phi
        Q = np.diag(np.concatenate([q * dt_s, s2 * (1.0 - phi * phi)]))
        if c.persistent_model == "adaptive" and self._position_from_receiver:
            # The carried position is the receiver's own (pass-through: the correction's position offset is zero):
            # its error is the receiver's at every instant, the sigma its keyframe brought, and does not grow.
            Q[[0, 1, 2, 6, 7, 8], [0, 1, 2, 6, 7, 8]] = 0.0
        self._kf.predict(F=F, Q=Q)

    def update(self, correction_xi: np.ndarray, cov: np.ndarray) -> GateResult:
        """Fuse one keyframe's correction, gated by a chi-square test on the innovation."""
        z, R = _check_measurement(correction_xi, cov)
        if not self._initialised:
            self.reset(z, R)
            self._position_from_receiver = self._from_receiver(z, R)
            self._persistent.add(self._time_s, z, R, position_measured=not self._position_from_receiver)
            return self._result(GateOutcome.INITIALISED, float("nan"))
        x = self.xi
        # Innovation on the manifold for the rotation part, so large corrections subtract correctly.
        y = np.concatenate([z[:3] - x[:3], so3_log(so3_exp(z[3:]) @ so3_exp(x[3:]).T)])
        S = self.covariance + R
        d2 = float(y @ np.linalg.solve(S, y))
        if d2 > self.config.gate_chi2:
            self._consecutive += 1
            self.rejected_total += 1
            if self._consecutive >= self.config.max_consecutive_rejections:
                log.warning(
                    "correction filter: %d consecutive rejections (last d2=%.1f): re-initialising",
                    self._consecutive,
                    d2,
                )
                n = self._consecutive
                self.reset(z, R)
                self._position_from_receiver = self._from_receiver(z, R)
                self.reinitialised_total += 1
                return GateResult(GateOutcome.REINITIALISED, d2, n, self.rejected_total, self.reinitialised_total)
            return self._result(GateOutcome.REJECTED, d2)
        self._consecutive = 0
        through = self._from_receiver(z, R)
        self._persistent.add(self._time_s, z, R, position_measured=not through)
        self._position_from_receiver = through
        if not self.config.fuse_keyframes:
            self._set_state(z, R)  # adopt: the chain of keyframes goes on
            return self._result(GateOutcome.ACCEPTED, d2)
        self._kf.update((x + y).reshape(6, 1), R=R)
        state = np.asarray(self._kf.x, dtype=np.float64).reshape(12)
        total = so3_log(so3_exp(state[3:6] + state[9:12]))  # keep the rotation vector canonical (|r| <= pi)
        state[3:6] = total - state[9:12]
        self._kf.x = state.reshape(12, 1)
        return self._result(GateOutcome.ACCEPTED, d2)

    def _result(self, outcome: GateOutcome, d2: float) -> GateResult:
        return GateResult(outcome, d2, self._consecutive, self.rejected_total, self.reinitialised_total)
