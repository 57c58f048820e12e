"""GTSAM factors of the pose graph (paper III-C): GPS/IMU relative motion, first-keyframe prior, images.

Variables are ``gtsam.Pose3`` = ``T_world_body`` (world NED, body FRD). GTSAM's Pose3 tangent is
``xi = [omega (3, rad), v (3, m)]``, both in the **body** frame, with ``T (+) xi = T * Exp(xi)``: to first
order ``R' = R (I + [omega]x)`` and ``t' = t + R v``. Every Jacobian here is with respect to that ``xi``.

**Relative-motion, prior and tilt factors** are GTSAM built-ins (``BetweenFactorPose3``, ``PriorFactorPose3``) with
a diagonal noise model: sigmas ``[rot x3 (rad), trans x3 (m)]`` (the paper's ``beta^q`` / ``beta^t`` as
standard deviations). The paper's relative pose (eq. 2) is ``T_i^-1 T_{i-1}``; the between factor measures its
inverse ``T_{i-1}^-1 T_i`` (same information) and its error ``Log(measured^-1 T_{i-1}^-1 T_i)`` is, to first
order, the paper's eq. 3: the body-frame translation difference and ``2 Vec(q_hat q^-1)``. The tilt factor
(``AttitudeFactorPose3``, 2-D) holds a keyframe's gravity direction to the autopilot's: roll and pitch, not yaw.

**Drift-rate factor** (a ``gtsam.CustomFactor`` on three consecutive keyframes ``a, b, c``): the GPS/IMU
position error drifts smoothly, so its rate between ``a`` and ``b`` carries on between ``b`` and ``c``. With
the correction's change over a step ``(t_c - t_b) - d_bc`` (estimate displacement minus GPS/IMU displacement,
world NED), its residual is the change of that rate, ``((t_c - t_b) - d_bc) / dt_bc - ((t_b - t_a) - d_ab) /
dt_ab`` (m/s, 3-D), with sigma ``s sqrt((dt_ab + dt_bc) / 2)``: a random walk of the drift's velocity, ``s`` in
m/s per sqrt(s).

**Telemetry Gauss-Markov factor** (a ``gtsam.CustomFactor`` on two consecutive keyframes): the GPS/IMU
position error ``e = p_gps - t`` as the first-order Gauss-Markov process a GNSS/INS error is (an offset that
wanders with a time constant, bounded), see :func:`telemetry_gauss_markov_factor`.

**Image factor** (one ``gtsam.CustomFactor`` per keyframe, holding all its point and line correspondences).
For a correspondence with model point ``P`` (world) and measurement ``m`` (pixels)::

    p_b = R^T (P - t)                  point in body FRD
    p_c = R_bc^T (p_b - t_bc)          point in the camera (OpenCV optical), T_body_cam = (R_bc, t_bc)
    u_hat = (fx X/Z + cx, fy Y/Z + cy) pinhole projection
    e = (u_hat - m) / sigma_px         point-to-point residual (2,): the paper's eq. 5 for points and lines
    e = n . (u_hat - m) / sigma_px     point-to-line residual (1,) along the search normal ``n`` (lines only)

With lens distortion, the measurements (and the normals) are first undistorted to normalised coordinates
and re-expressed as *ideal pinhole pixels* ``K [x_n, y_n, 1]`` (:func:`prepare_measurements`), so the
residual is a pure pinhole one and ``sigma_px`` keeps its meaning near the image centre.

Why one bundled CustomFactor per keyframe rather than one built-in factor per correspondence: GTSAM has no
built-in projection factor of a *known* 3D point onto a pose with a body-camera offset
(``GenericProjectionFactor`` needs a landmark variable, which would join every keyframe through shared
landmarks and destroy the chain structure iSAM2 relies on), and none for the point-to-line residual. Bundling
keeps the Python cost at one vectorised call per linearisation instead of ~40. GTSAM's robust noise models act
on a factor's whole residual norm, which for a bundle would down-weight a whole frame for one bad match; so
the robust loss is applied **per correspondence** inside the factor, exactly as GTSAM's ``noiseModel.Robust``
does for one factor: the Jacobian rows of a correspondence with whitened residual norm ``s`` are scaled by
``sqrt(w(s))`` (iteratively reweighted least squares) and its residual by ``sqrt(2 rho(s)) / s``, so the
factor's ``error()`` is exactly ``sum rho(s_k)``. The loss functions match ``gtsam.noiseModel.mEstimator``
(tested). Thresholds ``k`` are in sigmas.

A correspondence whose point lies closer than ``min_depth_m`` in front of the camera at the linearisation
point contributes nothing (zero residual and Jacobian) rather than a meaningless, exploding residual.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics
from companion.core.frames import FloatArray, Pose
from companion.errors import ValidationError, require_finite

if TYPE_CHECKING:  # gtsam is imported lazily at run time (heavy); only for annotations here
    import gtsam


class RobustLoss(StrEnum):
    """Robust loss applied per correspondence to the whitened residual norm."""

    NONE = "none"
    HUBER = "huber"
    CAUCHY = "cauchy"
    TUKEY = "tukey"


class LineResidual(StrEnum):
    """How a line correspondence is measured: the paper's 2D point-to-point, or along the search normal
    only."""

    POINT_TO_POINT = "point_to_point"
    POINT_TO_LINE = "point_to_line"


#: Default thresholds (in sigmas): the usual 95 %-efficiency constants (also GTSAM's examples).
DEFAULT_ROBUST_K: dict[RobustLoss, float] = {
    RobustLoss.NONE: float("inf"),
    RobustLoss.HUBER: 1.345,
    RobustLoss.CAUCHY: 2.3849,
    RobustLoss.TUKEY: 4.6851,
}


def robust_rho_weight(loss: RobustLoss, k: float, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Loss ``rho(s)`` and IRLS weight ``w(s) = rho'(s) / s`` of whitened residual norms ``s`` (>= 0).

    Same definitions as ``gtsam.noiseModel.mEstimator`` (Huber, Cauchy, Tukey); ``NONE`` is ``s^2 / 2``.
    """
    s = np.abs(np.asarray(s, dtype=np.float64))
    if loss is RobustLoss.NONE:
        return 0.5 * s * s, np.ones_like(s)
    if not k > 0.0:
        raise ValidationError(f"robust loss threshold k must be positive, got {k}")
    if loss is RobustLoss.HUBER:
        inside = s <= k
        rho = np.where(inside, 0.5 * s * s, k * s - 0.5 * k * k)
        w = np.where(inside, 1.0, k / np.maximum(s, 1e-300))
        return rho, w
    if loss is RobustLoss.CAUCHY:
        k2 = k * k
        return 0.5 * k2 * np.log1p(s * s / k2), k2 / (k2 + s * s)
    if loss is RobustLoss.TUKEY:
        k2 = k * k
        inside = s <= k
        a = 1.0 - np.minimum(s * s / k2, 1.0)
        rho = np.where(inside, k2 / 6.0 * (1.0 - a**3), k2 / 6.0)
        return rho, np.where(inside, a * a, 0.0)
    raise ValidationError(f"unknown robust loss {loss!r}")


