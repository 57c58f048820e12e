"""The nacelle's yaw as a state of the pose graph: the surveyed rotor is off by a few degrees, and the graph
estimates by how much.

A nacelle turns with the wind; the yaw a survey or a SCADA log gives is good to a few degrees
(``GraphConfig.nacelle_yaw_sigma_deg``). Every rotor landmark (hub, blades, tips, the nacelle's line) is then
off by the same rotation about the tower's vertical axis, ``r * psi`` for a landmark ``r`` metres from it: one
error shared by every keyframe, not a new one in each. Weighting each sample by ``r * sigma`` (what the graph
did before) lets a hundred keyframes average that shared error away: the estimate then follows the surveyed
rotor (its yaw off by the survey's error, its position by ``r_drone * psi``), with a covariance that denies it.

So ``psi`` is one variable (``Symbol('n', 0)``, a 1-vector, radians) with the survey's prior
``N(0, sigma^2)``: a rotor landmark ``P`` of the turbine description is seen at ``A(psi) P`` (:func:`rotate_points`,
a rotation by ``psi`` about the tower's axis), and each keyframe that sees one has its image factor on its
pose and ``psi`` (:func:`nacelle_image_factor`). The round tower is the same at any ``psi`` (its landmarks lie
on the axis): the rotor fixes the drone relative to the rotor, the tower and the GPS/IMU trajectory fix where
the drone is in the world, and the difference is ``psi``.

The association works in the description's frame: the turbine seen from ``T`` with its rotor turned by ``psi``
is the description seen from ``A(-psi) T`` (:func:`model_pose`), as the tower does not change; so
``measure()`` is called at that pose, and the correspondences keep the description's landmarks. The innovation
gate and the keyframe's own fit use the current estimate of ``psi`` and add its current uncertainty as
``r * sigma_psi`` per landmark (as before, but with the uncertainty left after the flight so far).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from companion.core.factors import ImageKernel, ImageMeasurements, RobustLoss
from companion.core.frames import FloatArray, Pose
from companion.errors import ValidationError, require_finite

if TYPE_CHECKING:
    import gtsam

#: The nacelle yaw is the GTSAM variable ``Symbol('n', 0)``.
NACELLE_KEY_CHAR = "n"
#: iSAM2 relinearises the nacelle yaw when its update exceeds this (rad). Every rotor image factor is then
#: relinearised, so not at every small change; the linearisation error of 0.01 rad (0.57 deg) is r * 0.01^2 / 2:
#: 2 mm at a blade tip 45 m out. Cost: the state is in every keyframe's conditional, so each update's
#: back-substitution may reach every keyframe: synthetic 600-keyframe arc, median solve of the first and last 50
#: keyframes 53 and 52 ms with the state, 27 and 42 ms without (load average 13-18, so noisy); hour-long
#: flights not measured.
NACELLE_RELINEARIZE_RAD = 0.01
#: Landmarks nearer the tower's axis than this (m) do not move with the nacelle (the tower's own: on the axis).
ON_AXIS_M = 0.5


def nacelle_key() -> int:
    import gtsam

    return int(gtsam.symbol(NACELLE_KEY_CHAR, 0))


def _rz(angle_rad: float) -> FloatArray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotate_points(points_ned_m: FloatArray, axis_ne_m: tuple[float, float], angle_rad: float) -> FloatArray:
    """``A(angle) P``: world points turned by ``angle`` (rad, NED yaw sense: north towards east) about the
    vertical axis through ``axis_ne_m``."""
    c = np.array([axis_ne_m[0], axis_ne_m[1], 0.0])
    return c + (np.asarray(points_ned_m, dtype=np.float64).reshape(-1, 3) - c) @ _rz(angle_rad).T


def model_pose(T_world_body: Pose, axis_ne_m: tuple[float, float], angle_rad: float) -> Pose:
    """``A(-angle) T``: where, in the turbine description's frame, a body at ``T`` sees the turbine whose rotor is
    turned by ``angle`` from the description's (the tower is the same either way)."""
    Rz = _rz(-angle_rad)
    c = np.array([axis_ne_m[0], axis_ne_m[1], 0.0])
    return Pose(Rz @ T_world_body.R, c + Rz @ (T_world_body.t - c))


def radii_m(points_ned_m: FloatArray, axis_ne_m: tuple[float, float]) -> FloatArray:
    """Horizontal distance (m) of each point from the tower's axis."""
    P = np.asarray(points_ned_m, dtype=np.float64).reshape(-1, 3)
    return np.asarray(np.hypot(P[:, 0] - axis_ne_m[0], P[:, 1] - axis_ne_m[1]))


