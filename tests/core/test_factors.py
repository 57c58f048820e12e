"""Image, relative-motion and prior factors: Jacobians against numerical differentiation, robust losses vs
GTSAM."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from companion.core.camera import CameraIntrinsics, project_points
from companion.core.factors import (
    DEFAULT_ROBUST_K,
    LineResidual,
    RobustLoss,
    drift_rate_factor,
    from_gtsam_pose,
    image_factor,
    image_residual,
    pose_prior_factor,
    prepare_measurements,
    relative_motion_factor,
    reprojection_errors,
    robust_rho_weight,
    tilt_factor,
    to_gtsam_pose,
)
from companion.core.frames import CameraMount, Pose, look_at, so3_exp
from companion.errors import ValidationError

MOUNT = CameraMount(offset_frd_m=(0.2, -0.05, 0.1), pitch_deg=10.0, yaw_deg=-5.0)
CAM = CameraIntrinsics.from_fov(320, 240, 70.0)
CAM_DIST = CameraIntrinsics(320, 240, 230.0, 232.0, 161.0, 118.0, (-0.12, 0.03, 0.001, -0.0005, 0.0))


def _scene(rng: np.random.Generator, n_points: int = 6, n_lines: int = 12, cam: CameraIntrinsics = CAM):
    """A body pose looking at random world points 20-40 m ahead, and their exact projections (+ jitter)."""
    T_world_cam = look_at([-30.0, 5.0, -40.0], [0.0, 0.0, -45.0])
    T_world_body = T_world_cam @ MOUNT.T_body_cam.inverse()
    n = n_points + n_lines
    pts_cam = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-6, 6, n), rng.uniform(20, 40, n)])
    world = T_world_cam.apply(pts_cam)
    uv = project_points(cam, T_world_cam.inverse(), world).uv_px + rng.normal(0, 1.5, (len(world), 2))
    normals = rng.normal(size=(n_lines, 2))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return T_world_body, world[:n_points], uv[:n_points], world[n_points:], uv[n_points:], normals


def _meas(rng, line_residual=LineResidual.POINT_TO_POINT, cam=CAM):
    T, P, up, L, ul, nl = _scene(rng, cam=cam)
    return T, prepare_measurements(cam, MOUNT.T_body_cam, P, up, L, ul, nl, 1.5, 2.5, line_residual)


@pytest.mark.parametrize("line_residual", list(LineResidual))
@pytest.mark.parametrize("cam", [CAM, CAM_DIST], ids=["pinhole", "distorted"])
def test_image_jacobian_matches_numerical(line_residual: LineResidual, cam: CameraIntrinsics) -> None:
    rng = np.random.default_rng(1)
    T, meas = _meas(rng, line_residual, cam)
    # Linearise away from the measurement's optimum so residuals are not tiny.
    P = to_gtsam_pose(T).retract(np.array([0.01, -0.02, 0.015, 0.3, -0.2, 0.1]))

    def h(p: gtsam.Pose3) -> np.ndarray:
        return image_residual(meas, p.rotation().matrix(), p.translation(), RobustLoss.NONE, jacobian=False)[0]

    r, H = image_residual(meas, P.rotation().matrix(), P.translation(), RobustLoss.NONE)
    assert r.shape == (meas.dim,) and H is not None and H.shape == (meas.dim, 6)
    assert meas.dim == 2 * 6 + (12 if line_residual is LineResidual.POINT_TO_LINE else 24)
    H_num = numericalDerivative11(h, P, 1e-6)
    np.testing.assert_allclose(H, H_num, rtol=1e-5, atol=1e-5 * np.abs(H).max())


def test_reprojection_zero_at_exact_measurements_and_invalid_behind_camera() -> None:
    rng = np.random.default_rng(2)
    T, P, _, L, _, nl = _scene(rng)
    T_world_cam = T @ MOUNT.T_body_cam
    exact_p = project_points(CAM, T_world_cam.inverse(), P).uv_px
    exact_l = project_points(CAM, T_world_cam.inverse(), L).uv_px
    meas = prepare_measurements(
        CAM, MOUNT.T_body_cam, P, exact_p, L, exact_l, nl, 2.0, 2.0, LineResidual.POINT_TO_POINT
    )
    e, _, valid = reprojection_errors(meas, T.R, T.t)
    assert valid.all()
    np.testing.assert_allclose(e, 0.0, atol=1e-9)
    # Turned around 180 deg about the vertical: every point is behind the camera and contributes nothing.
    T_back = Pose(T.R @ so3_exp([0.0, 0.0, np.pi]), T.t)
    e, J, valid = reprojection_errors(meas, T_back.R, T_back.t)
    assert not valid.any()
    assert np.all(e == 0.0) and J is not None and np.all(J == 0.0)


@pytest.mark.parametrize("loss", [RobustLoss.HUBER, RobustLoss.CAUCHY, RobustLoss.TUKEY])
def test_robust_losses_match_gtsam_mestimators(loss: RobustLoss) -> None:
    k = DEFAULT_ROBUST_K[loss]
    est = {
        RobustLoss.HUBER: gtsam.noiseModel.mEstimator.Huber,
        RobustLoss.CAUCHY: gtsam.noiseModel.mEstimator.Cauchy,
        RobustLoss.TUKEY: gtsam.noiseModel.mEstimator.Tukey,
    }[loss].Create(k)
    s = np.array([0.0, 0.3, 1.0, k * 0.999, k * 1.001, 3.0, 7.5, 40.0])
    rho, w = robust_rho_weight(loss, k, s)
    np.testing.assert_allclose(rho, [est.loss(float(v)) for v in s], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(w[1:], [est.weight(float(v)) for v in s[1:]], rtol=1e-12, atol=1e-12)


def test_robust_factor_error_is_sum_of_losses_and_downweights_outliers() -> None:
    rng = np.random.default_rng(3)
    T, meas = _meas(rng)
    uv = meas.uv_px.copy()
    uv[0] += [40.0, -30.0]  # one gross outlier
    from dataclasses import replace

    meas = replace(meas, uv_px=uv)
    P = to_gtsam_pose(T)
    values = gtsam.Values()
    values.insert(0, P)
    f = image_factor(0, meas, RobustLoss.HUBER)
    e, _, _ = reprojection_errors(meas, T.R, T.t, jacobian=False)
    rho, w = robust_rho_weight(RobustLoss.HUBER, DEFAULT_ROBUST_K[RobustLoss.HUBER], np.linalg.norm(e, axis=1))
    assert f.error(values) == pytest.approx(float(rho.sum()), rel=1e-10)
    assert w[0] < 0.1 and w[0] == pytest.approx(DEFAULT_ROBUST_K[RobustLoss.HUBER] / np.linalg.norm(e[0]))
    # Its linearisation carries the IRLS weights: the outlier's rows are scaled by sqrt(w).
    _, H_plain = image_residual(meas, T.R, T.t, RobustLoss.NONE)
    _, H_rob = image_residual(meas, T.R, T.t, RobustLoss.HUBER)
    assert H_plain is not None and H_rob is not None
    np.testing.assert_allclose(H_rob[:2], np.sqrt(w[0]) * H_plain[:2], rtol=1e-12)
    lin = f.linearize(values)
    A = lin.jacobian()[0]
    np.testing.assert_allclose(np.abs(A[:, :6]), np.abs(H_rob), rtol=1e-9, atol=1e-12)


def test_between_and_prior_factor_errors_follow_gtsam_conventions() -> None:
    T0 = Pose(so3_exp([0.1, -0.2, 0.3]), np.array([1.0, 2.0, -3.0]))
    T1 = T0 @ Pose(so3_exp([0.0, 0.02, 0.05]), np.array([0.7, 0.1, 0.0]))
    values = gtsam.Values()
    values.insert(0, to_gtsam_pose(T0))
    values.insert(1, to_gtsam_pose(T1))
    f = relative_motion_factor(0, 1, T0.inverse() @ T1, 0.1, 0.01)
    assert f.error(values) == pytest.approx(0.0, abs=1e-18)
    # A 0.2 m body-frame translation error with sigma 0.1 m gives a whitened error of 2 -> error() = 2.
    f_off = relative_motion_factor(0, 1, T0.inverse() @ T1 @ Pose(np.eye(3), np.array([0.0, 0.2, 0.0])), 0.1, 0.01)
    assert f_off.error(values) == pytest.approx(2.0, rel=1e-9)
    p = pose_prior_factor(0, T0, 0.5, 0.05)
    assert p.error(values) == pytest.approx(0.0, abs=1e-18)
    assert from_gtsam_pose(to_gtsam_pose(T1)).is_close(T1, 1e-12, 1e-12)


def test_tilt_factor_holds_roll_and_pitch_but_not_yaw_or_position() -> None:
    T = Pose(so3_exp([0.05, -0.08, 1.2]), np.array([10.0, -4.0, -30.0]))
    f = tilt_factor(0, T, 0.01)

    def error(P: Pose) -> float:
        v = gtsam.Values()
        v.insert(0, to_gtsam_pose(P))
        return float(f.error(v))

    assert error(T) == pytest.approx(0.0, abs=1e-18)
    # Yaw about the world's down axis and any translation leave gravity in the body where it was.
    assert error(Pose(so3_exp([0.0, 0.0, 0.4]) @ T.R, T.t + 5.0)) == pytest.approx(0.0, abs=1e-12)
    # A 0.02 rad tilt (about a horizontal world axis) with sigma 0.01 rad: whitened 2, error() = 2.
    assert error(Pose(so3_exp([0.02, 0.0, 0.0]) @ T.R, T.t)) == pytest.approx(2.0, rel=1e-3)
    assert error(Pose(so3_exp([0.0, -0.02, 0.0]) @ T.R, T.t)) == pytest.approx(2.0, rel=1e-3)
    with pytest.raises(ValidationError):
        tilt_factor(0, T, 0.0)


def test_prepare_measurements_rejects_bad_input() -> None:
    rng = np.random.default_rng(4)
    _, P, up, L, ul, nl = _scene(rng)
    bad = up.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValidationError, match="point_uv_px"):
        prepare_measurements(CAM, MOUNT.T_body_cam, P, bad, L, ul, nl, 2.0, 2.0, LineResidual.POINT_TO_POINT)
    Lb = L.copy()
    Lb[0, 2] = np.inf
    with pytest.raises(ValidationError, match="line_world_ned_m"):
        prepare_measurements(CAM, MOUNT.T_body_cam, P, up, Lb, ul, nl, 2.0, 2.0, LineResidual.POINT_TO_POINT)
    with pytest.raises(ValidationError, match="zero vector"):
        prepare_measurements(CAM, MOUNT.T_body_cam, P, up, L, ul, nl * 0.0, 2.0, 2.0, LineResidual.POINT_TO_LINE)
    with pytest.raises(ValidationError, match="length"):
        prepare_measurements(CAM, MOUNT.T_body_cam, P, up, L, ul[:-1], nl, 2.0, 2.0, LineResidual.POINT_TO_LINE)
    with pytest.raises(ValidationError, match="sigmas"):
        prepare_measurements(CAM, MOUNT.T_body_cam, P, up, L, ul, nl, 0.0, 2.0, LineResidual.POINT_TO_LINE)


def test_distorted_measurements_are_undistorted_to_ideal_pixels() -> None:
    rng = np.random.default_rng(5)
    T, P, _, L, _, nl = _scene(rng, cam=CAM_DIST)
    T_cam_world = (T @ MOUNT.T_body_cam).inverse()
    up = project_points(CAM_DIST, T_cam_world, P).uv_px  # exact distorted projections
    ul = project_points(CAM_DIST, T_cam_world, L).uv_px
    meas = prepare_measurements(CAM_DIST, MOUNT.T_body_cam, P, up, L, ul, nl, 2.0, 2.0, LineResidual.POINT_TO_POINT)
    e, _, _ = reprojection_errors(meas, T.R, T.t)
    np.testing.assert_allclose(e, 0.0, atol=1e-5)  # OpenCV's iterative undistortion converges to ~1e-5 px
    np.testing.assert_allclose(np.linalg.norm(meas.normal_px[meas.is_line], axis=1), 1.0, rtol=1e-12)


def test_drift_rate_factor_is_zero_for_a_steady_drift_and_its_jacobians_match_numerical() -> None:
    rng = np.random.default_rng(4)
    poses = [Pose(so3_exp(rng.normal(0.0, 0.5, 3)), rng.normal(0.0, 5.0, 3)) for _ in range(3)]
    dt_ab, dt_bc = 0.3, 0.45
    rate = np.array([0.02, -0.03, 0.01])  # m/s, the same over both steps
    d_ab = poses[1].t - poses[0].t - rate * dt_ab
    d_bc = poses[2].t - poses[1].t - rate * dt_bc
    f = drift_rate_factor((0, 1, 2), d_ab, d_bc, dt_ab, dt_bc, 0.01)
    values = gtsam.Values()
    for i, P in enumerate(poses):
        values.insert(i, to_gtsam_pose(P))
    assert f.error(values) == pytest.approx(0.0, abs=1e-20)
    # A rate change of 0.02 m/s along north between the steps, with sigma 0.01 sqrt((0.3 + 0.45) / 2):
    f_off = drift_rate_factor((0, 1, 2), d_ab, d_bc - np.array([0.02 * dt_bc, 0.0, 0.0]), dt_ab, dt_bc, 0.01)
    sigma = 0.01 * np.sqrt(0.375)
    assert f_off.error(values) == pytest.approx(0.5 * (0.02 / sigma) ** 2, rel=1e-9)
    A, _ = f_off.linearize(values).jacobian()
    for i in range(3):

        def e(P: gtsam.Pose3, i: int = i) -> np.ndarray:
            v = gtsam.Values(values)
            v.update(i, P)
            return np.asarray(f_off.unwhitenedError(v))

        H_num = numericalDerivative11(e, values.atPose3(i), 1e-6)
        np.testing.assert_allclose(A[:, 6 * i : 6 * i + 6] * sigma, H_num, atol=1e-6)
    with pytest.raises(ValidationError, match="drift-rate"):
        drift_rate_factor((0, 1, 2), d_ab, d_bc, 0.0, dt_bc, 0.01)
    with pytest.raises(ValidationError, match="drift-rate"):
        drift_rate_factor((0, 1, 2), d_ab * np.nan, d_bc, dt_ab, dt_bc, 0.01)