# ---- conversions ----------------------------------------------------------------------------------
def to_gtsam_pose(T: Pose) -> gtsam.Pose3:
    import gtsam

    return gtsam.Pose3(gtsam.Rot3(np.asarray(T.R)), np.asarray(T.t, dtype=np.float64))


def from_gtsam_pose(P: gtsam.Pose3) -> Pose:
    R = np.asarray(P.rotation().matrix(), dtype=np.float64)
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-12:  # GTSAM keeps R orthonormal to ~1e-15; re-project if not
        U, _, Vt = np.linalg.svd(R)
        R = U @ Vt
    return Pose(R, np.asarray(P.translation(), dtype=np.float64))


# ---- built-in factors -----------------------------------------------------------------------------
#: Sigma of a factor or prior axis left free (metres or rad): a million times looser than anything the graph
#: measures.
UNCONSTRAINED_SIGMA = 1e6


def pose_sigmas(sigma_translation_m: float, sigma_rotation_rad: float) -> FloatArray:
    """GTSAM Pose3 sigma vector ``[rot x3 (rad), trans x3 (m)]``."""
    require_finite("pose sigmas", [sigma_translation_m, sigma_rotation_rad])
    if sigma_translation_m <= 0.0 or sigma_rotation_rad <= 0.0:
        raise ValidationError(
            f"pose sigmas must be positive, got translation {sigma_translation_m} m, rotation {sigma_rotation_rad} rad"
        )
    return np.array([sigma_rotation_rad] * 3 + [sigma_translation_m] * 3, dtype=np.float64)


