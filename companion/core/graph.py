"""The keyframe pose graph (paper III-C): GPS/IMU relative motion + image correspondences, solved by iSAM2.

One ``gtsam.Pose3`` per keyframe (``T_world_body``, world NED, key ``Symbol('x', i)``). Keyframe ``i`` gets:

- a prior from its GPS/IMU pose (first keyframe only; a graph restarted after a tracking loss may instead be
  seeded with the last trusted correction of that pose, :class:`GraphSeed`), or a relative-motion factor to
  keyframe ``i - 1`` from
  the GPS/IMU poses (paper eq. 2-3), sigmas ``beta^t`` (m) / ``beta^q`` (rad). Its rotation is the GPS/IMU
  relative rotation; its translation, by default (``relative_motion_frame = "world"``), is the GPS/IMU
  displacement in the world frame, expressed in the body frame of keyframe ``i - 1``'s *estimate*. An
  autopilot's local position comes from GNSS: its error does not turn with its heading error, so the
  displacement must not be rotated by it either, as ``T_gps[i-1]^-1 @ T_gps[i]`` would (a 2.5 deg heading
  error bends every 1 m step by 4 cm, systematically). ``"body"`` is the paper's dead-reckoning factor
  (right for its simulated evaluation, whose GPS/IMU poses are chains of body-frame steps);
- a tilt factor holding its roll and pitch to the autopilot's (``tilt_sigma_rad``; the autopilot levels its
  attitude with the accelerometers, so tilt stays within a fraction of a degree while heading and position
  drift: the images then correct position and heading, not a tilt they could only explain badly);
- one image factor holding its point and line correspondences (:mod:`companion.core.factors`). The samples of
  one line share most of their error (a CNN puts the whole line a pixel off, not each sample independently),
  so a line's samples are weighted as ``line_effective_samples`` independent measurements at most. The
  skeleton's lines and points are idealisations of thick bodies: the network finds the middle of what it sees
  (a blade's silhouette, the visible hub), which in perspective lies off the axis by a fraction of the body's
  width. Each correspondence's sigma therefore adds that metric uncertainty at its depth ``z``:
  ``sigma = sqrt(sigma_px^2 + (f * sigma_body_m / z)^2)``, ``sigma_body_m`` a fraction of the body's size
  (:class:`BodyWidths`, from the turbine description): a blade seen from 8 m weighs little, the tower from 30 m
  weighs fully.

**The keyframe step** (:meth:`KeyframeEstimator.add_keyframe`): predict the pose (previous estimate composed
with the GPS/IMU relative motion) and its covariance; ``measure(T_world_body_predicted)`` associates (the
active search, :func:`companion.core.search.find_correspondences`); the correspondences are fitted to this
keyframe alone against the prediction (:meth:`~KeyframeEstimator.local_fit`, a 6-DoF Gauss-Newton);
``local_association_iterations`` times re-associate at that fit (cheap); insert the keyframe into iSAM2 with
the fit as its initial value; then ``reassociation_iterations`` times re-associate at the iSAM2 estimate and
replace the keyframe's image factor (``removeFactorIndices``). With ``fixed_lag_keyframes`` or ``fixed_lag_s``
set, GTSAM's ``IncrementalFixedLagSmoother`` replaces iSAM2 (older keyframes are marginalised out: bounded
cost). :class:`BatchGaussNewton` is the paper's solver, the reference: the same front end and factors, the
whole graph re-solved by ``GaussNewtonOptimizer`` after every update.

**No jumps** (innovation gate): each association's local fit must be a plausible correction of the prediction,
chi2 (6 DoF, against the predicted covariance) at most ``innovation_gate_chi2``; otherwise the correspondences
are refused (``image_rejected``) and the keyframe follows the GPS/IMU chain. The predicted covariance grows
while measurements are refused or missing, so a real correction is accepted once the evidence is consistent.

**Degenerate geometry.** NaN/inf in any input raise :class:`~companion.errors.ValidationError` before the
graph is touched; a line whose matched samples run within ``min_line_search_angle_deg`` of its search
direction (nearly parallel: positions along it are arbitrary) is dropped; with fewer than
``min_correspondences`` left there is no image factor at all: the keyframe follows the GPS/IMU chain and its
covariance grows by one relative-motion step. A keyframe is reported ``degenerate`` when the image cannot fix
all 6 degrees of freedom: no image factor, or an image information matrix with condition number above
``max_image_condition`` (:meth:`~KeyframeEstimator.image_condition`; e.g. only the tower in view: translation
along it and the orbit about it are unobserved). The unobserved directions then follow the GPS/IMU chain, and
the covariance says so.

**Covariance** (:func:`px4_pose_covariance`): GTSAM's marginal of a Pose3 is over the body-frame tangent
``[omega_b, v_b]``. To first order the world position error is ``R v_b`` and the world-frame attitude error is
``R omega_b``; that is mapped to roll/pitch/yaw (Z-Y-X, MAVLink) by the inverse of the Euler-rate matrix ``E``
with ``omega_world = E [droll, dpitch, dyaw]``, ``E = [Rz Ry e_x, Rz e_y, e_z]``. Result in
VISION_POSITION_ESTIMATE order: x, y, z (m, NED), roll, pitch, yaw (rad).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics
from companion.core.correction_filter import apply_correction
from companion.core.factors import (
    DEFAULT_ROBUST_K,
    ImageKernel,
    ImageMeasurements,
    LineResidual,
    RobustLoss,
    drift_rate_factor,
    from_gtsam_pose,
    image_factor,
    pose_prior_factor,
    pose_sigmas,
    prepare_measurements,
    relative_motion_factor,
    reprojection_errors,
    tilt_factor,
    to_gtsam_pose,
)
from companion.core.frames import FloatArray, Pose, euler_rpy_from_rotation
from companion.core.search import Correspondences
from companion.core.skeleton import LINE_CLASSES, LineClass, TurbineAppearance
from companion.errors import ConfigError, ValidationError, require_finite

if TYPE_CHECKING:
    import gtsam

log = logging.getLogger(__name__)

#: Keyframe ``i`` is the GTSAM variable ``Symbol('x', i)``.
_KEY_CHAR = "x"
#: Sigma of a prior axis left free (metres or rad): a million times looser than anything the graph measures.
_UNCONSTRAINED = 1e6


#: Skeleton points and lines of which a turbine has exactly one (base, top, hub; tower, tower top to hub).
SINGLE_INSTANCE_POINTS = (0, 1, 2)
SINGLE_INSTANCE_LINES = (0, 1)


def relative_motion(
    T_world_body_gps_prev: Pose, T_world_body_gps: Pose, T_world_body_prev: Pose, frame: RelativeMotionFrame
) -> Pose:
    """The relative-motion measurement from keyframe ``i - 1`` to ``i`` (body frame of ``i - 1``).

    Rotation: the GPS/IMU relative rotation. Translation: with ``WORLD``, the GPS/IMU world displacement
    expressed in the body frame of ``T_world_body_prev`` (the previous keyframe's estimate), so
    ``T_world_body_prev @ rel`` moves by exactly the GPS/IMU displacement whatever the GPS/IMU heading error;
    with ``BODY``, ``T_gps_prev^-1 @ T_gps``.
    """
    if frame is RelativeMotionFrame.BODY:
        return T_world_body_gps_prev.inverse() @ T_world_body_gps
    return Pose(
        T_world_body_gps_prev.R.T @ T_world_body_gps.R,
        T_world_body_prev.R.T @ (T_world_body_gps.t - T_world_body_gps_prev.t),
    )


def single_instance_subset(corr: Correspondences) -> Correspondences:
    """The correspondences of the landmarks of which the turbine has one (not the blades and their tips).

    ``corr`` must be well formed (as :meth:`_PoseGraphEstimator.measurements` checks)."""
    return corr.subset(
        np.isin(np.asarray(corr.point_index), SINGLE_INSTANCE_POINTS),
        np.isin(np.asarray(corr.line_index), SINGLE_INSTANCE_LINES),
    )


def keyframe_key(index: int) -> int:
    """GTSAM key of keyframe ``index``."""
    import gtsam

    return int(gtsam.symbol(_KEY_CHAR, index))


def keyframe_index(key: int) -> int:
    import gtsam

    return int(gtsam.Symbol(key).index())


#: ``measure(T_world_body) -> Correspondences``: the association step, called at the predicted/updated pose.
MeasureFn = Callable[[Pose], Correspondences]


class RelativeMotionFrame(StrEnum):
    """How the relative-motion factor takes the GPS/IMU translation between two keyframes."""

    #: The GPS/IMU displacement in the world frame (GNSS positions), turned into the previous keyframe's
    #: estimated body frame: the heading error of the GPS/IMU attitude does not bend it (the default).
    WORLD = "world"
    #: ``T_gps[i-1]^-1 @ T_gps[i]``: the displacement in the GPS/IMU body frame (dead reckoning; the paper).
    BODY = "body"


@dataclass(frozen=True)
class GraphSeed:
    """Where a restarted graph begins: its first keyframe's prior is the correction applied to its GPS/IMU
    pose (:func:`companion.core.correction_filter.apply_correction`).

    ``correction`` (:func:`~companion.core.correction_filter.correction_from_poses`: rotation at the vehicle,
    position offset in world NED) as last trusted before the restart, with the 1-sigma
    uncertainty (metres, radians; isotropic) it has grown to since. GPS/IMU errors change slowly, so after a
    loss of seconds this is a far better start than the bare GPS/IMU pose (metres off late in a flight).
    """

    correction: Pose
    sigma_translation_m: float
    sigma_rotation_rad: float

    def __post_init__(self) -> None:
        if not isinstance(self.correction, Pose):
            raise ValidationError(f"graph seed correction must be a Pose, got {type(self.correction).__name__}")
        require_finite("graph seed sigmas", [self.sigma_translation_m, self.sigma_rotation_rad])
        if self.sigma_translation_m <= 0.0 or self.sigma_rotation_rad <= 0.0:
            raise ValidationError(
                f"graph seed sigmas must be positive, got {self.sigma_translation_m} m / {self.sigma_rotation_rad} rad"
            )


@dataclass(frozen=True)
class GraphConfig:
    """Pose-graph settings (the paper's symbols in comments). Sigmas are standard deviations."""

    #: The GPS/IMU relative motion between keyframes: position smoothed with the velocity (metres), attitude
    #: integrated from the gyros (~0.1 deg per step: heading drifts by degrees per minute, not per step). Taken
    #: as a world-frame displacement it carries no heading error, only the GNSS drift since the last keyframe
    #: and what the smoother leaves of the GPS noise: a few centimetres. 0.03 m, measured on nine SITL flights
    #: (v4, against 0.1 m, the value for body-frame steps, which the heading error bent): position -11 %,
    #: attitude -9 %; 0.015 m and 0.05 m gave -7 % and -6 %. With 0.1 m a network's offset that persists for a
    #: few seconds (a weakly seen stretch of the inspection) dragged the chain along with it.
    odom_sigma_translation_m: float = 0.03  # beta^t, per keyframe step
    odom_sigma_rotation_rad: float = 0.002  # beta^q, per keyframe step
    #: How fast the rate of the GPS/IMU position error may change (m/s per sqrt(s); None: no drift-rate factor,
    #: the paper's graph). GNSS/INS position errors drift smoothly over tens of seconds, so the correction's rate
    #: seen over the last keyframes carries on (:func:`companion.core.factors.drift_rate_factor`): where the
    #: images fix a direction weakly, the chain follows the drift's trend instead of holding a constant offset.
    #: The factor assumes an integrated random walk (a drifting velocity bias). Off by default: on the errors
    #: of a real GNSS/INS (an offset present from take-off that wanders as a Gauss-Markov process, with steps;
    #: ``sitl`` profiles ``realistic``, ``harsh``) it extrapolates a rate that is not there: 0.003 against
    #: none, three scenarios x 40 s offline, position 0.76 vs 0.54 m (realistic, worse on all three), 2.10 vs
    #: 1.59 m (harsh, default scenario), attitude 0.59 vs 0.62 deg. On the model it assumes (``benign``) 0.003 was
    #: -10 % position on nine flights (README): set it there, or from your vehicle's logs if its correction
    #: drifts at a steady rate.
    drift_rate_sigma_m_per_s_sqrt_s: float | None = None
    #: The frame of the relative motion's translation (see the module docstring).
    relative_motion_frame: RelativeMotionFrame = RelativeMotionFrame.WORLD
    #: The first keyframe's prior around its GPS/IMU pose: the frame offset's prior, as the correction filter's
    #: (``[filter] prior_sigma_*``: a standard GNSS's origin offset plus the turbine's survey, 3 m; the compass
    #: and the nacelle's yaw, 3 deg). 1 m (the earlier value) refused a first lock from a realistic offset.
    prior_sigma_translation_m: float = 3.0
    prior_sigma_rotation_rad: float = 0.05
    #: Pixel precision of the shipped CNN's peaks (heatmap pixels; points median ~3.4 px, lines ~1 px).
    point_sigma_px: float = 4.0  # beta^p
    line_sigma_px: float = 1.5  # beta^q of the line correspondences
    #: Sigma (px) of a tower or blade sample where another body's projection passes near
    #: (``Correspondences.line_ambiguous``): the network's response there may be the other body's, and the edge
    #: refinement leaves it alone. Measured at the true pose with v4 on two SITL flights: RMS 2.0-3.3 px
    #: against 0.8-1.7 px for the other unrefined samples and 0.3-0.9 px for refined ones. 3 px on nine flights
    #: (against line_sigma_px for all): attitude -10 %, position unchanged (+0.5 %) (None: line_sigma_px).
    ambiguous_line_sigma_px: float | None = 3.0
    #: Roll/pitch prior on every keyframe from its GPS/IMU attitude (rad; None: none, the paper's graph).
    tilt_sigma_rad: float | None = 0.01
    #: A weak prior on every keyframe from its own GPS/IMU pose (metres, rad; None: none, the paper's graph,
    #: where only the first keyframe has one). Where the images fix a direction weakly (the tower alone in
    #: view: its column trades heading against sideways position), a small consistent bias of the network
    #: would otherwise move the whole chain along that direction, anchored only by the first prior.
    telemetry_sigma_translation_m: float | None = None
    telemetry_sigma_rotation_rad: float | None = None
    #: How long the GPS/IMU error stays correlated (seconds; None: white, each keyframe's prior independent). A
    #: GNSS/INS error is an offset that wanders with a time constant of tens of seconds to minutes (the
    #: correction filter's ``wander_tau_s``): a keyframe ``dt`` after the previous one brings only ``dt / tau`` of
    #: an independent fix, so its prior's sigmas are scaled by ``sqrt(tau / dt)``. Otherwise a hundred keyframes
    #: pin the pose to the telemetry ten times tighter than its error, and the weakly seen directions (the tower
    #: alone: along it and around it) keep the GPS/IMU offset with a covariance that denies it.
    telemetry_correlation_s: float | None = 60.0
    #: A line with n matched samples counts as at most this many independent ones: each sample's sigma is
    #: scaled by sqrt(n / line_effective_samples) when n is larger (None: every sample independent, the paper).
    line_effective_samples: float | None = 4.0
    #: How far (1 sigma) the visible middle of each body may lie off its skeleton line or point, as a fraction
    #: of the body's size (0: an ideal thin skeleton, as the paper and the oracle heatmaps assume). A round
    #: tower's silhouette is centred on its axis; a blade's (flat, elliptic) and the nacelle's are not, seen
    #: obliquely; the hub centre and the tower top are inside bodies. For a 2 MW turbine: 0.1 m (tower),
    #: 0.8 m (nacelle), 0.1 m (blade), 0.5 m (points). The blade's was 0.125 chords (0.4 m), set with v1 before
    #: the edge refinement put blade samples on the silhouette's middle; with v4 and edges on, 0.03 chords,
    #: measured on nine SITL flights: position -12 %, attitude -2 % (0.06: -9 %, -3 %).
    tower_axis_sigma_diameters: float = 0.03  # of the tower's mean diameter
    nacelle_axis_sigma_heights: float = 0.22  # of the nacelle's height
    blade_axis_sigma_chords: float = 0.03  # of the blade's root chord
    point_body_sigma_hub_diameters: float = 0.16  # of the hub's diameter
    #: How well the turbine description's nacelle yaw is known (deg, 1 sigma; None: exactly). It turns with the
    #: wind, and the yaw a SCADA log or a survey gives is good to a few degrees: the rotor's samples, r metres
    #: from the tower's axis, are then r * sigma off (a blade tip at 45 m: 2.4 m for 3 deg), while the round
    #: tower is not. Needs the tower's position (``BodyWidths.tower_axis_ne_m``; the pipeline gives it).
    nacelle_yaw_sigma_deg: float | None = 3.0
    robust_loss: RobustLoss = RobustLoss.HUBER
    #: Robust threshold in sigmas (None: the usual 95 % efficiency constant of the loss).
    robust_k: float | None = None
    #: Point-to-line by default: a line match observes only the offset across the line (see the paper eval).
    line_residual: LineResidual = LineResidual.POINT_TO_LINE
    #: Re-associations at the keyframe's own fit (image + prediction, see ``local_fit``) before it enters the
    #: graph (cheap: no solver update), then re-associations at the graph's estimate, each replacing the image
    #: factor through ``removeFactorIndices``.
    local_association_iterations: int = 1
    reassociation_iterations: int = 1
    #: When the first association of a keyframe (at the GPS/IMU prediction) is to be fitted, fit first only the
    #: landmarks of which the turbine has one (tower base, top, hub; tower and nacelle lines), then associate
    #: everything at that fit. The three blades share a class and are associated by proximity: a prediction
    #: tens of degrees off can lay one blade's projection on another's (the paper eval's 10 deg/node cells).
    #: Off: one association of all classes at the prediction (the live app's predictions are within ~1 deg).
    single_instance_first: bool = False
    #: Sigma floor (px) of the first association of each keyframe, made at the GPS/IMU prediction: found that
    #: far from the truth, a correspondence may belong to a neighbouring line or tip. The fit it gives only
    #: seeds the re-associations, which use the sigmas above (None: no floor; set it when those sigmas are far
    #: below a pixel, as for the paper eval's error-free heatmaps).
    prediction_sigma_px: float | None = None
    min_correspondences: int = 3
    #: Drop a line whose matched samples run within this angle of the search direction.
    min_line_search_angle_deg: float = 30.0
    #: After its update, a keyframe whose correspondences still miss its estimate by more than this RMS
    #: (heatmap pixels: points by distance, lines along their normal) loses its image factor and follows the
    #: GPS/IMU chain (None: no check). Catches network outputs no pose near the prediction explains, which
    #: would otherwise drag the graph (a CNN fits to ~2 px where it sees the turbine right).
    max_fit_rms_px: float | None = 4.0
    #: Refuse a keyframe's correspondences whose correction of the prediction has a larger chi2 (6 DoF)
    #: against the predicted covariance (None: no gate).
    innovation_gate_chi2: float | None = 50.0
    #: Re-lock: when this many consecutive keyframes had their images refused (innovation gate or fit check)
    #: and the corrections the gate's fits asked for agree with each other (within ``relock_consistency_m`` plus
    #: a fifth of their size, and 1 deg; outliers disagree), the chain is what is wrong (a GNSS step or an EKF
    #: reset carried into it: 0.5-3 m), not the images: the pipeline restarts the graph from the GPS/IMU pose
    #: with the first keyframe's prior (``prior_sigma_*``), and the images place it again (None: never). 4
    #: keyframes: about 1 s at the default rate, well within the carried correction's trust (``[health]``).
    relock_after_refusals: int | None = 4
    relock_consistency_m: float = 0.3
    #: ... and, whatever the covariance says, a correction larger than these (a sanity limit).
    max_correction_m: float = 20.0
    max_correction_rad: float = 0.6
    #: Degenerate above this condition number of the image information (see ``image_condition``).
    max_image_condition: float = 1e5
    #: Points nearer than this in front of the camera are ignored at a linearisation point.
    min_depth_m: float = 0.2
    #: iSAM2 relinearises a keyframe whose update exceeds these (rotation rad, translation m).
    relinearize_threshold_rad: float = 1e-2
    relinearize_threshold_m: float = 5e-2
    relinearize_skip: int = 1
    #: Only the newest N keyframes are relinearised by iSAM2 (older ones keep their linearisation point; None:
    #: all). Bounds the cost of an update on long flights.
    relinearize_window_keyframes: int | None = 20
    #: Fixed-lag smoothing window, in keyframes or seconds (at most one; neither = full iSAM2).
    fixed_lag_keyframes: int | None = None
    fixed_lag_s: float | None = None
    #: Batch Gauss-Newton stopping rule.
    batch_max_iterations: int = 50
    batch_relative_error_tol: float = 1e-10

    def __post_init__(self) -> None:
        fields = {
            "odom_sigma_translation_m": self.odom_sigma_translation_m,
            "odom_sigma_rotation_rad": self.odom_sigma_rotation_rad,
            "prior_sigma_translation_m": self.prior_sigma_translation_m,
            "prior_sigma_rotation_rad": self.prior_sigma_rotation_rad,
            "point_sigma_px": self.point_sigma_px,
            "line_sigma_px": self.line_sigma_px,
            "max_image_condition": self.max_image_condition,
            "max_correction_m": self.max_correction_m,
            "max_correction_rad": self.max_correction_rad,
        }
        for name, v in fields.items():
            if not (np.isfinite(v) and v > 0.0):
                raise ConfigError(f"graph config {name} must be positive and finite, got {v}")
        if self.innovation_gate_chi2 is not None and not self.innovation_gate_chi2 > 0.0:
            raise ConfigError(f"graph config innovation_gate_chi2 must be positive, got {self.innovation_gate_chi2}")
        for name, v in (
            ("tower_axis_sigma_diameters", self.tower_axis_sigma_diameters),
            ("nacelle_axis_sigma_heights", self.nacelle_axis_sigma_heights),
            ("blade_axis_sigma_chords", self.blade_axis_sigma_chords),
            ("point_body_sigma_hub_diameters", self.point_body_sigma_hub_diameters),
        ):
            if not (np.isfinite(v) and v >= 0.0):
                raise ConfigError(f"graph config {name} must be >= 0 and finite, got {v}")
        for name, opt in (
            ("tilt_sigma_rad", self.tilt_sigma_rad),
            ("drift_rate_sigma_m_per_s_sqrt_s", self.drift_rate_sigma_m_per_s_sqrt_s),
            ("telemetry_sigma_translation_m", self.telemetry_sigma_translation_m),
            ("telemetry_sigma_rotation_rad", self.telemetry_sigma_rotation_rad),
            ("telemetry_correlation_s", self.telemetry_correlation_s),
            ("nacelle_yaw_sigma_deg", self.nacelle_yaw_sigma_deg),
            ("line_effective_samples", self.line_effective_samples),
            ("ambiguous_line_sigma_px", self.ambiguous_line_sigma_px),
            ("max_fit_rms_px", self.max_fit_rms_px),
            ("prediction_sigma_px", self.prediction_sigma_px),
        ):
            if opt is not None and not (np.isfinite(opt) and opt > 0.0):
                raise ConfigError(f"graph config {name} must be positive and finite, got {opt}")
        if self.robust_k is not None and not (np.isfinite(self.robust_k) and self.robust_k > 0.0):
            raise ConfigError(f"graph config robust_k must be positive, got {self.robust_k}")
        if not 0 <= self.reassociation_iterations <= 20:
            raise ConfigError(
                f"graph config reassociation_iterations must be within [0, 20], got {self.reassociation_iterations}"
            )
        if not 0 <= self.local_association_iterations <= 20:
            raise ConfigError(
                "graph config local_association_iterations must be within [0, 20], "
                f"got {self.local_association_iterations}"
            )
        if self.min_correspondences < 1:
            raise ConfigError(f"graph config min_correspondences must be >= 1, got {self.min_correspondences}")
        if self.relock_after_refusals is not None and self.relock_after_refusals < 2:
            raise ConfigError(f"graph config relock_after_refusals must be >= 2, got {self.relock_after_refusals}")
        if not (np.isfinite(self.relock_consistency_m) and self.relock_consistency_m > 0.0):
            raise ConfigError(f"graph config relock_consistency_m must be positive, got {self.relock_consistency_m}")
        if not 0.0 <= self.min_line_search_angle_deg < 90.0:
            raise ConfigError(
                f"graph config min_line_search_angle_deg must be within [0, 90), got {self.min_line_search_angle_deg}"
            )
        for name, v in (
            ("relinearize_threshold_rad", self.relinearize_threshold_rad),
            ("relinearize_threshold_m", self.relinearize_threshold_m),
        ):
            if not (np.isfinite(v) and v >= 0.0):
                raise ConfigError(f"graph config {name} must be >= 0, got {v}")
        if self.relinearize_window_keyframes is not None and self.relinearize_window_keyframes < 2:
            raise ConfigError(
                f"graph config relinearize_window_keyframes must be >= 2, got {self.relinearize_window_keyframes}"
            )
        if self.relinearize_skip < 1:
            raise ConfigError(f"graph config relinearize_skip must be >= 1, got {self.relinearize_skip}")
        if self.fixed_lag_keyframes is not None and self.fixed_lag_s is not None:
            raise ConfigError("graph config: set fixed_lag_keyframes or fixed_lag_s, not both")
        if self.fixed_lag_keyframes is not None and self.fixed_lag_keyframes < 2:
            raise ConfigError(f"graph config fixed_lag_keyframes must be >= 2, got {self.fixed_lag_keyframes}")
        if self.fixed_lag_s is not None and not (np.isfinite(self.fixed_lag_s) and self.fixed_lag_s > 0.0):
            raise ConfigError(f"graph config fixed_lag_s must be positive, got {self.fixed_lag_s}")
        if self.min_depth_m <= 0.0:
            raise ConfigError(f"graph config min_depth_m must be positive, got {self.min_depth_m}")
        if self.batch_max_iterations < 1:
            raise ConfigError("graph config batch_max_iterations must be >= 1")

    @property
    def robust_threshold(self) -> float:
        return DEFAULT_ROBUST_K[self.robust_loss] if self.robust_k is None else float(self.robust_k)

    @property
    def fixed_lag(self) -> bool:
        return self.fixed_lag_keyframes is not None or self.fixed_lag_s is not None


#: The paper's graph (III-C) with ideal measurements: no tilt factor, every line sample an independent 1-px
#: measurement of a thin skeleton, loose rotation factors. Its simulated evaluation corrupts all three rotation
#: axes alike (so there the autopilot's tilt is no better than its heading) and renders exact heatmaps.
PAPER_GRAPH = GraphConfig(
    prior_sigma_translation_m=1.0,
    nacelle_yaw_sigma_deg=None,
    odom_sigma_translation_m=0.1,
    odom_sigma_rotation_rad=0.035,
    drift_rate_sigma_m_per_s_sqrt_s=None,
    prior_sigma_rotation_rad=0.1,
    point_sigma_px=1.0,
    line_sigma_px=1.0,
    tilt_sigma_rad=None,
    line_effective_samples=None,
    ambiguous_line_sigma_px=None,
    tower_axis_sigma_diameters=0.0,
    nacelle_axis_sigma_heights=0.0,
    blade_axis_sigma_chords=0.0,
    point_body_sigma_hub_diameters=0.0,
    max_fit_rms_px=None,
    relative_motion_frame=RelativeMotionFrame.BODY,
)


@dataclass(frozen=True)
class BodyWidths:
    """Sizes (m) of the turbine's bodies that scale the off-axis sigmas (:class:`GraphConfig`): the tower's
    mean diameter, the nacelle's height, a blade's root chord, the hub's diameter."""

    tower_m: float
    nacelle_m: float
    blade_m: float
    hub_m: float
    #: Where the tower's axis stands (north, east; m, world NED), for the nacelle yaw's uncertainty
    #: (``GraphConfig.nacelle_yaw_sigma_deg``; None: not known, not added).
    tower_axis_ne_m: tuple[float, float] | None = None

    @classmethod
    def of(cls, appearance: TurbineAppearance, tower_axis_ne_m: tuple[float, float] | None = None) -> BodyWidths:
        a = appearance
        return cls(
            0.5 * (a.tower_base_diameter_m + a.tower_top_diameter_m),
            a.nacelle_height_m,
            a.blade_root_chord_m,
            a.hub_diameter_m,
            tower_axis_ne_m,
        )


@dataclass(frozen=True)
class KeyframeResult:
    """The estimate of one keyframe right after it was added (what goes to the autopilot).

    ``covariance_6x6``: x, y, z (m, NED), roll, pitch, yaw (rad) — VISION_POSITION_ESTIMATE order.
    ``n_points`` / ``n_lines``: correspondences in the final image factor (0 when none was added);
    ``image_condition``: see :meth:`KeyframeEstimator.image_condition` (inf without an image factor);
    ``image_rejected``: the correspondences were refused by the innovation gate (chi2 ``innovation_chi2`` of
    the correction they asked for, against the predicted covariance) or by the post-fit check
    (``max_fit_rms_px``); ``solver_failure``: the solver threw on this keyframe's image factor (e.g. an
    indeterminate system), which was dropped and the graph re-solved. ``solve_time_s``: time spent in the graph
    (factor building, updates, covariance), ``measure()`` excluded; ``measure_time_s``: time spent in
    ``measure()``. ``T_world_body_refused``: when ``image_rejected`` by the innovation gate, the pose this
    keyframe's image alone asked for (its local fit; for diagnostics and scoring: how long good corrections
    were refused), else None.
    """

    index: int
    time_usec: int
    T_world_body: Pose
    T_world_body_predicted: Pose
    covariance_6x6: FloatArray
    n_points: int
    n_lines: int
    degenerate: bool
    image_rejected: bool
    solver_failure: bool
    innovation_chi2: float
    image_condition: float
    solve_time_s: float
    measure_time_s: float
    associations: int
    T_world_body_refused: Pose | None = None


# ---- covariance -----------------------------------------------------------------------------------
def px4_pose_covariance(T_world_body: Pose, marginal_rot_trans: FloatArray) -> FloatArray:
    """GTSAM Pose3 marginal (``[omega_b, v_b]`` order) -> covariance of (x, y, z, roll, pitch, yaw).

    See the module docstring. Pitch is clamped to +-89.9 deg for the Euler-rate inverse (gimbal lock).
    """
    S = np.asarray(marginal_rot_trans, dtype=np.float64).reshape(6, 6)
    R = T_world_body.R
    A = np.zeros((6, 6))
    A[:3, 3:] = R  # world position error = R v_b
    A[3:, :3] = R  # world attitude error = R omega_b
    roll, pitch, yaw = euler_rpy_from_rotation(R)
    pitch = float(np.clip(pitch, -np.radians(89.9), np.radians(89.9)))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    # omega_world = E [droll, dpitch, dyaw]: columns Rz(yaw) Ry(pitch) e_x, Rz(yaw) e_y, e_z.
    E = np.array([[cy * cp, -sy, 0.0], [sy * cp, cy, 0.0], [-sp, 0.0, 1.0]])
    B = np.eye(6)
    B[3:, 3:] = np.linalg.inv(E)
    M = B @ A
    C = M @ S @ M.T
    return 0.5 * (C + C.T)


# ---- backends -------------------------------------------------------------------------------------
class _Backend:
    def update(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        timestamp: float | None,
    ) -> list[int]:
        raise NotImplementedError

    def estimate(self, key: int) -> gtsam.Pose3:
        raise NotImplementedError

    def estimates(self) -> dict[int, gtsam.Pose3]:
        raise NotImplementedError

    def marginal(self, key: int) -> FloatArray:
        raise NotImplementedError

    def iterate(self) -> None:
        """One more relinearise-and-solve step (no new factors)."""
        raise NotImplementedError

    def holds(self, key: int) -> bool:
        """Whether ``key`` is still a variable (a fixed-lag smoother marginalises old ones)."""
        return True

    def rebuild(self, values: gtsam.Values, exclude: list[int]) -> None:
        """Recover from a solver failure: re-solve without the ``exclude`` factors, from ``values``."""
        raise ValidationError("the fixed-lag smoother cannot recover from a failed solve (use full iSAM2)")


def _isam2_params(config: GraphConfig) -> gtsam.ISAM2Params:
    import gtsam

    p = gtsam.ISAM2Params()
    thr = gtsam.ISAM2ThresholdMap()
    thr.insert((_KEY_CHAR, np.array([config.relinearize_threshold_rad] * 3 + [config.relinearize_threshold_m] * 3)))
    p.setRelinearizeThreshold(thr)
    p.relinearizeSkip = config.relinearize_skip
    p.findUnusedFactorSlots = False  # keep factor indices stable (they identify image factors to replace)
    # Check only the cliques whose solution changed for relinearisation, not every variable: O(changed), not
    # O(flight length), per update.
    p.enablePartialRelinearizationCheck = True
    return p


class _SolverFailureError(Exception):
    """A backend update threw (e.g. GTSAM's IndeterminateLinearSystemException) while adding ``new_ids``."""

    def __init__(self, message: str, new_ids: list[int]) -> None:
        super().__init__(message)
        self.new_ids = new_ids


class _Isam2Backend(_Backend):
    """iSAM2 with stable factor ids (its own factor indices change when it has to be rebuilt).

    With ``relinearize_window_keyframes`` set, keyframes that old keep their linearisation point
    (``noRelinKeys``): their estimates still move with the linear solution, but a late correction no longer
    relinearises (and re-eliminates) hundreds of old keyframes at once. That bounds the cost per update.
    """

    def __init__(self, config: GraphConfig) -> None:
        import gtsam

        self._params = _isam2_params(config)
        self._set_isam(gtsam.ISAM2(self._params))
        self._window = config.relinearize_window_keyframes
        # One update-parameter object for the whole flight: its ``noRelinKeys`` (the keys outside the
        # relinearisation window) grows by push_back in place. Assigning a KeyList copies it (O(flight length)
        # per update), and a std::list's size() is O(length) in this build: count the frozen keys here.
        self._uparams = gtsam.ISAM2UpdateParams()
        self._uparams.noRelinKeys = gtsam.KeyList()
        self._frozen = self._uparams.noRelinKeys  # a reference into _uparams (pybind11 reference_internal)
        self._n_frozen = 0
        self._keys: list[int] = []  # every variable key, in insertion order
        self._store: dict[int, gtsam.NonlinearFactor] = {}  # id -> factor, every factor in the graph
        self._to_isam: dict[int, int] = {}  # id -> iSAM2 factor index
        self._next_id = 0

    def _set_isam(self, isam: gtsam.ISAM2) -> None:
        """Use ``isam``, holding a Python reference to its linearisation point.

        The image factors are ``gtsam.CustomFactor``: GTSAM calls back into Python with the Values it
        linearises at, its own ``theta_`` (every keyframe). pybind11 copies a C++ object it passes to Python
        unless a Python object already wraps that very object; ``getLinearizationPoint()`` returns such a
        wrapper (a reference, not a copy), and while it lives every callback receives it instead of a fresh
        copy of all the keyframes (0.5 ms per image-factor linearisation at 3,600 keyframes: the O(flight
        length) part of an update). Nothing else changes.
        """
        self._isam = isam
        self._theta = isam.getLinearizationPoint()

    def update(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        timestamp: float | None,
    ) -> list[int]:
        isam_remove = [self._to_isam.pop(i) for i in remove]
        for i in remove:
            del self._store[i]
        ids = list(range(self._next_id, self._next_id + factors.size()))
        self._next_id += factors.size()
        for j, i in enumerate(ids):
            self._store[i] = factors.at(j)
        self._keys.extend(int(k) for k in values.keys())  # noqa: SIM118 (gtsam.Values)
        if self._window is not None:
            while self._n_frozen < len(self._keys) - self._window:
                self._frozen.push_back(self._keys[self._n_frozen])
                self._n_frozen += 1
        try:
            if self._n_frozen:
                self._uparams.removeFactorIndices = isam_remove
                res = self._isam.update(factors, values, self._uparams)
            else:
                res = self._isam.update(factors, values, isam_remove)
        except RuntimeError as exc:
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
            raise _SolverFailureError(msg, ids) from exc
        for i, idx in zip(ids, res.getNewFactorsIndices(), strict=True):
            self._to_isam[i] = int(idx)
        return ids

    def rebuild(self, values: gtsam.Values, exclude: list[int]) -> None:
        """A fresh iSAM2 over every stored factor but ``exclude``, initialised at ``values``."""
        import gtsam

        for i in exclude:
            self._store.pop(i, None)
        ids = sorted(self._store)
        graph = gtsam.NonlinearFactorGraph()
        for i in ids:
            graph.add(self._store[i])
        self._set_isam(gtsam.ISAM2(self._params))
        try:
            res = self._isam.update(graph, values)
        except RuntimeError:
            # Cholesky refuses a nearly indeterminate system (a long run of keyframes without image factors
            # under loose rotation odometry leaves directions with ~1e-11 relative information); QR solves it.
            log.warning("pose graph rebuild: Cholesky failed; solving with QR from now on")
            self._params.setFactorization("QR")
            self._set_isam(gtsam.ISAM2(self._params))
            try:
                res = self._isam.update(graph, values)
            except RuntimeError as exc:
                msg = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
                raise ValidationError(
                    f"pose graph solve failed even after dropping the offending factors: {msg}"
                ) from exc
        self._to_isam = {i: int(idx) for i, idx in zip(ids, res.getNewFactorsIndices(), strict=True)}

    def estimate(self, key: int) -> gtsam.Pose3:
        return self._isam.calculateEstimatePose3(key)

    def estimates(self) -> dict[int, gtsam.Pose3]:
        v = self._isam.calculateEstimate()
        return {int(k): v.atPose3(k) for k in v.keys()}  # noqa: SIM118 (gtsam.Values)

    def marginal(self, key: int) -> FloatArray:
        return np.asarray(self._isam.marginalCovariance(key))

    def iterate(self) -> None:
        import gtsam

        self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [])


class _FixedLagBackend(_Backend):
    def __init__(self, config: GraphConfig) -> None:
        import gtsam

        # Timestamps are keyframe indices (window in keyframes) or seconds. The smoother keeps keys whose
        # timestamp is within ``lag`` of the newest; a window of N keyframes is a lag of N - 1 index steps.
        lag = (
            float(config.fixed_lag_keyframes - 1)
            if config.fixed_lag_keyframes is not None
            else float(config.fixed_lag_s or 0.0)
        )
        self._smoother = gtsam.IncrementalFixedLagSmoother(lag, _isam2_params(config))
        # See _Isam2Backend._set_isam: image-factor callbacks then get this object, not a copy of the window.
        self._theta = self._smoother.getLinearizationPoint()

    def update(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        timestamp: float | None,
    ) -> list[int]:
        keys = list(values.keys())  # noqa: SIM118 (gtsam.Values)
        stamps = {int(k): float(timestamp) for k in keys} if timestamp is not None else {}
        try:
            self._smoother.update(factors, values, stamps, remove)
        except RuntimeError as exc:
            raise _SolverFailureError(str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc), []) from exc
        return [int(i) for i in self._smoother.getISAM2Result().getNewFactorsIndices()]

    def estimate(self, key: int) -> gtsam.Pose3:
        return self._smoother.calculateEstimatePose3(key)

    def holds(self, key: int) -> bool:
        return bool(self._theta.exists(key))

    def estimates(self) -> dict[int, gtsam.Pose3]:
        v = self._smoother.calculateEstimate()
        return {int(k): v.atPose3(k) for k in v.keys()}  # noqa: SIM118 (gtsam.Values)

    def marginal(self, key: int) -> FloatArray:
        return np.asarray(self._smoother.marginalCovariance(key))

    def iterate(self) -> None:
        import gtsam

        self._smoother.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, [])


