"""How the pose graph wires its factors: keyframe keys, the relative-motion measurement between keyframes,
the single-instance landmarks, the line filter, the fit check, and the covariance handed to PX4.

See :mod:`companion.core.graph` for the graph itself."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from companion.core.factors import UNCONSTRAINED_SIGMA, ImageMeasurements, LineResidual, reprojection_errors
from companion.core.frames import FloatArray, Pose, euler_rpy_from_rotation
from companion.core.graph.config import RelativeMotionFrame
from companion.core.search import Correspondences
from companion.errors import ValidationError

#: Keyframe ``i`` is the GTSAM variable ``Symbol('x', i)``.
_KEY_CHAR = "x"
#: Sigma of a prior axis left free (metres or rad): :data:`companion.core.factors.UNCONSTRAINED_SIGMA`.
_UNCONSTRAINED = UNCONSTRAINED_SIGMA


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