def relative_motion_factor(
    key_prev: int,
    key: int,
    T_prev_cur: Pose,
    sigma_translation_m: float,
    sigma_rotation_rad: float,
    cauchy_k: float | None = None,
) -> gtsam.NonlinearFactor:
    """Between factor on ``T_prev^-1 T_cur`` measured by the GPS/IMU (paper eq. 2-3); ``cauchy_k`` (sigmas of
    the whitened 6-D residual; None: Gaussian): a Cauchy loss, so that a step of the GPS/IMU output (a GNSS
    jump, an EKF reset: metres, tens of sigmas) that the images contradict breaks the chain there instead of
    dragging the whole history along (``GraphConfig.odom_cauchy_k``)."""
    import gtsam

    noise = gtsam.noiseModel.Diagonal.Sigmas(pose_sigmas(sigma_translation_m, sigma_rotation_rad))
    if cauchy_k is not None:
        require_finite("relative motion Cauchy k", [cauchy_k])
        if cauchy_k <= 0.0:
            raise ValidationError(f"relative motion Cauchy k must be positive, got {cauchy_k}")
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(float(cauchy_k)), noise)
    return gtsam.BetweenFactorPose3(key_prev, key, to_gtsam_pose(T_prev_cur), noise)


def relative_motion_factors(
    key_prev: int,
    key: int,
    T_prev_cur: Pose,
    sigma_translation_m: float,
    sigma_rotation_rad: float,
    cauchy_k: float | None = None,
) -> list[gtsam.NonlinearFactor]:
    """The relative motion as the graph adds it: one Gaussian :func:`relative_motion_factor`, or, with
    ``cauchy_k``, two, each with its own Cauchy loss on its 3-D whitened residual, one on the translation and one
    on the rotation. A loss on the whole 6-D residual dropped the rotation with the translation at a position
    step (a 2 m EKF reset is ~60 sigmas of 3 cm): the step's keyframe was then free in yaw, and took 1.7 deg of
    it to explain the step sideways (tests/app/test_pipeline_lock.py); a position reset leaves the gyro's
    rotation as good as ever, and a yaw reset (2-4 deg) the translation."""
    if cauchy_k is None:
        return [relative_motion_factor(key_prev, key, T_prev_cur, sigma_translation_m, sigma_rotation_rad)]
    return [
        relative_motion_factor(key_prev, key, T_prev_cur, sigma_translation_m, UNCONSTRAINED_SIGMA, cauchy_k),
        relative_motion_factor(key_prev, key, T_prev_cur, UNCONSTRAINED_SIGMA, sigma_rotation_rad, cauchy_k),
    ]


def pose_prior_factor(
    key: int, T_world_body: Pose, sigma_translation_m: float, sigma_rotation_rad: float
) -> gtsam.NonlinearFactor:
    """Prior on one keyframe pose (the first keyframe's GPS/IMU pose)."""
    import gtsam

    noise = gtsam.noiseModel.Diagonal.Sigmas(pose_sigmas(sigma_translation_m, sigma_rotation_rad))
    return gtsam.PriorFactorPose3(key, to_gtsam_pose(T_world_body), noise)


#: Gravity in the world frame (local NED): straight down.
_DOWN_NED = np.array([0.0, 0.0, 1.0])


def drift_rate_factor(
    keys: tuple[int, int, int],
    d_ab_ned_m: FloatArray,
    d_bc_ned_m: FloatArray,
    dt_ab_s: float,
    dt_bc_s: float,
    sigma_m_per_s_sqrt_s: float,
) -> gtsam.CustomFactor:
    """Drift-rate factor on keyframes ``keys = (a, b, c)`` (see the module doc): ``d_*_ned_m`` (3,) are the
    GPS/IMU world displacements (m) over the steps ``a -> b`` and ``b -> c``, ``dt_*_s`` their durations (s)."""
    import gtsam

    d_ab = np.asarray(d_ab_ned_m, dtype=np.float64).reshape(3)
    d_bc = np.asarray(d_bc_ned_m, dtype=np.float64).reshape(3)
    require_finite("drift-rate displacements", np.concatenate([d_ab, d_bc]))
    require_finite("drift-rate step durations", [dt_ab_s, dt_bc_s, sigma_m_per_s_sqrt_s])
    if not (dt_ab_s > 0.0 and dt_bc_s > 0.0 and sigma_m_per_s_sqrt_s > 0.0):
        raise ValidationError(
            "drift-rate factor needs positive step durations and sigma, "
            f"got {dt_ab_s}, {dt_bc_s}, {sigma_m_per_s_sqrt_s}"
        )
    w_ab, w_bc = 1.0 / dt_ab_s, 1.0 / dt_bc_s
    sigma = sigma_m_per_s_sqrt_s * float(np.sqrt(0.5 * (dt_ab_s + dt_bc_s)))

    def error_func(this: gtsam.CustomFactor, values: gtsam.Values, H: Any) -> FloatArray:
        ka, kb, kc = this.keys()
        A, B, C = values.atPose3(ka), values.atPose3(kb), values.atPose3(kc)
        ta, tb, tc = A.translation(), B.translation(), C.translation()
        e: FloatArray = ((tc - tb) - d_bc) * w_bc - ((tb - ta) - d_ab) * w_ab
        if H is not None:
            # d t / d xi = [0, R] (the translation moves by R v)
            for i, (P, w) in enumerate(((A, w_ab), (B, -(w_ab + w_bc)), (C, w_bc))):
                J = np.zeros((3, 6))
                J[:, 3:] = w * P.rotation().matrix()
                H[i] = J
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, sigma), list(keys), error_func)