class _BatchBackend(_Backend):
    def __init__(self, config: GraphConfig) -> None:
        import gtsam

        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._params = gtsam.GaussNewtonParams()
        self._params.setMaxIterations(config.batch_max_iterations)
        self._params.setRelativeErrorTol(config.batch_relative_error_tol)
        self._params.setAbsoluteErrorTol(1e-12)

    def update(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        timestamp: float | None,
    ) -> list[int]:
        for i in remove:
            self._graph.remove(i)
        start = self._graph.size()
        self._graph.push_back(factors)
        self._values.insert(values)
        ids = list(range(start, start + factors.size()))
        try:
            self.iterate()
        except RuntimeError as exc:
            raise _SolverFailureError(str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc), ids) from exc
        return ids

    def rebuild(self, values: gtsam.Values, exclude: list[int]) -> None:
        for i in exclude:
            self._graph.remove(i)
        self._values = values
        try:
            self.iterate()
        except RuntimeError as exc:
            raise ValidationError(f"pose graph solve failed even after dropping the offending factors: {exc}") from exc

    def iterate(self) -> None:
        import gtsam

        self._values = gtsam.GaussNewtonOptimizer(self._graph, self._values, self._params).optimize()

    def estimate(self, key: int) -> gtsam.Pose3:
        return self._values.atPose3(key)

    def estimates(self) -> dict[int, gtsam.Pose3]:
        return {int(k): self._values.atPose3(k) for k in self._values.keys()}  # noqa: SIM118

    def marginal(self, key: int) -> FloatArray:
        import gtsam

        return np.asarray(gtsam.Marginals(self._graph, self._values).marginalCovariance(key))


