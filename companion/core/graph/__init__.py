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

**The package.** :mod:`~companion.core.graph.config` (the settings and the types at the boundary),
:mod:`~companion.core.graph.wiring` (keys, the relative-motion measurement, the line filter, the fit check,
the covariance), :mod:`~companion.core.graph.backends` (iSAM2, fixed lag, batch) and
:mod:`~companion.core.graph.estimator` (the keyframe step). Import from ``companion.core.graph``.
"""

from __future__ import annotations

from companion.core.factors import LineResidual as LineResidual
from companion.core.factors import RobustLoss as RobustLoss
from companion.core.graph.backends import _Backend as _Backend
from companion.core.graph.backends import _BatchBackend as _BatchBackend
from companion.core.graph.backends import _FixedLagBackend as _FixedLagBackend
from companion.core.graph.backends import _isam2_params as _isam2_params
from companion.core.graph.backends import _Isam2Backend as _Isam2Backend
from companion.core.graph.backends import _SolverFailureError as _SolverFailureError
from companion.core.graph.config import PAPER_GRAPH as PAPER_GRAPH
from companion.core.graph.config import BodyWidths as BodyWidths
from companion.core.graph.config import GraphConfig as GraphConfig
from companion.core.graph.config import GraphSeed as GraphSeed
from companion.core.graph.config import KeyframeResult as KeyframeResult
from companion.core.graph.config import RelativeMotionFrame as RelativeMotionFrame
from companion.core.graph.estimator import BatchGaussNewton as BatchGaussNewton
from companion.core.graph.estimator import KeyframeEstimator as KeyframeEstimator
from companion.core.graph.estimator import _PoseGraphEstimator as _PoseGraphEstimator
from companion.core.graph.wiring import _KEY_CHAR as _KEY_CHAR
from companion.core.graph.wiring import _UNCONSTRAINED as _UNCONSTRAINED
from companion.core.graph.wiring import SINGLE_INSTANCE_LINES as SINGLE_INSTANCE_LINES
from companion.core.graph.wiring import SINGLE_INSTANCE_POINTS as SINGLE_INSTANCE_POINTS
from companion.core.graph.wiring import MeasureFn as MeasureFn
from companion.core.graph.wiring import _lines_not_along_search as _lines_not_along_search
from companion.core.graph.wiring import fit_rms_px as fit_rms_px
from companion.core.graph.wiring import keyframe_index as keyframe_index
from companion.core.graph.wiring import keyframe_key as keyframe_key
from companion.core.graph.wiring import px4_pose_covariance as px4_pose_covariance
from companion.core.graph.wiring import relative_motion as relative_motion
from companion.core.graph.wiring import single_instance_subset as single_instance_subset
from companion.errors import require_finite as require_finite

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