def telemetry_gauss_markov_factor(
    keys: tuple[int, int],
    gps_a_ned_m: FloatArray,
    gps_b_ned_m: FloatArray,
    dt_s: float,
    sigma_m: float,
    tau_s: float,
    jitter_m: float,
    cauchy_k: float | None = None,
) -> gtsam.CustomFactor:
    """Gauss-Markov factor of the GPS/IMU position error between two consecutive keyframes ``keys = (a, b)``.

    The error ``e = p_gps - t`` (world NED) is a stationary first-order Gauss-Markov process of ``sigma_m``
    per axis and time constant ``tau_s``: ``e_b = phi e_a + w``, ``phi = exp(-dt_s / tau_s)``, ``w ~ N(0,
    sigma_m^2 (1 - phi^2))``. Residual ``(p_gps_b - t_b) - phi (p_gps_a - t_a)`` (m, 3-D), with that sigma
    plus the output's white jitter ``jitter_m`` on both ends (``(1 + phi^2) jitter_m^2``). With the first
    keyframe's ``N(0, sigma_m^2)`` on ``e`` it is the process's exact prior: the chain may wander from the
    GPS/IMU displacement by no more than the GNSS error itself changes (an RTK receiver's centimetres; a
    standard one's metres over its time constant), and the mean reversion pulls it back to the telemetry as
    much as ``sigma_m`` says, no more.

    ``cauchy_k`` (sigmas of the whitened 3-D residual; None: Gaussian): a Cauchy loss, as on the relative motion
    (:func:`relative_motion_factor`). The process has no steps, but the GPS/IMU output does (a GNSS jump, an EKF
    position reset: 0.5-3 m against the transition's ~0.2 m for a standard receiver a keyframe apart): with a
    Gaussian loss this factor carries the step into the chain as firmly as a Gaussian relative motion would, and
    the images that contradict it pull the whole history (``GraphConfig.odom_cauchy_k``).
    """
    import gtsam

    g_a = np.asarray(gps_a_ned_m, dtype=np.float64).reshape(3)
    g_b = np.asarray(gps_b_ned_m, dtype=np.float64).reshape(3)
    require_finite("Gauss-Markov telemetry positions", np.concatenate([g_a, g_b]))
    require_finite("Gauss-Markov telemetry parameters", [dt_s, sigma_m, tau_s, jitter_m])
    if not (dt_s > 0.0 and sigma_m > 0.0 and tau_s > 0.0 and jitter_m >= 0.0):
        raise ValidationError(
            f"Gauss-Markov telemetry factor needs positive dt, sigma, tau (and jitter >= 0), "
            f"got {dt_s}, {sigma_m}, {tau_s}, {jitter_m}"
        )
    if cauchy_k is not None:
        require_finite("Gauss-Markov telemetry Cauchy k", [cauchy_k])
        if cauchy_k <= 0.0:
            raise ValidationError(f"Gauss-Markov telemetry Cauchy k must be positive, got {cauchy_k}")
    phi = float(np.exp(-dt_s / tau_s))
    sigma = float(np.sqrt(sigma_m**2 * (1.0 - phi * phi) + (1.0 + phi * phi) * jitter_m**2))

    def error_func(this: gtsam.CustomFactor, values: gtsam.Values, H: Any) -> FloatArray:
        ka, kb = this.keys()
        A, B = values.atPose3(ka), values.atPose3(kb)
        e: FloatArray = (g_b - B.translation()) - phi * (g_a - A.translation())
        if H is not None:
            Ja, Jb = np.zeros((3, 6)), np.zeros((3, 6))
            Ja[:, 3:] = phi * A.rotation().matrix()
            Jb[:, 3:] = -B.rotation().matrix()
            H[0], H[1] = Ja, Jb
        return e

    noise: gtsam.noiseModel.Base = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
    if cauchy_k is not None:
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(float(cauchy_k)), noise)
    return gtsam.CustomFactor(noise, list(keys), error_func)