# ---- the estimator ------------------------------------------------------------------------------------
class _PoseGraphEstimator:
    """Front end shared by the incremental and batch estimators (same factors, same association loop)."""

    def __init__(
        self,
        cam: CameraIntrinsics,
        T_body_cam: Pose,
        config: GraphConfig,
        backend: _Backend,
        body_widths: BodyWidths | None = None,
        seed: GraphSeed | None = None,
    ) -> None:
        self.cam = cam
        self.T_body_cam = T_body_cam
        self.config = config
        #: The first keyframe's prior (None: its GPS/IMU pose with ``prior_sigma_*``).
        self.seed = seed
        #: The turbine's body sizes (default: those of the default turbine description).
        self.body_widths = body_widths if body_widths is not None else BodyWidths.of(TurbineAppearance())
        bw = self.body_widths
        by_class = {
            LineClass.TOWER: config.tower_axis_sigma_diameters * bw.tower_m,
            LineClass.TOWER_HUB: config.nacelle_axis_sigma_heights * bw.nacelle_m,
            LineClass.BLADE: config.blade_axis_sigma_chords * bw.blade_m,
        }
        #: Off-axis sigma (m) of each skeleton line (``LINES`` order) and of every point.
        self._line_body_sigma_m = np.array([by_class[c] for c in LINE_CLASSES])
        self._point_body_sigma_m = config.point_body_sigma_hub_diameters * bw.hub_m
        self._backend = backend
        self._n = 0
        self._last_time_usec: int | None = None
        self._last_gps: Pose | None = None
        #: The last step's GPS/IMU world displacement (m) and duration (s), for the drift-rate factor.
        self._last_step: tuple[FloatArray, float] | None = None
        self._last_estimate: Pose | None = None
        self._times: list[int] = []
        self._last_marginal: FloatArray | None = None
        self._online: list[Pose] = []  # each keyframe's estimate when it was added (recovery initial values)
        self._solver_failures = 0
        #: Covariance (GTSAM tangent ``[omega, v]``) of the predicted pose of the keyframe being added, set
        #: before its first ``measure()`` call: a measure function may size its search windows from it.
        self.prediction_covariance: FloatArray | None = None
        #: The local fit the innovation gate last refused while adding the current keyframe (None: none).
        self._refused_fit: Pose | None = None

    @property
    def n_keyframes(self) -> int:
        return self._n

    # ---- measurements ---------------------------------------------------------------------------
    def measurements(
        self, corr: Correspondences, T_world_body: Pose | None = None, sigma_floor_px: float | None = None
    ) -> ImageMeasurements:
        """Validate, filter and weight one keyframe's correspondences (raises ValidationError on NaN/inf or
        bad shapes). Line samples flagged ``line_ambiguous`` get ``ambiguous_line_sigma_px``. ``T_world_body``:
        the pose they were associated at, for the depths of the body-width sigmas (None: no body-width term);
        ``sigma_floor_px``: the least sigma of any of them (None: none)."""
        if not isinstance(corr, Correspondences):
            raise ValidationError(f"measure() must return Correspondences, got {type(corr).__name__}")
        li = np.asarray(corr.line_index).reshape(-1)
        ul = np.asarray(corr.line_uv_px, dtype=np.float64).reshape(-1, 2)
        nl = np.asarray(corr.line_normal_px, dtype=np.float64).reshape(-1, 2)
        if len(li) != len(ul):
            raise ValidationError(f"correspondences: {len(li)} line indices but {len(ul)} line pixels")
        meas = prepare_measurements(
            self.cam,
            self.T_body_cam,
            corr.point_world_ned_m,
            corr.point_uv_px,
            corr.line_world_ned_m,
            ul,
            nl,
            self.config.point_sigma_px,
            self.config.line_sigma_px,
            self.config.line_residual,
            self.config.min_depth_m,
        )
        amb_sigma = self.config.ambiguous_line_sigma_px
        if amb_sigma is not None and corr.line_ambiguous is not None:
            ambiguous = np.asarray(corr.line_ambiguous, dtype=bool).reshape(-1)
            if len(ambiguous) != len(li):
                raise ValidationError(f"correspondences: {len(li)} line indices but {len(ambiguous)} ambiguity flags")
            sigma = meas.sigma_px.copy()
            sigma[meas.n_points :][ambiguous] = amb_sigma
            meas = replace(meas, sigma_px=sigma)
        if T_world_body is not None:
            meas = self._add_body_sigma(meas, li, T_world_body)
        keep_line = _lines_not_along_search(li, ul, nl, self.config.min_line_search_angle_deg)
        if not keep_line.all():
            keep = np.concatenate([np.ones(meas.n_points, dtype=bool), keep_line])
            meas = meas.subset(keep)
            li = li[keep_line]
        n_eff = self.config.line_effective_samples
        if n_eff is not None and len(li):
            _, inverse, counts = np.unique(li, return_inverse=True, return_counts=True)
            scale = np.sqrt(np.maximum(1.0, counts[inverse] / n_eff))
            sigma = meas.sigma_px.copy()
            sigma[meas.n_points :] *= scale
            meas = replace(meas, sigma_px=sigma)
        if sigma_floor_px is not None:
            meas = replace(meas, sigma_px=np.maximum(meas.sigma_px, sigma_floor_px))
        return meas

    def _add_body_sigma(
        self, meas: ImageMeasurements, line_index: NDArray[np.integer], T_world_body: Pose
    ) -> ImageMeasurements:
        """Add each body's off-axis uncertainty (metres, at the correspondence's depth) to its pixel sigma."""
        cfg = self.config
        body_m = np.concatenate(
            [np.full(meas.n_points, self._point_body_sigma_m), self._line_body_sigma_m[line_index]]
        )
        axis = self.body_widths.tower_axis_ne_m
        if cfg.nacelle_yaw_sigma_deg is not None and axis is not None:
            # The rotor turns with the nacelle about the tower's axis: a sample r metres from it is r * sigma off.
            r = np.hypot(meas.world_ned_m[:, 0] - axis[0], meas.world_ned_m[:, 1] - axis[1])
            body_m = np.hypot(body_m, r * np.radians(cfg.nacelle_yaw_sigma_deg))
        if not np.any(body_m > 0.0):
            return meas
        T_cam_world = (T_world_body @ self.T_body_cam).inverse()
        z = T_cam_world.apply(meas.world_ned_m)[:, 2]
        f = 0.5 * (self.cam.fx_px + self.cam.fy_px)
        extra = f * body_m / np.maximum(z, cfg.min_depth_m)
        return replace(meas, sigma_px=np.sqrt(meas.sigma_px**2 + extra**2))

    def _image_graph(self, key: int, meas: ImageMeasurements) -> gtsam.NonlinearFactorGraph:
        import gtsam

        g = gtsam.NonlinearFactorGraph()
        if meas.n >= self.config.min_correspondences:
            g.add(image_factor(key, meas, self.config.robust_loss, self.config.robust_threshold))
        return g

    def image_condition(self, meas: ImageMeasurements, T_world_body: Pose) -> float:
        """Condition number of what the image observes of the pose (inf when it cannot fix all 6 DoF).

        The information ``J^T J`` of the correspondences with every line measured along its normal only (all a
        line match observes, whatever the residual mode), no robust weights, rotation scaled by the median
        depth of the points (so that rotation and translation are both in metres at the structure).
        """
        if meas.n < 3:
            return float("inf")
        m = replace(meas, line_residual=LineResidual.POINT_TO_LINE)
        kern = ImageKernel(m, RobustLoss.NONE)
        _, H = kern.residual(T_world_body.R, T_world_body.t, jacobian=True)
        assert H is not None
        p_b = (meas.world_ned_m - T_world_body.t) @ T_world_body.R
        depth = float(np.median(np.linalg.norm(p_b, axis=1)))
        S = np.array([1.0 / max(depth, 1e-3)] * 3 + [1.0] * 3)
        ev = np.linalg.eigvalsh((H * S[None, :]).T @ (H * S[None, :]))
        return float("inf") if ev[0] <= ev[-1] * 1e-15 else float(ev[-1] / ev[0])

    def image_degenerate(self, meas: ImageMeasurements, T_world_body: Pose) -> bool:
        """Whether the image measurements cannot fix all 6 DoF at this pose (see the module docstring)."""
        if meas.n < self.config.min_correspondences:
            return True
        return self.image_condition(meas, T_world_body) > self.config.max_image_condition

    def _update(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        stamp: float | None,
        image_positions: list[int],
        key: int,
        current: Pose,
    ) -> list[int | None]:
        """Backend update; on a solver failure, rebuild without this call's image factor (None in its id)."""
        try:
            return list(self._backend.update(factors, values, remove, stamp))
        except _SolverFailureError as failure:
            import gtsam

            log.warning(
                "keyframe %d: pose graph solve failed (%s); dropping its image factor and re-solving",
                keyframe_index(key),
                failure,
            )
            self._solver_failures += 1
            exclude = [failure.new_ids[j] for j in image_positions if j < len(failure.new_ids)]
            init = gtsam.Values()
            for i, pose in enumerate(self._online):
                init.insert(keyframe_key(i), to_gtsam_pose(pose))
            if not init.exists(key):
                init.insert(key, to_gtsam_pose(current))
            self._backend.rebuild(init, exclude)
            return [None if j in image_positions else i for j, i in enumerate(failure.new_ids)]

    def _first_prior_sigmas(self) -> tuple[float, float]:
        """(metres, radians) of the first keyframe's prior: the seed's, or ``prior_sigma_*`` around GPS/IMU."""
        if self.seed is not None:
            return self.seed.sigma_translation_m, self.seed.sigma_rotation_rad
        return self.config.prior_sigma_translation_m, self.config.prior_sigma_rotation_rad

    def predicted_covariance(self, rel: Pose | None) -> FloatArray:
        """Covariance (GTSAM tangent ``[omega, v]``) of the predicted pose of the next keyframe.

        The previous keyframe's marginal carried through the GPS/IMU motion ``rel`` (adjoint) plus one
        relative- motion step; for the first keyframe, the prior (or the seed's).
        """
        cfg = self.config
        if rel is None or self._last_marginal is None:
            return np.diag(pose_sigmas(*self._first_prior_sigmas()) ** 2)
        Ad = np.asarray(to_gtsam_pose(rel.inverse()).AdjointMap())
        Q = np.diag(pose_sigmas(cfg.odom_sigma_translation_m, cfg.odom_sigma_rotation_rad) ** 2)
        return Ad @ self._last_marginal @ Ad.T + Q

    def local_fit(
        self, meas: ImageMeasurements, start: Pose, predicted: Pose, P_pred: FloatArray, iterations: int = 8
    ) -> tuple[Pose, float]:
        """This keyframe alone: Gauss-Newton on its image factor plus a prior ``N(predicted, P_pred)``.

        Returns the fitted pose and the Mahalanobis distance squared (chi2, 6 DoF) of its correction from the
        prediction. Used to gate the measurements before they enter the graph (a wrong association that would
        make the pose jump is refused) and as the keyframe's initial value (iSAM2 then starts near its
        optimum).
        """
        kern = ImageKernel(meas, self.config.robust_loss, self.config.robust_threshold)
        P_inv = np.linalg.inv(P_pred)
        P0 = to_gtsam_pose(predicted)
        X = to_gtsam_pose(start)

        def cost(P: gtsam.Pose3) -> tuple[float, FloatArray, FloatArray | None, FloatArray]:
            r, J = kern.residual(np.asarray(P.rotation().matrix()), np.asarray(P.translation()))
            xi = np.asarray(P0.localCoordinates(P))
            return float(r @ r + xi @ P_inv @ xi), r, J, xi

        c, r, J, xi = cost(X)
        for _ in range(iterations):
            assert J is not None
            try:
                d = -np.linalg.solve(J.T @ J + P_inv, J.T @ r + P_inv @ xi)
            except np.linalg.LinAlgError:
                return start, float("inf")
            if not np.all(np.isfinite(d)):
                return start, float("inf")
            step = float(np.max(np.abs(d)))
            if step < 1e-6:  # rad / m: far below what the image resolves
                break
            # Gauss-Newton step, halved while it makes the (robust) cost clearly worse: no wild steps.
            for _halving in range(6):
                Xn = X.retract(d)
                cn, rn, Jn, xin = cost(Xn)
                if cn <= c * (1.0 + 1e-9) + 1e-12:
                    break
                d = 0.5 * d
            else:
                break
            converged = c - cn <= 1e-8 * c + 1e-12
            X, c, r, J, xi = Xn, cn, rn, Jn, xin
            if converged:
                break
        chi2 = float(xi @ P_inv @ xi)
        return from_gtsam_pose(X), chi2 if np.isfinite(chi2) else float("inf")

    def _gate(
        self, meas: ImageMeasurements, start: Pose, predicted: Pose, P_pred: FloatArray
    ) -> tuple[Pose | None, float]:
        """(initial value for the keyframe, chi2) when the measurements pass the gate, else (None, chi2)."""
        if meas.n < self.config.min_correspondences:
            return None, 0.0
        fit, chi2 = self.local_fit(meas, start, predicted, P_pred)
        gate = self.config.innovation_gate_chi2
        dt, dr = fit.distance_to(predicted)
        too_far = dt > self.config.max_correction_m or dr > self.config.max_correction_rad
        if (gate is not None and not chi2 <= gate) or too_far:
            self._refused_fit = fit
            return None, chi2
        return fit, chi2

    def _reassociate(self, measure: MeasureFn, T_world_body: Pose) -> tuple[ImageMeasurements | ValidationError, float]:
        """``measure()`` again at ``T_world_body``: its measurements, or the error that refused them, and the
        seconds spent."""
        t = time.perf_counter()
        try:
            return self.measurements(measure(T_world_body), T_world_body), time.perf_counter() - t
        except ValidationError as exc:
            return exc, time.perf_counter() - t

    # ---- the keyframe step -------------------------------------------------------------------------
    def add_keyframe(self, time_usec: int, T_world_body_gps: Pose, measure: MeasureFn) -> KeyframeResult:
        """Add one keyframe with its GPS/IMU pose; ``measure(T_world_body)`` associates at a pose estimate.

        Each association is first fitted to this keyframe alone against its prediction (:meth:`local_fit`):
        if the correction is implausible (chi2 above ``innovation_gate_chi2``) the measurements are refused
        and the keyframe follows the GPS/IMU chain (``image_rejected``). Raises ValidationError (before the
        graph is touched) for a non-increasing or non-integer ``time_usec`` or invalid correspondences from
        the first ``measure`` call. Invalid correspondences from a later re-association stop the
        re-association (logged); the keyframe keeps its last valid image factor.
        """
        import gtsam

        if isinstance(time_usec, bool) or not isinstance(time_usec, int | np.integer):
            raise ValidationError(f"time_usec must be an integer (microseconds), got {time_usec!r}")
        time_usec = int(time_usec)
        if self._last_time_usec is not None and time_usec <= self._last_time_usec:
            raise ValidationError(f"keyframe time_usec must increase: {time_usec} after {self._last_time_usec}")
        if not isinstance(T_world_body_gps, Pose):
            raise ValidationError(f"T_world_body_gps must be a Pose, got {type(T_world_body_gps).__name__}")
        cfg = self.config
        t_start = time.perf_counter()
        k = self._n
        key = keyframe_key(k)
        factors = gtsam.NonlinearFactorGraph()
        predicted, rel = self._prediction(T_world_body_gps)
        if rel is None:
            factors.add(pose_prior_factor(key, predicted, *self._first_prior_sigmas()))
        else:
            factors.add(
                relative_motion_factor(
                    keyframe_key(k - 1), key, rel, cfg.odom_sigma_translation_m, cfg.odom_sigma_rotation_rad
                )
            )
        step = None
        if rel is not None and self._last_gps is not None and self._last_time_usec is not None:
            step = (T_world_body_gps.t - self._last_gps.t, (time_usec - self._last_time_usec) * 1e-6)
            if (
                cfg.drift_rate_sigma_m_per_s_sqrt_s is not None
                and self._last_step is not None
                and self._backend.holds(keyframe_key(k - 2))  # a short fixed lag may have marginalised it
            ):
                factors.add(
                    drift_rate_factor(
                        (keyframe_key(k - 2), keyframe_key(k - 1), key),
                        self._last_step[0],
                        step[0],
                        self._last_step[1],
                        step[1],
                        cfg.drift_rate_sigma_m_per_s_sqrt_s,
                    )
                )
        if cfg.tilt_sigma_rad is not None:
            factors.add(tilt_factor(key, T_world_body_gps, cfg.tilt_sigma_rad))
        if rel is not None and (cfg.telemetry_sigma_translation_m or cfg.telemetry_sigma_rotation_rad):
            # The GPS/IMU error persists over its correlation time: the keyframes within it share one error,
            # so together they may hold the pose no tighter than one prior of these sigmas.
            dt_s = max(step[1], 1e-3) if step is not None else 1.0
            inflate = float(np.sqrt(max(1.0, (cfg.telemetry_correlation_s or 0.0) / dt_s)))
            st, sr = cfg.telemetry_sigma_translation_m, cfg.telemetry_sigma_rotation_rad
            st, sr = st * inflate if st else _UNCONSTRAINED, sr * inflate if sr else _UNCONSTRAINED
            factors.add(pose_prior_factor(key, T_world_body_gps, st, sr))
        P_pred = self.predicted_covariance(rel)
        self.prediction_covariance = P_pred
        self._refused_fit = None

        t_m = time.perf_counter()
        corr0 = measure(predicted)
        meas = self.measurements(corr0, predicted, cfg.prediction_sigma_px)
        measure_time = time.perf_counter() - t_m
        associations = 1

        start, chi2 = None, 0.0
        if cfg.single_instance_first:
            single = self.measurements(single_instance_subset(corr0), predicted, cfg.prediction_sigma_px)
            start, chi2 = self._gate(single, predicted, predicted, P_pred)
            if start is not None:
                meas = single
        if start is None:
            start, chi2 = self._gate(meas, predicted, predicted, P_pred)
        rejected = start is None and meas.n >= cfg.min_correspondences
        # Cheap re-associations at this keyframe's own fit before it enters the graph.
        for _ in range(cfg.local_association_iterations):
            if start is None:
                break
            new_meas, dt = self._reassociate(measure, start)
            measure_time += dt
            if isinstance(new_meas, ValidationError):
                log.warning("keyframe %d: re-association rejected (%s)", k, new_meas)
                break
            associations += 1
            fit, chi2_new = self._gate(new_meas, start, predicted, P_pred)
            if fit is None:
                break
            meas, start, chi2 = new_meas, fit, chi2_new
        img = self._image_graph(key, meas) if start is not None else gtsam.NonlinearFactorGraph()
        factors.push_back(img)
        values = gtsam.Values()
        values.insert(key, to_gtsam_pose(start if start is not None else predicted))
        failures_before = self._solver_failures
        init_pose = start if start is not None else predicted
        img_pos = [factors.size() - 1] if img.size() else []
        idx = self._update(factors, values, [], self._timestamp(k, time_usec), img_pos, key, init_pose)
        image_idx = [i for i in idx[-1:] if i is not None] if img.size() else []
        used = meas if image_idx else None
        self._n = k + 1
        self._last_time_usec = time_usec
        self._last_gps = T_world_body_gps
        self._last_step = step
        self._times.append(time_usec)
        estimate = from_gtsam_pose(self._backend.estimate(key))
        for _ in range(cfg.reassociation_iterations):
            new_meas, dt = self._reassociate(measure, estimate)
            measure_time += dt
            if isinstance(new_meas, ValidationError):
                log.warning(
                    "keyframe %d: re-association rejected (%s); keeping the previous image factor", k, new_meas
                )
                break
            associations += 1
            fit, chi2_new = self._gate(new_meas, estimate, predicted, P_pred)
            if fit is None:
                if new_meas.n >= cfg.min_correspondences:
                    log.debug("keyframe %d: re-association refused by the gate (chi2 %.1f)", k, chi2_new)
                    rejected = rejected or not image_idx
                    break
                # Too few correspondences now: drop the image factor (follows the chain).
                self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), image_idx, None, [], key, estimate)
                image_idx, used = [], None
            else:
                rejected = False
                chi2 = chi2_new
                img = self._image_graph(key, new_meas)
                idx = self._update(img, gtsam.Values(), image_idx, None, [0], key, estimate)
                image_idx = [i for i in idx if i is not None]
                used = new_meas if image_idx else None
            estimate = from_gtsam_pose(self._backend.estimate(key))
        if used is not None and cfg.max_fit_rms_px is not None:
            rms = fit_rms_px(used, estimate)
            if not rms <= cfg.max_fit_rms_px:
                # The skeleton cannot explain what the network saw near the prediction: not this pose's image.
                log.debug("keyframe %d: image factor dropped, fit RMS %.1f px", k, rms)
                self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), image_idx, None, [], key, estimate)
                image_idx, used, rejected = [], None, True
                estimate = from_gtsam_pose(self._backend.estimate(key))
        self._last_estimate = estimate
        self._online.append(estimate)
        marginal = self._backend.marginal(key)
        self._last_marginal = marginal
        condition = self.image_condition(used, estimate) if used is not None else float("inf")
        degenerate = used is None or condition > cfg.max_image_condition
        solve_time = time.perf_counter() - t_start - measure_time
        return KeyframeResult(
            index=k,
            time_usec=time_usec,
            T_world_body=estimate,
            T_world_body_predicted=predicted,
            covariance_6x6=px4_pose_covariance(estimate, marginal),
            n_points=used.n_points if used is not None else 0,
            n_lines=used.n_lines if used is not None else 0,
            degenerate=degenerate,
            image_rejected=rejected,
            solver_failure=self._solver_failures > failures_before,
            innovation_chi2=chi2,
            image_condition=condition,
            solve_time_s=solve_time,
            measure_time_s=measure_time,
            associations=associations,
            T_world_body_refused=self._refused_fit if rejected else None,
        )

    def predict(self, T_world_body_gps: Pose) -> Pose:
        """Where the next keyframe, at this GPS/IMU pose, is predicted (what ``add_keyframe`` first associates
        at): the last estimate moved by the GPS/IMU relative motion (:func:`relative_motion`); for a graph's
        first keyframe, the GPS/IMU pose, or with a seed the carried correction applied to it."""
        return self._prediction(T_world_body_gps)[0]

    def _prediction(self, T_world_body_gps: Pose) -> tuple[Pose, Pose | None]:
        """(predicted pose, relative motion from the last keyframe, None for a graph's first keyframe)."""
        if self._n == 0 or self._last_gps is None or self._last_estimate is None:
            if self.seed is None:
                return T_world_body_gps, None
            return apply_correction(self.seed.correction, T_world_body_gps), None
        rel = relative_motion(self._last_gps, T_world_body_gps, self._last_estimate, self.config.relative_motion_frame)
        return self._last_estimate @ rel, rel

    def _timestamp(self, k: int, time_usec: int) -> float | None:
        if self.config.fixed_lag_keyframes is not None:
            return float(k)
        if self.config.fixed_lag_s is not None:
            return (time_usec - self._times[0]) * 1e-6 if self._times else 0.0
        return None

    # ---- whole-trajectory access -----------------------------------------------------------------
    def estimates(self) -> dict[int, Pose]:
        """Current estimates of every keyframe still in the graph (all of them, unless fixed-lag)."""
        return {keyframe_index(k): from_gtsam_pose(p) for k, p in sorted(self._backend.estimates().items())}

    def covariance(self, index: int) -> FloatArray:
        """Current marginal covariance (x, y, z, roll, pitch, yaw) of keyframe ``index`` (must be in the
        graph)."""
        key = keyframe_key(index)
        T = from_gtsam_pose(self._backend.estimate(key))
        return px4_pose_covariance(T, self._backend.marginal(key))

    def refine(self, max_iterations: int = 20, tol: float = 1e-10) -> int:
        """Iterate the solver without new factors until no pose moves more than ``tol`` (m or rad).

        Returns the iterations run. With iSAM2 the result is as converged as ``relinearize_threshold`` allows
        (variables whose update is below it keep their linearisation point).
        """
        prev = self._backend.estimates()
        for it in range(1, max_iterations + 1):
            self._backend.iterate()
            cur = self._backend.estimates()
            change = max(
                (float(np.max(np.abs(prev[k].localCoordinates(p)))) for k, p in cur.items() if k in prev),
                default=0.0,
            )
            prev = cur
            if change <= tol:
                return it
        return max_iterations