def moves_with_nacelle(meas: ImageMeasurements, axis_ne_m: tuple[float, float]) -> bool:
    """Whether any of the measurements' landmarks lies off the tower's axis (a rotor landmark)."""
    return bool(meas.n and np.any(radii_m(meas.world_ned_m, axis_ne_m) > ON_AXIS_M))


@dataclass
class NacelleYaw:
    """The state's current estimate and 1-sigma (rad) and where the tower's axis stands; ``prior_*``: the
    prior of the graph it belongs to (the survey's, or a previous graph's estimate carried over)."""

    axis_ne_m: tuple[float, float]
    prior_rad: float
    prior_sigma_rad: float
    estimate_rad: float = 0.0
    sigma_rad: float = 0.0
    inserted: bool = False

    def __post_init__(self) -> None:
        require_finite("nacelle yaw prior", [self.prior_rad, self.prior_sigma_rad, *self.axis_ne_m])
        if self.prior_sigma_rad <= 0.0:
            raise ValidationError(f"nacelle yaw prior sigma must be positive, got {self.prior_sigma_rad}")
        self.estimate_rad, self.sigma_rad = self.prior_rad, self.prior_sigma_rad

    def model_pose(self, T_world_body: Pose) -> Pose:
        """:func:`model_pose` at the current estimate."""
        return model_pose(T_world_body, self.axis_ne_m, self.estimate_rad)

    def corrected(self, meas: ImageMeasurements, T_world_body: Pose, focal_px: float) -> ImageMeasurements:
        """``meas`` with its landmarks turned by the current estimate, and each one's pixel sigma grown by the
        estimate's uncertainty ``r * sigma`` at its depth from ``T_world_body`` (for the gate and the keyframe's
        own fit, which do not hold the state)."""
        if meas.n == 0:
            return meas
        P = rotate_points(meas.world_ned_m, self.axis_ne_m, self.estimate_rad)
        r = radii_m(P, self.axis_ne_m)
        T_cam_world = (T_world_body @ meas.T_body_cam).inverse()
        z = T_cam_world.apply(P)[:, 2]
        extra = focal_px * r * self.sigma_rad / np.maximum(z, meas.min_depth_m)
        return replace(meas, world_ned_m=P, sigma_px=np.sqrt(meas.sigma_px**2 + extra**2))

    def rotated(self, meas: ImageMeasurements) -> ImageMeasurements:
        """``meas`` with its landmarks turned by the current estimate (sigmas unchanged)."""
        if meas.n == 0:
            return meas
        return replace(meas, world_ned_m=rotate_points(meas.world_ned_m, self.axis_ne_m, self.estimate_rad))

    def prior_factor(self, key: int) -> gtsam.NonlinearFactor:
        import gtsam

        return gtsam.PriorFactorVector(
            key, np.array([self.prior_rad]), gtsam.noiseModel.Isotropic.Sigma(1, self.prior_sigma_rad)
        )


def nacelle_image_factor(
    pose_key: int,
    yaw_key: int,
    meas: ImageMeasurements,
    axis_ne_m: tuple[float, float],
    loss: RobustLoss = RobustLoss.HUBER,
    k: float | None = None,
) -> gtsam.CustomFactor:
    """One ``gtsam.CustomFactor`` on a keyframe's pose and the nacelle yaw: ``meas``'s landmarks (the turbine
    description's) seen at ``A(psi) P``; the Jacobian in ``psi`` from ``d A(psi) P / d psi = e_z x (A(psi) P - c)``
    (:meth:`companion.core.factors.ImageKernel.residual` with ``dP_dtheta``)."""
    import gtsam

    if meas.n == 0:
        raise ValidationError("image factor needs at least one correspondence")
    kern = ImageKernel(meas, loss, k)
    P0 = np.asarray(meas.world_ned_m, dtype=np.float64)
    c = np.array([axis_ne_m[0], axis_ne_m[1], 0.0])
    K = len(P0)

    def error_func(this: gtsam.CustomFactor, values: gtsam.Values, H: Any) -> FloatArray:
        keys = this.keys()
        T = values.atPose3(keys[0])
        psi = float(values.atVector(keys[1])[0])
        P = c + (P0 - c) @ _rz(psi).T
        q = P - c
        dP = np.zeros((K, 3, 1))
        dP[:, 0, 0], dP[:, 1, 0] = -q[:, 1], q[:, 0]
        R = np.asarray(T.rotation().matrix())
        r, J = kern.residual(R, np.asarray(T.translation()), jacobian=H is not None, world_ned_m=P, dP_dtheta=dP)
        if H is not None:
            assert J is not None
            H[0] = np.ascontiguousarray(J[:, :6])
            H[1] = np.ascontiguousarray(J[:, 6:])
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(kern.dim), [pose_key, yaw_key], error_func)