def tilt_factor(key: int, T_world_body: Pose, sigma_rad: float) -> gtsam.NonlinearFactor:
    """Roll/pitch prior from the autopilot's attitude: the body-frame direction of gravity.

    An autopilot levels its attitude with the accelerometers, so roll and pitch stay within a fraction of a
    degree, while heading drifts with the gyro bias (and the magnetometer's errors). This factor holds the
    estimate's "down" direction to ``R_world_body^T e_down`` of ``T_world_body`` (2-D residual, radians) and
    leaves yaw to the relative-motion chain and the images.
    """
    import gtsam

    require_finite("tilt factor sigma", [sigma_rad])
    if sigma_rad <= 0.0:
        raise ValidationError(f"tilt factor sigma must be positive, got {sigma_rad} rad")
    down_body = T_world_body.R.T @ _DOWN_NED
    noise = gtsam.noiseModel.Isotropic.Sigma(2, float(sigma_rad))
    return gtsam.AttitudeFactorPose3(key, gtsam.Unit3(_DOWN_NED), noise, gtsam.Unit3(down_body))


# ---- image measurements ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ImageMeasurements:
    """The correspondences of one keyframe, ready for the image factor (ideal pinhole pixel units).

    ``world_ned_m`` (K, 3) model points; ``uv_px`` (K, 2) measurements in ideal pinhole pixels (undistorted);
    ``normal_px`` (K, 2) unit search normals (used for line rows with point-to-line residuals; zeros for
    points); ``sigma_px`` (K,); ``is_line`` (K,) bool; ``line_residual`` applies to the line rows. ``fx_px,
    fy_px, cx_px, cy_px``: the pinhole the residual uses; ``T_body_cam``: the camera extrinsic.
    """

    world_ned_m: FloatArray
    uv_px: FloatArray
    normal_px: FloatArray
    sigma_px: FloatArray
    is_line: NDArray[np.bool_]
    line_residual: LineResidual
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    T_body_cam: Pose
    min_depth_m: float = 0.2

    def __post_init__(self) -> None:
        K = len(self.world_ned_m)
        for name, arr, shape in (
            ("world_ned_m", self.world_ned_m, (K, 3)),
            ("uv_px", self.uv_px, (K, 2)),
            ("normal_px", self.normal_px, (K, 2)),
            ("sigma_px", self.sigma_px, (K,)),
        ):
            a = np.asarray(arr)
            if a.shape != shape:
                raise ValidationError(f"image measurements {name} must have shape {shape}, got {a.shape}")
            require_finite(f"image measurements {name}", a)
        if np.asarray(self.is_line).shape != (K,):
            raise ValidationError(f"image measurements is_line must have shape ({K},)")
        if K and np.min(self.sigma_px) <= 0.0:
            raise ValidationError("image measurements sigma_px must be positive")

    @property
    def n(self) -> int:
        return int(len(self.world_ned_m))

    @property
    def n_lines(self) -> int:
        return int(np.count_nonzero(self.is_line))

    @property
    def n_points(self) -> int:
        return self.n - self.n_lines

    @property
    def one_d(self) -> NDArray[np.bool_]:
        """Rows measured along the normal only (point-to-line lines)."""
        return np.asarray(self.is_line) & (self.line_residual is LineResidual.POINT_TO_LINE)

    @property
    def dim(self) -> int:
        """Residual dimension: 2 per correspondence, 1 per point-to-line line correspondence."""
        return 2 * self.n - int(np.count_nonzero(self.one_d))

    def subset(self, keep: NDArray[np.bool_]) -> ImageMeasurements:
        from dataclasses import replace

        k = np.asarray(keep, dtype=bool)
        return replace(
            self,
            world_ned_m=self.world_ned_m[k],
            uv_px=self.uv_px[k],
            normal_px=self.normal_px[k],
            sigma_px=self.sigma_px[k],
            is_line=np.asarray(self.is_line)[k],
        )