class KeyframeEstimator(_PoseGraphEstimator):
    """Online estimator: iSAM2, or GTSAM's IncrementalFixedLagSmoother when a fixed-lag window is
    configured."""

    def __init__(
        self,
        cam: CameraIntrinsics,
        T_body_cam: Pose,
        config: GraphConfig | None = None,
        body_widths: BodyWidths | None = None,
        seed: GraphSeed | None = None,
    ) -> None:
        cfg = config or GraphConfig()
        backend = _FixedLagBackend(cfg) if cfg.fixed_lag else _Isam2Backend(cfg)
        super().__init__(cam, T_body_cam, cfg, backend, body_widths, seed)


class BatchGaussNewton(_PoseGraphEstimator):
    """The paper's solver (reference): the whole graph re-solved by Gauss-Newton after every update."""

    def __init__(
        self,
        cam: CameraIntrinsics,
        T_body_cam: Pose,
        config: GraphConfig | None = None,
        body_widths: BodyWidths | None = None,
        seed: GraphSeed | None = None,
    ) -> None:
        cfg = config or GraphConfig()
        super().__init__(cam, T_body_cam, cfg, _BatchBackend(cfg), body_widths, seed)

    @classmethod
    def from_estimator(cls, est: KeyframeEstimator) -> BatchGaussNewton:
        """A batch solver continuing an iSAM2 estimator's flight: its factors, warm-started at its estimate.

        For benchmarking the batch update cost at a given flight length without re-solving the whole flight.
        Not for fixed-lag estimators (their marginalised keyframes are gone).
        """
        if not isinstance(est._backend, _Isam2Backend):
            raise ValidationError("BatchGaussNewton.from_estimator needs a full iSAM2 KeyframeEstimator")
        import gtsam

        out = cls(est.cam, est.T_body_cam, est.config, est.body_widths, est.seed)
        backend = out._backend
        assert isinstance(backend, _BatchBackend)
        backend._graph = gtsam.NonlinearFactorGraph(est._backend._isam.getFactorsUnsafe())
        backend._values = est._backend._isam.calculateEstimate()
        out._n, out._last_time_usec, out._last_gps = est._n, est._last_time_usec, est._last_gps
        out._last_step = est._last_step
        out._last_estimate, out._times = est._last_estimate, list(est._times)
        out._last_marginal = est._last_marginal
        out._online = list(est._online)
        return out