def prepare_measurements(
    cam: CameraIntrinsics,
    T_body_cam: Pose,
    point_world_ned_m: FloatArray,
    point_uv_px: FloatArray,
    line_world_ned_m: FloatArray,
    line_uv_px: FloatArray,
    line_normal_px: FloatArray,
    point_sigma_px: float,
    line_sigma_px: float,
    line_residual: LineResidual,
    min_depth_m: float = 0.2,
) -> ImageMeasurements:
    """Validate raw correspondences (image pixels of ``cam``) and convert them for the image factor.

    Points (N, 3)/(N, 2); lines (M, 3)/(M, 2)/(M, 2) with unit search normals. With distortion, measured
    pixels are undistorted (OpenCV) to normalised coordinates and mapped through ``K`` to ideal pixels; a
    normal is carried over by undistorting a second point 0.5 px along the line tangent (perpendicular to the
    normal). Raises ValidationError on wrong shapes, NaN/inf or zero normals.
    """
    P = np.asarray(point_world_ned_m, dtype=np.float64).reshape(-1, 3)
    up = np.asarray(point_uv_px, dtype=np.float64).reshape(-1, 2)
    L = np.asarray(line_world_ned_m, dtype=np.float64).reshape(-1, 3)
    ul = np.asarray(line_uv_px, dtype=np.float64).reshape(-1, 2)
    nl = np.asarray(line_normal_px, dtype=np.float64).reshape(-1, 2)
    if len(P) != len(up):
        raise ValidationError(f"correspondences: {len(P)} point world positions but {len(up)} point pixels")
    if not len(L) == len(ul) == len(nl):
        raise ValidationError(
            f"correspondences: line arrays disagree in length ({len(L)} world, {len(ul)} pixels, {len(nl)} normals)"
        )
    for name, a in (
        ("point_world_ned_m", P),
        ("point_uv_px", up),
        ("line_world_ned_m", L),
        ("line_uv_px", ul),
        ("line_normal_px", nl),
    ):
        require_finite(f"correspondences {name}", a)
    require_finite("image sigmas", [point_sigma_px, line_sigma_px])
    if point_sigma_px <= 0.0 or line_sigma_px <= 0.0:
        raise ValidationError(f"image sigmas must be positive, got {point_sigma_px}, {line_sigma_px} px")
    norms = np.linalg.norm(nl, axis=1)
    if len(nl) and np.min(norms) < 1e-9:
        raise ValidationError("correspondences line_normal_px contains a zero vector")
    nl = nl / norms[:, None] if len(nl) else nl
    if cam.has_distortion:
        up = _ideal_pixels(cam, up)
        tangent = np.stack([-nl[:, 1], nl[:, 0]], axis=1)
        a = _ideal_pixels(cam, ul)
        b = _ideal_pixels(cam, ul + 0.5 * tangent)
        t_ideal = b - a
        t_norm = np.linalg.norm(t_ideal, axis=1)
        t_ideal = t_ideal / np.maximum(t_norm, 1e-12)[:, None]
        n_new = np.stack([t_ideal[:, 1], -t_ideal[:, 0]], axis=1)
        # Keep the original orientation of the normal (sign is irrelevant to the residual, but be tidy).
        n_new *= np.where(np.sum(n_new * nl, axis=1) < 0.0, -1.0, 1.0)[:, None]
        ul, nl = a, n_new
    world = np.concatenate([P, L])
    uv = np.concatenate([up, ul])
    normal = np.concatenate([np.zeros((len(P), 2)), nl])
    sigma = np.concatenate([np.full(len(P), float(point_sigma_px)), np.full(len(L), float(line_sigma_px))])
    is_line = np.concatenate([np.zeros(len(P), dtype=bool), np.ones(len(L), dtype=bool)])
    return ImageMeasurements(
        world,
        uv,
        normal,
        sigma,
        is_line,
        line_residual,
        cam.fx_px,
        cam.fy_px,
        cam.cx_px,
        cam.cy_px,
        T_body_cam,
        min_depth_m,
    )


def _ideal_pixels(cam: CameraIntrinsics, uv_px: FloatArray) -> FloatArray:
    if len(uv_px) == 0:
        return np.zeros((0, 2))
    xy = cam.undistort_pixels(uv_px)
    return np.stack([cam.fx_px * xy[:, 0] + cam.cx_px, cam.fy_px * xy[:, 1] + cam.cy_px], axis=1)


# ---- residuals and Jacobians ----------------------------------------------------------------------
class ImageKernel:
    """Precomputed, vectorised residual/Jacobian evaluation of one :class:`ImageMeasurements`.

    Built once per image factor so that each linearisation is a handful of numpy operations on (K,) arrays.
    """

    def __init__(self, meas: ImageMeasurements, loss: RobustLoss = RobustLoss.HUBER, k: float | None = None):
        self.meas = meas
        self.loss = loss
        self.k = DEFAULT_ROBUST_K[loss] if k is None else float(k)
        if loss is not RobustLoss.NONE and not self.k > 0.0:
            raise ValidationError(f"robust loss threshold k must be positive, got {self.k}")
        Rbc, tbc = meas.T_body_cam.R, meas.T_body_cam.t
        self._M = np.ascontiguousarray(Rbc.T)  # p_c = M (p_b - t_bc)
        # cross(m_i, p) = p @ skew(m_i)^T for the three rows m_i of M, side by side: (3, 9).
        sk = [np.array([[0.0, -m[2], m[1]], [m[2], 0.0, -m[0]], [-m[1], m[0], 0.0]]) for m in self._M]
        self._Xc = np.ascontiguousarray(np.concatenate([q.T for q in sk], axis=1))
        self._c = Rbc.T @ tbc
        self._P = np.ascontiguousarray(meas.world_ned_m)
        self._uv = np.ascontiguousarray(meas.uv_px)
        self._inv_s = 1.0 / np.asarray(meas.sigma_px, dtype=np.float64)
        one_d = meas.one_d
        two_idx, one_idx = np.nonzero(~one_d)[0], np.nonzero(one_d)[0]
        n2 = len(two_idx)
        # prepare_measurements puts points before lines: the rows usually split into two slices (no copies).
        contiguous = np.array_equal(two_idx, np.arange(n2)) and np.array_equal(one_idx, np.arange(n2, len(one_d)))
        self._two: slice | NDArray[np.int64] = slice(0, n2) if contiguous else two_idx
        self._one: slice | NDArray[np.int64] = slice(n2, len(one_d)) if contiguous else one_idx
        self._n1 = np.ascontiguousarray(meas.normal_px[one_idx])
        self._n1x, self._n1y = self._n1[:, 0:1], self._n1[:, 1:2]
        self._all_two = len(one_idx) == 0
        self.dim = 2 * n2 + len(one_idx)
        # Constants and work arrays of errors() (fixed size per kernel).
        K = meas.n
        self._MT = np.ascontiguousarray(self._M.T)
        self._zmin = float(meas.min_depth_m)
        self._f = np.array([meas.fx_px, meas.fy_px])
        self._cxy = np.array([meas.cx_px, meas.cy_px])
        self._inv_s2 = self._inv_s[:, None]
        self._fs = self._f[None, :] * self._inv_s[:, None]
        self._D = np.zeros((3, K, 6))
        self._D[:, :, 3:] = -self._M[:, None, :]

    def errors(
        self, R: FloatArray, t: FloatArray, jacobian: bool, world_ned_m: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray | None, NDArray[np.bool_]]:
        """Whitened 2D errors (K, 2), their Jacobians (K, 2, 6) or None, validity (K,): see
        reprojection_errors. ``world_ned_m``: the model points to use instead of the measurements' own (K, 3)."""
        P = self._P if world_ned_m is None else world_ned_m
        p_b = (P - t) @ R  # rows: R^T (P - t)
        p_c = p_b @ self._MT - self._c
        Z = p_c[:, 2]
        valid = self._zmin < Z
        iz = 1.0 / np.where(valid, Z, np.inf)  # 0 where invalid
        xy = p_c[:, :2] * iz[:, None]
        e = (xy * self._f + self._cxy - self._uv) * self._inv_s2
        e *= valid[:, None]
        if not jacobian:
            return e, None, valid
        # d(p_c)/d(xi) = [rows m_i x p_b | -M] (K, 3, 6), m_i the rows of M = R_bc^T (d p_b = [p_b]x w - v);
        # d(e)/d(p_c) = s^-1 [[fx/Z, 0, -fx x/Z], [0, fy/Z, -fy y/Z]] (K, 2, 3); zero where invalid (iz = 0).
        D = self._D  # (3, K, 6): row i of d(p_c)/d(xi) for every correspondence
        D[:, :, :3] = (p_b @ self._Xc).reshape(-1, 3, 3).transpose(1, 0, 2)
        J = np.empty((len(Z), 2, 6))
        np.multiply((self._fs[:, 0] * iz)[:, None], D[0] - xy[:, 0:1] * D[2], out=J[:, 0, :])
        np.multiply((self._fs[:, 1] * iz)[:, None], D[1] - xy[:, 1:2] * D[2], out=J[:, 1, :])
        return e, J, valid

    def residual(
        self,
        R: FloatArray,
        t: FloatArray,
        jacobian: bool = True,
        world_ned_m: FloatArray | None = None,
        dP_dtheta: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray | None]:
        """Robust residual (dim,) and Jacobian (dim, 6): 2D rows first, then the 1D point-to-line rows.

        ``world_ned_m`` (K, 3): model points to use instead of the measurements' own, when they depend on further
        parameters ``theta`` (m of them) with ``dP_dtheta`` (K, 3, m): the Jacobian then has ``6 + m`` columns,
        the pose's then theta's (``d e / d P = -J_v R^T``, ``J_v`` the columns of the pose's translation).
        """
        e, J, _ = self.errors(R, t, jacobian, world_ned_m)
        if J is not None and dP_dtheta is not None:
            dP_body = np.einsum("ij,kjm->kim", R.T, dP_dtheta)  # R^T dP/dtheta, (K, 3, m)
            J = np.concatenate([J, -np.einsum("kab,kbm->kam", J[:, :, 3:], dP_body)], axis=2)
        two, one = self._two, self._one
        e2 = e if self._all_two else e[two]
        e1 = e[one]
        r1 = self._n1x[:, 0] * e1[:, 0] + self._n1y[:, 0] * e1[:, 1]
        J2 = J1 = None
        if J is not None:
            J2 = J if self._all_two else J[two]
            Jo = J[one]
            J1 = self._n1x * Jo[:, 0, :] + self._n1y * Jo[:, 1, :]
        s = (
            np.concatenate([np.sqrt(e2[:, 0] ** 2 + e2[:, 1] ** 2), np.abs(r1)])
            if self.loss is not RobustLoss.NONE
            else None
        )
        # Huber with every residual inside its quadratic zone is plain least squares: nothing to scale.
        if s is not None and not (self.loss is RobustLoss.HUBER and (len(s) == 0 or s.max() <= self.k)):
            rho, w = robust_rho_weight(self.loss, self.k, s)
            f = np.where(s > 1e-9, np.sqrt(2.0 * rho) / np.maximum(s, 1e-9), 1.0)
            n2 = len(e2)
            e2 = e2 * f[:n2, None]
            r1 = r1 * f[n2:]
            if J2 is not None and J1 is not None:
                sw = np.sqrt(w)
                J2 = J2 * sw[:n2, None, None]
                J1 = J1 * sw[n2:, None]
        r = np.concatenate([e2.ravel(), r1])
        if J2 is None or J1 is None:
            return r, None
        return r, np.concatenate([J2.reshape(-1, J2.shape[-1]), J1])