def fit_rms_px(meas: ImageMeasurements, T_world_body: Pose) -> float:
    """RMS (pixels) of ``meas`` re-projected at ``T_world_body``: points by distance, lines along their normal
    (point-to-line) or by distance (point-to-point); correspondences behind the camera are left out (inf when
    none is in front; NaN without correspondences)."""
    if meas.n == 0:
        return float("nan")
    e, _, valid = reprojection_errors(meas, T_world_body.R, T_world_body.t, jacobian=False)
    px = e * meas.sigma_px[:, None]
    r = np.linalg.norm(px, axis=1)
    if meas.line_residual is LineResidual.POINT_TO_LINE:
        lines = np.asarray(meas.is_line)
        r[lines] = np.abs(np.sum(px[lines] * meas.normal_px[lines], axis=1))
    r = r[valid]
    return float(np.sqrt(np.mean(r**2))) if len(r) else float("inf")


def _lines_not_along_search(
    line_index: NDArray[np.integer], uv_px: FloatArray, normal_px: FloatArray, min_angle_deg: float
) -> NDArray[np.bool_]:
    """Mask keeping the line correspondences whose line is not (nearly) parallel to its search direction.

    Per line with >= 2 matches: the principal axis of the matched points (from their 2x2 scatter) against the
    mean search normal; within ``min_angle_deg`` of it -> the whole line is dropped. Vectorised over lines.
    """
    n = len(line_index)
    if min_angle_deg <= 0.0 or n < 2:
        return np.ones(n, dtype=bool)
    li = np.asarray(line_index, dtype=np.int64)
    if li.min() < 0:
        raise ValidationError("correspondences line_index must be non-negative")
    m = int(li.max()) + 1
    cnt = np.bincount(li, minlength=m).astype(np.float64)
    u, v = uv_px[:, 0], uv_px[:, 1]
    su, sv = np.bincount(li, u, m), np.bincount(li, v, m)
    c = np.maximum(cnt, 1.0)
    mu, mv = su / c, sv / c
    du, dv = u - mu[li], v - mv[li]
    suu, svv, suv = np.bincount(li, du * du, m), np.bincount(li, dv * dv, m), np.bincount(li, du * dv, m)
    theta = 0.5 * np.arctan2(2.0 * suv, suu - svv)  # principal axis angle
    d = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    nsum = np.stack([np.bincount(li, normal_px[:, 0], m), np.bincount(li, normal_px[:, 1], m)], axis=1)
    nn = np.linalg.norm(nsum, axis=1)
    spread = suu + svv
    cosang = np.abs(np.sum(d * nsum, axis=1)) / np.maximum(nn, 1e-12)
    bad = (cnt >= 2) & (spread > 1e-12) & (nn > 1e-9) & (cosang > np.cos(np.radians(min_angle_deg)))
    return ~bad[li]


__all__ = [
    "BatchGaussNewton",
    "GraphConfig",
    "GraphSeed",
    "KeyframeEstimator",
    "KeyframeResult",
    "LineResidual",
    "MeasureFn",
    "RelativeMotionFrame",
    "RobustLoss",
    "px4_pose_covariance",
    "relative_motion",
    "require_finite",
]