def reprojection_errors(
    meas: ImageMeasurements, R_world_body: FloatArray, t_world_body: FloatArray, jacobian: bool = True
) -> tuple[FloatArray, FloatArray | None, NDArray[np.bool_]]:
    """Whitened 2D reprojection errors of every correspondence at pose ``(R, t)``, before any robust loss.

    Returns ``e`` (K, 2) = ``(u_hat - m) / sigma``, ``J`` (K, 2, 6) = ``de / dxi`` in GTSAM's Pose3 tangent
    ``[omega, v]`` (body frame) or None, and ``valid`` (K,) (depth above ``min_depth_m``; invalid rows are 0).
    """
    k = ImageKernel(meas, RobustLoss.NONE)
    return k.errors(np.asarray(R_world_body, dtype=np.float64), np.asarray(t_world_body, dtype=np.float64), jacobian)


def image_residual(
    meas: ImageMeasurements,
    R_world_body: FloatArray,
    t_world_body: FloatArray,
    loss: RobustLoss = RobustLoss.HUBER,
    k: float | None = None,
    jacobian: bool = True,
) -> tuple[FloatArray, FloatArray | None]:
    """The image factor's residual vector (``meas.dim``,) and Jacobian (``meas.dim``, 6), robust loss applied.

    Rows: first the 2D rows (points, and lines when point-to-point) in correspondence order, then the 1D
    point-to-line rows. With ``loss`` NONE the Jacobian is the exact derivative of the residual.
    """
    kern = ImageKernel(meas, loss, k)
    return kern.residual(
        np.asarray(R_world_body, dtype=np.float64), np.asarray(t_world_body, dtype=np.float64), jacobian
    )


def image_information(
    meas: ImageMeasurements,
    R_world_body: FloatArray,
    t_world_body: FloatArray,
    loss: RobustLoss = RobustLoss.HUBER,
    k: float | None = None,
) -> FloatArray:
    """Gauss-Newton information ``J^T J`` (6, 6) of the image factor at a pose (tangent ``[omega, v]``)."""
    _, H = image_residual(meas, R_world_body, t_world_body, loss, k, jacobian=True)
    assert H is not None
    return H.T @ H


def image_factor(
    key: int, meas: ImageMeasurements, loss: RobustLoss = RobustLoss.HUBER, k: float | None = None
) -> gtsam.CustomFactor:
    """One ``gtsam.CustomFactor`` on ``key`` (Pose3 ``T_world_body``) for all of a keyframe's
    correspondences."""
    import gtsam

    if meas.n == 0:
        raise ValidationError("image factor needs at least one correspondence")
    kern = ImageKernel(meas, loss, k)

    def error_func(this: gtsam.CustomFactor, values: gtsam.Values, H: Any) -> FloatArray:
        P = values.atPose3(this.keys()[0])
        r, J = kern.residual(P.rotation().matrix(), P.translation(), jacobian=H is not None)
        if H is not None:
            H[0] = J
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(kern.dim), [key], error_func)
