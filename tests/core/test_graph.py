"""Keyframe pose graph: iSAM2 = batch Gauss-Newton oracle, a simulated flight, degenerate geometry, bad
input."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics, project_points
from companion.core.correction_filter import apply_correction, correction_from_poses
from companion.core.factors import LineResidual
from companion.core.frames import CameraMount, FloatArray, Pose, euler_rpy_from_rotation, look_at, so3_exp
from companion.core.graph import (
    PAPER_GRAPH,
    BatchGaussNewton,
    BodyWidths,
    GraphConfig,
    GraphSeed,
    KeyframeEstimator,
    RelativeMotionFrame,
    px4_pose_covariance,
    relative_motion,
)
from companion.core.search import Correspondences
from companion.core.skeleton import TurbineModel
from companion.errors import ConfigError, ValidationError

CAM = CameraIntrinsics.from_fov(320, 240, 70.0)
MOUNT = CameraMount(offset_frd_m=(0.15, 0.0, 0.05), pitch_deg=5.0)
TURBINE = TurbineModel()
SKELETON = TURBINE.skeleton()
DT_USEC = 500_000
#: The synthetic correspondences below are exact projections of the same 3D samples, so the paper's
#: point-to-point line residual is exact for them; tests about the graph (not the line model) use it.
P2P = replace(PAPER_GRAPH, line_residual=LineResidual.POINT_TO_POINT)


def _arc_path(n: int, radius_m: float = 45.0) -> list[Pose]:
    """Keyframes on an arc in front of the rotor, ~0.75 m apart, camera looking at the hub area."""
    poses = []
    for i in range(n):
        a = np.radians(-25.0 + 0.95 * i)
        eye = np.array([radius_m * np.cos(a), radius_m * np.sin(a), -62.0 - 0.1 * i])
        T_world_cam = look_at(eye, [0.0, 0.0, -62.0 - 0.1 * i])
        poses.append(T_world_cam @ MOUNT.T_body_cam.inverse())
    return poses


def _gps_chain(gt: list[Pose], rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> list[Pose]:
    """GPS/IMU poses: the ground-truth relative motions with a random error per step, accumulated."""
    out = [gt[0]]
    for i in range(1, len(gt)):
        err = Pose(so3_exp(rng.normal(0.0, np.radians(sigma_deg), 3)), rng.normal(0.0, sigma_m, 3))
        out.append(out[-1] @ (gt[i - 1].inverse() @ gt[i]) @ err)
    return out


def _exact_measure(T_gt: Pose, jitter_px: float = 0.0, seed: int = 0, skeleton=SKELETON):
    """A measure() returning the ground-truth projections of the skeleton points and line samples.

    The correspondences do not depend on the query pose (only their predicted pixels do), so every
    solver sees the same factors. Search normals are perpendicular to each line's true image direction.
    """
    T_cam_world = (T_gt @ MOUNT.T_body_cam).inverse()
    pts = skeleton.points_ned_m
    ls, li, _ = skeleton.line_samples()
    ends = skeleton.line_endpoints_ned_m
    d_cam = (ends[:, 1] - ends[:, 0]) @ T_cam_world.R.T  # line directions in the camera
    rng = np.random.default_rng(seed)
    pp = project_points(CAM, T_cam_world, pts)
    pl = project_points(CAM, T_cam_world, ls)
    okp, okl = pp.in_image, pl.in_image
    # Image direction of each sample's line: derivative of the projection along the 3D direction.
    pc = T_cam_world.apply(ls)
    dc = d_cam[li]
    z = pc[:, 2:3]
    tangent = (dc[:, :2] * z - pc[:, :2] * dc[:, 2:3]) / z**2 * [CAM.fx_px, CAM.fy_px]
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normals_all = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    up = pp.uv_px[okp] + rng.normal(0.0, jitter_px, (int(okp.sum()), 2))
    ul = pl.uv_px[okl] + rng.normal(0.0, jitter_px, (int(okl.sum()), 2))

    def measure(T_world_body: Pose) -> Correspondences:
        Tq = (T_world_body @ MOUNT.T_body_cam).inverse()
        pred_p = project_points(CAM, Tq, pts[okp]).uv_px
        pred_l = project_points(CAM, Tq, ls[okl]).uv_px
        normals = normals_all[okl]
        return Correspondences(
            np.nonzero(okp)[0],
            pts[okp],
            np.nan_to_num(pred_p),
            up,
            np.ones(int(okp.sum())),
            li[okl],
            ls[okl],
            np.nan_to_num(pred_l),
            ul,
            normals,
            np.ones(int(okl.sum())),
        )

    return measure


def _empty_measure(_: Pose) -> Correspondences:
    return Correspondences.empty()


def _run(estimator, gt, gps, measures):
    return [estimator.add_keyframe(i * DT_USEC, g, m) for i, (g, m) in enumerate(zip(gps, measures, strict=True))]


def _mean_errors(poses: list[Pose], gt: list[Pose]) -> tuple[float, float]:
    d = np.array([p.distance_to(g) for p, g in zip(poses, gt, strict=True)])
    return float(d[:, 0].mean()), float(np.degrees(d[:, 1].mean()))


def test_isam2_agrees_with_batch_gauss_newton_on_the_same_graph() -> None:
    gt = _arc_path(25)
    gps = _gps_chain(gt, np.random.default_rng(11), 0.05, 1.0)
    measures = [_exact_measure(T, jitter_px=0.7, seed=i) for i, T in enumerate(gt)]
    cfg = replace(
        P2P,
        relinearize_threshold_rad=1e-9,
        relinearize_threshold_m=1e-9,
        relinearize_window_keyframes=None,  # relinearise everything: converge exactly
        reassociation_iterations=3,
    )
    isam = KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg)
    batch = BatchGaussNewton(CAM, MOUNT.T_body_cam, replace(cfg, batch_relative_error_tol=1e-14))
    r_isam = _run(isam, gt, gps, measures)
    r_batch = _run(batch, gt, gps, measures)
    isam.refine(max_iterations=30, tol=1e-12)
    batch.refine(max_iterations=5, tol=1e-12)
    e_i, e_b = isam.estimates(), batch.estimates()
    assert sorted(e_i) == sorted(e_b) == list(range(len(gt)))
    for k in e_i:
        dt, dr = e_i[k].distance_to(e_b[k])
        assert dt < 1e-6 and dr < 1e-6, (k, dt, dr)
    # Per-keyframe online outputs agree too: the batch re-solves to convergence, iSAM2 does one Gauss-Newton
    # step per update (4 per keyframe here), so they match to the accuracy of those steps, not 1e-6.
    online = [a.T_world_body.distance_to(b.T_world_body)[0] for a, b in zip(r_isam, r_batch, strict=True)]
    assert max(online) < 3e-3
    np.testing.assert_allclose(r_isam[-1].covariance_6x6, r_batch[-1].covariance_6x6, rtol=2e-2, atol=1e-10)
    for k in (0, 12, len(gt) - 1):
        np.testing.assert_allclose(isam.covariance(k), batch.covariance(k), rtol=1e-5, atol=1e-12)
    # The solution is not trivial: it is neither the GPS/IMU chain nor the ground truth.
    sol = [e_i[k] for k in range(len(gt))]
    assert 0.01 < _mean_errors(sol, gt)[0] < _mean_errors(gps, gt)[0]
    assert _mean_errors(sol, gps)[0] > 0.05


@pytest.mark.parametrize("line_residual", list(LineResidual))
def test_simulated_flight_error_far_below_input(line_residual: LineResidual) -> None:
    gt = _arc_path(40)
    gps = _gps_chain(gt, np.random.default_rng(5), 0.05, 2.0)
    measures = [_exact_measure(T, jitter_px=0.3, seed=i) for i, T in enumerate(gt)]
    est = KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(PAPER_GRAPH, line_residual=line_residual))
    res = _run(est, gt, gps, measures)
    in_t, in_r = _mean_errors(gps, gt)
    out_t, out_r = _mean_errors([r.T_world_body for r in res], gt)
    assert in_t > 0.3 and in_r > 2.0  # the input really drifts
    assert out_t < in_t / 10.0 and out_r < in_r / 10.0, (in_t, out_t, in_r, out_r)
    assert sum(r.degenerate for r in res) <= len(res) // 3
    assert all(r.n_points >= 1 and r.n_lines >= 10 for r in res)
    cfg = est.config
    assert all(r.associations == 1 + cfg.local_association_iterations + cfg.reassociation_iterations for r in res)
    cov = res[-1].covariance_6x6
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0.0)


def test_turbine_out_of_view_follows_gps_chain_and_covariance_grows() -> None:
    gt = _arc_path(30)
    gps = _gps_chain(gt, np.random.default_rng(3), 0.05, 1.0)
    measures = [_exact_measure(T) if not 10 <= i < 20 else _empty_measure for i, T in enumerate(gt)]
    est = KeyframeEstimator(CAM, MOUNT.T_body_cam, P2P)
    res = _run(est, gt, gps, measures)
    for i in range(10, 20):
        r = res[i]
        assert r.degenerate and r.n_points == 0 and r.n_lines == 0
        # No image: the new keyframe is exactly the previous estimate composed with the GPS/IMU motion.
        expected = res[i - 1].T_world_body @ (gps[i - 1].inverse() @ gps[i])
        assert r.T_world_body.is_close(expected, 1e-4, 1e-5)
        assert r.T_world_body.is_close(r.T_world_body_predicted, 1e-4, 1e-5)
        assert np.trace(r.covariance_6x6[:3, :3]) > np.trace(res[i - 1].covariance_6x6[:3, :3])
        assert np.trace(r.covariance_6x6[3:, 3:]) > np.trace(res[i - 1].covariance_6x6[3:, 3:])
    # Back in view: not degenerate, the covariance collapses again, no jump beyond the accumulated drift.
    assert not res[20].degenerate
    assert np.trace(res[20].covariance_6x6[:3, :3]) < 0.5 * np.trace(res[19].covariance_6x6[:3, :3])
    assert res[20].T_world_body.distance_to(res[20].T_world_body_predicted)[0] < 1.0


def test_one_correspondence_adds_no_image_factor() -> None:
    gt = _arc_path(12)
    gps = _gps_chain(gt, np.random.default_rng(4), 0.05, 1.0)

    def one_point(T_gt: Pose):
        full = _exact_measure(T_gt)

        def measure(T: Pose) -> Correspondences:
            c = full(T)
            return replace(
                Correspondences.empty(),
                point_index=c.point_index[:1],
                point_world_ned_m=c.point_world_ned_m[:1],
                point_pred_uv_px=c.point_pred_uv_px[:1],
                point_uv_px=c.point_uv_px[:1] + 15.0,  # and a wrong one at that
                point_score=c.point_score[:1],
            )

        return measure

    measures = [_exact_measure(T) if i < 8 else one_point(T) for i, T in enumerate(gt)]
    res = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, PAPER_GRAPH), gt, gps, measures)
    for i in range(8, 12):
        assert res[i].degenerate and res[i].n_points == 0
        # Follows the chain: the prediction, up to the last Gauss-Newton steps of the keyframes before it.
        assert res[i].T_world_body.is_close(res[i].T_world_body_predicted, 1e-4, 1e-5)


def test_tower_line_only_is_degenerate_without_a_jump() -> None:
    """Only the tower line in view, measured point-to-line: it fixes 2 of 6 DoF. Degenerate; no jump."""
    gt = []
    for i in range(15):
        eye = np.array([-12.0, 0.3 * i, -30.0 - 0.5 * i])
        gt.append(look_at(eye, [0.0, 0.3 * i, -30.0 - 0.5 * i]) @ MOUNT.T_body_cam.inverse())
    gps = _gps_chain(gt, np.random.default_rng(8), 0.03, 0.5)
    dense = TURBINE.skeleton(s_tower=60)
    measures = [_exact_measure(T, jitter_px=0.2, seed=i, skeleton=dense) for i, T in enumerate(gt)]
    cfg = replace(PAPER_GRAPH, line_residual=LineResidual.POINT_TO_LINE)
    res = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg), gt, gps, measures)
    chain = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg), gt, gps, [_empty_measure] * len(gt))
    assert all(r.n_points == 0 and r.n_lines >= 5 for r in res)
    assert all(r.degenerate for r in res)
    for r in res[1:]:
        step_t, step_r = r.T_world_body.distance_to(r.T_world_body_predicted)
        assert step_t < 0.2 and step_r < np.radians(2.0)
    # Along the tower (z) and towards it (x) the covariance stays that of the GPS/IMU chain; across it (y,
    # coupled with yaw) the image helps.
    c, c0 = np.diag(res[-1].covariance_6x6), np.diag(chain[-1].covariance_6x6)
    assert c[2] > 0.7 * c0[2] and c[0] > 0.7 * c0[0]
    assert c[1] < 0.5 * c0[1] and c[5] < 0.5 * c0[5]


def test_lines_running_along_their_search_direction_are_dropped() -> None:
    gt = _arc_path(3)
    full = _exact_measure(gt[0])

    def measure(T: Pose) -> Correspondences:
        c = full(T)
        normals = c.line_normal_px.copy()
        sel = c.line_index == 0  # the tower: make its search normals point along the tower's image direction
        d = c.line_uv_px[sel][-1] - c.line_uv_px[sel][0]
        normals[sel] = d / np.linalg.norm(d)
        return replace(c, line_normal_px=normals)

    est = KeyframeEstimator(CAM, MOUNT.T_body_cam)
    r = est.add_keyframe(0, gt[0], measure)
    n_tower = int(np.count_nonzero(full(gt[0]).line_index == 0))
    assert n_tower >= 3
    assert r.n_lines == full(gt[0]).n_lines - n_tower


def test_nan_and_bad_input_are_rejected_before_the_graph() -> None:
    gt = _arc_path(4)
    est = KeyframeEstimator(CAM, MOUNT.T_body_cam)
    good = _exact_measure(gt[0])

    def nan_measure(T: Pose) -> Correspondences:
        c = good(T)
        uv = c.point_uv_px.copy()
        uv[0, 1] = np.nan
        return replace(c, point_uv_px=uv)

    def inf_measure(T: Pose) -> Correspondences:
        c = good(T)
        w = c.line_world_ned_m.copy()
        w[2, 0] = np.inf
        return replace(c, line_world_ned_m=w)

    with pytest.raises(ValidationError, match="point_uv_px"):
        est.add_keyframe(0, gt[0], nan_measure)
    with pytest.raises(ValidationError, match="line_world_ned_m"):
        est.add_keyframe(0, gt[0], inf_measure)
    assert est.n_keyframes == 0  # nothing reached the graph
    with pytest.raises(ValidationError, match="time_usec"):
        est.add_keyframe(float("nan"), gt[0], good)  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        Pose(np.eye(3), [0.0, np.nan, 0.0])
    r0 = est.add_keyframe(0, gt[0], good)
    assert r0.index == 0 and est.n_keyframes == 1
    with pytest.raises(ValidationError, match="increase"):
        est.add_keyframe(0, gt[1], _exact_measure(gt[1]))
    # A re-association that returns NaN keeps the previous (valid) image factor.
    calls = {"n": 0}

    def nan_on_second_call(T: Pose) -> Correspondences:
        calls["n"] += 1
        return _exact_measure(gt[1])(T) if calls["n"] == 1 else nan_measure(T)

    r1 = est.add_keyframe(DT_USEC, gt[1], nan_on_second_call)
    assert r1.associations == 1 and r1.n_points > 0 and np.all(np.isfinite(r1.covariance_6x6))


def test_fixed_lag_smoother_keeps_a_bounded_window_and_tracks_isam2() -> None:
    gt = _arc_path(30)
    gps = _gps_chain(gt, np.random.default_rng(9), 0.05, 1.0)
    measures = [_exact_measure(T, jitter_px=0.3, seed=i) for i, T in enumerate(gt)]
    lag = KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(PAPER_GRAPH, fixed_lag_keyframes=8))
    full = KeyframeEstimator(CAM, MOUNT.T_body_cam, PAPER_GRAPH)
    r_lag = _run(lag, gt, gps, measures)
    r_full = _run(full, gt, gps, measures)
    assert sorted(lag.estimates()) == list(range(22, 30))
    assert len(full.estimates()) == 30
    err = [a.T_world_body.distance_to(b.T_world_body)[0] for a, b in zip(r_lag, r_full, strict=True)]
    assert max(err) < 0.02
    lag_s = KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(PAPER_GRAPH, fixed_lag_s=2.0))
    _run(lag_s, gt[:12], gps[:12], measures[:12])
    assert sorted(lag_s.estimates()) == list(range(7, 12))  # 2 s at 2 Hz: 5 keyframes (t >= t_last - 2 s)


def test_px4_covariance_is_the_linearised_map_to_position_and_euler_angles() -> None:
    rng = np.random.default_rng(0)
    T = Pose(so3_exp([0.2, -0.3, 2.0]), np.array([3.0, -4.0, -50.0]))
    A = rng.normal(size=(6, 6))
    S = A @ A.T * 1e-3 + np.eye(6) * 1e-4  # a marginal in GTSAM's [omega_b, v_b] order

    def f(xi: np.ndarray) -> np.ndarray:
        Tx = T @ Pose.exp(np.concatenate([xi[:3], np.zeros(3)])) @ Pose(np.eye(3), xi[3:])
        return np.concatenate([Tx.t, euler_rpy_from_rotation(Tx.R)])

    h = 1e-6
    J = np.stack([(f(h * e) - f(-h * e)) / (2 * h) for e in np.eye(6)], axis=1)
    np.testing.assert_allclose(px4_pose_covariance(T, S), J @ S @ J.T, rtol=1e-6, atol=1e-12)
    # Level, heading east: body-forward translation variance is world-east (y) variance; body yaw = yaw.
    T_east = Pose(so3_exp([0.0, 0.0, np.pi / 2]), np.zeros(3))
    S2 = np.diag([1e-4, 2e-4, 3e-4, 1.0, 2.0, 3.0])
    C = px4_pose_covariance(T_east, S2)
    np.testing.assert_allclose(np.diag(C), [2.0, 1.0, 3.0, 1e-4, 2e-4, 3e-4], rtol=1e-9, atol=1e-12)


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="point_sigma_px"):
        GraphConfig(point_sigma_px=0.0)
    with pytest.raises(ConfigError, match="not both"):
        GraphConfig(fixed_lag_keyframes=10, fixed_lag_s=5.0)
    with pytest.raises(ConfigError, match="reassociation"):
        GraphConfig(reassociation_iterations=-1)
    with pytest.raises(ConfigError, match="odom_sigma_translation_m"):
        GraphConfig(odom_sigma_translation_m=float("nan"))


def test_wrong_association_that_would_make_the_pose_jump_is_refused() -> None:
    gt = _arc_path(20)
    gps = _gps_chain(gt, np.random.default_rng(6), 0.03, 0.5)

    def shifted(T_gt: Pose):
        good = _exact_measure(T_gt)

        def measure(T: Pose) -> Correspondences:
            c = good(T)  # every match 60 px to the right: a consistent but wrong association
            return replace(c, point_uv_px=c.point_uv_px + [60.0, 0.0], line_uv_px=c.line_uv_px + [60.0, 0.0])

        return measure

    measures = [shifted(T) if i in (10, 11) else _exact_measure(T) for i, T in enumerate(gt)]
    res = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, P2P), gt, gps, measures)
    for i in (10, 11):
        assert res[i].image_rejected and res[i].degenerate and res[i].innovation_chi2 > 50.0
        assert res[i].T_world_body.is_close(res[i].T_world_body_predicted, 1e-4, 1e-5)
        assert res[i].T_world_body.distance_to(gt[i])[0] < 0.5  # no jump: it stays near the truth
    assert not any(r.image_rejected for i, r in enumerate(res) if i not in (10, 11))
    assert res[12].T_world_body.distance_to(gt[12])[0] < 0.3
    # Without the gate the same association drags the pose away.
    ungated = KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(P2P, innovation_gate_chi2=None))
    res2 = _run(ungated, gt[:11], gps[:11], measures[:11])
    assert res2[10].T_world_body.distance_to(gt[10])[1] > np.radians(5.0)


class _BrokenImageFactor(KeyframeEstimator):
    """Fault injection: keyframe ``bad``'s image factor has a zero-information, NaN-valued linearisation."""

    bad = 6

    def _image_graph(self, key, meas):  # type: ignore[no-untyped-def]
        import gtsam

        from companion.core.graph import keyframe_index

        if keyframe_index(key) != self.bad:
            return super()._image_graph(key, meas)

        def err(this, values, H):  # type: ignore[no-untyped-def]
            if H is not None:
                H[0] = np.full((6, 6), np.nan)
            return np.full(6, np.nan)

        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(6), [key], err))
        return g


def test_solver_failure_drops_the_image_factor_and_recovers() -> None:
    gt = _arc_path(12)
    gps = _gps_chain(gt, np.random.default_rng(2), 0.03, 0.5)
    measures = [_exact_measure(T) for T in gt]
    est = _BrokenImageFactor(CAM, MOUNT.T_body_cam, P2P)
    res = _run(est, gt, gps, measures)
    bad = res[_BrokenImageFactor.bad]
    assert bad.solver_failure and bad.degenerate and bad.n_lines == 0
    assert np.all(np.isfinite(bad.covariance_6x6)) and bad.T_world_body.distance_to(gt[6])[0] < 0.5
    assert not any(r.solver_failure for i, r in enumerate(res) if i != _BrokenImageFactor.bad)
    assert res[-1].T_world_body.distance_to(gt[-1])[0] < 0.3 and len(est.estimates()) == 12


def _heading_drift_chain(gt: list[Pose], yaw_deg_per_step: float, offset_ned_m: FloatArray) -> list[Pose]:
    """An autopilot's GPS/IMU poses: tilt exact (accelerometer-levelled), heading drifting, position offset."""
    out = []
    for i, T in enumerate(gt):
        R_drift = so3_exp([0.0, 0.0, np.radians(yaw_deg_per_step) * i])
        out.append(Pose(R_drift @ T.R, T.t + offset_ned_m * (i + 1) / len(gt)))
    return out


def _altered_measure(T_gt: Pose, alter):
    """``_exact_measure(T_gt)`` with ``alter`` applied to every answer (a network that gets something wrong)."""
    full = _exact_measure(T_gt)
    return lambda T: alter(full(T))


def _tilt_deg(P: Pose, Q: Pose) -> float:
    """Angle (deg) between the two poses' body-frame gravity directions (roll/pitch difference)."""
    down = np.array([0.0, 0.0, 1.0])
    c = float(np.clip((P.R.T @ down) @ (Q.R.T @ down), -1.0, 1.0))
    return float(np.degrees(np.arccos(c)))


def test_tilt_factor_keeps_the_autopilots_roll_and_pitch_and_images_fix_heading() -> None:
    gt = _arc_path(30)
    gps = _heading_drift_chain(gt, 0.1, np.array([1.0, -0.8, 0.4]))
    measures = [_exact_measure(T, jitter_px=0.5, seed=i) for i, T in enumerate(gt)]
    # a first prior that knows the GPS/IMU offset to 1 m (the default, 3 m, lets the weakly seen depth wander)
    cfg = replace(GraphConfig(), prior_sigma_translation_m=1.0)
    res = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg), gt, gps, measures)
    in_t, in_r = _mean_errors(gps, gt)
    out_t, out_r = _mean_errors([r.T_world_body for r in res], gt)
    assert in_t > 0.4 and in_r > 1.0
    # At 45 m the skeleton fixes heading and the image-plane position well, depth only weakly (point-to-line).
    assert out_t < in_t / 2.0 and out_r < in_r / 3.0, (in_t, out_t, in_r, out_r)
    assert max(_tilt_deg(r.T_world_body, g) for r, g in zip(res, gt, strict=True)) < 0.1


def test_tilt_factor_resists_images_that_would_tilt_the_pose() -> None:
    """Every line measured 3 px off in one image direction (a biased network): with the autopilot's exact
    tilt as a factor, the pose absorbs it in position/heading and stays level; the paper's graph tilts."""
    gt = _arc_path(20)
    gps = _heading_drift_chain(gt, 0.0, np.zeros(3))

    def biased(c: Correspondences) -> Correspondences:
        return replace(c, line_uv_px=c.line_uv_px + np.array([0.0, 3.0]), point_uv_px=c.point_uv_px + [0, 3.0])

    measures = [_altered_measure(T, biased) for T in gt]
    tilted = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, PAPER_GRAPH), gt, gps, measures)
    level = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam), gt, gps, measures)
    worst_paper = max(_tilt_deg(r.T_world_body, g) for r, g in zip(tilted, gt, strict=True))
    worst = max(_tilt_deg(r.T_world_body, g) for r, g in zip(level, gt, strict=True))
    # 0.57 deg against 0.20 deg: the tilt factor (0.01 rad) against images that weigh fully (blades included).
    assert worst_paper > 0.3 and worst < worst_paper / 2.5, (worst_paper, worst)


def test_line_samples_are_weighted_as_a_few_independent_measurements() -> None:
    T = _arc_path(1)[0]
    corr = _exact_measure(T)(T)
    counts = np.bincount(corr.line_index)
    n_eff = 4.0
    est = KeyframeEstimator(CAM, MOUNT.T_body_cam, GraphConfig(line_sigma_px=1.5, line_effective_samples=n_eff))
    meas = est.measurements(corr)
    sig = meas.sigma_px[meas.n_points :]
    expected = 1.5 * np.sqrt(np.maximum(1.0, counts[corr.line_index] / n_eff))
    np.testing.assert_allclose(sig, expected)
    # The total information of each line is that of n_eff samples at line_sigma_px (or all, when fewer).
    for li, n in enumerate(counts):
        if n:
            info = np.sum(1.0 / sig[corr.line_index == li] ** 2)
            assert info == pytest.approx(min(n, n_eff) / 1.5**2)
    paper = KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(PAPER_GRAPH, line_sigma_px=1.5)).measurements(corr)
    np.testing.assert_allclose(paper.sigma_px[paper.n_points :], 1.5)


def test_image_factor_callbacks_get_the_live_linearisation_point_not_a_copy(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """GTSAM hands each image-factor linearisation its whole linearisation point; pybind11 would copy it
    (every keyframe: O(flight length) per call) unless the backend holds a Python reference to it. Also across
    a rebuild after a solver failure, and the frozen (outside the relinearisation window) keys are counted."""
    import gtsam

    import companion.core.graph.estimator as graph_mod
    from companion.core.factors import ImageKernel

    seen: list[bool] = []
    holder: dict[str, KeyframeEstimator] = {}

    def recording_image_factor(key, meas, loss, k):  # type: ignore[no-untyped-def]
        kern = ImageKernel(meas, loss, k)

        def err(this, values, H):  # type: ignore[no-untyped-def]
            seen.append(values is holder["est"]._backend._theta)
            P = values.atPose3(this.keys()[0])
            r, J = kern.residual(P.rotation().matrix(), P.translation(), jacobian=H is not None)
            if H is not None:
                H[0] = J
            return r

        return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(kern.dim), [key], err)

    monkeypatch.setattr(graph_mod, "image_factor", recording_image_factor)
    gt = _arc_path(12)
    gps = _gps_chain(gt, np.random.default_rng(2), 0.03, 0.5)
    measures = [_exact_measure(T) for T in gt]
    est = _BrokenImageFactor(CAM, MOUNT.T_body_cam, replace(P2P, relinearize_window_keyframes=4))
    holder["est"] = est
    res = _run(est, gt, gps, measures)
    est.refine(max_iterations=3)
    assert res[_BrokenImageFactor.bad].solver_failure  # the rebuild path ran
    assert len(seen) >= 11 and all(seen)
    backend = est._backend
    assert backend._theta.size() == 12  # the live point, not a snapshot
    assert backend._n_frozen == backend._uparams.noRelinKeys.size() == 12 - 4


def test_body_off_axis_sigma_scales_with_the_turbine_and_shrinks_with_depth() -> None:
    T = _arc_path(1)[0]
    corr = _exact_measure(T)(T)
    cfg = replace(GraphConfig(line_effective_samples=None), point_sigma_px=1.0, line_sigma_px=1.0)
    small = KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg, BodyWidths(3.4, 3.6, 3.2, 3.2))
    big = KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg, BodyWidths(6.8, 7.2, 6.4, 6.4))
    ms, mb = small.measurements(corr, T), big.measurements(corr, T)
    z = (T @ MOUNT.T_body_cam).inverse().apply(ms.world_ned_m)[:, 2]
    f = 0.5 * (CAM.fx_px + CAM.fy_px)
    blade = np.concatenate([np.zeros(ms.n_points, bool), corr.line_index >= 2])
    expected = np.sqrt(1.0 + (f * cfg.blade_axis_sigma_chords * 3.2 / z[blade]) ** 2)
    np.testing.assert_allclose(ms.sigma_px[blade], expected)
    assert np.all(mb.sigma_px > ms.sigma_px)  # twice the bodies: every sigma grows
    # Without the association pose (no depth) or with the paper's ideal skeleton: the pixel sigmas alone.
    np.testing.assert_allclose(small.measurements(corr).sigma_px, 1.0)
    paper = KeyframeEstimator(CAM, MOUNT.T_body_cam, PAPER_GRAPH).measurements(corr, T)
    np.testing.assert_allclose(paper.sigma_px, 1.0)


def test_nacelle_yaw_uncertainty_weighs_the_rotor_by_its_distance_from_the_tower() -> None:
    """Without the nacelle yaw state, a nacelle yaw known to 3 deg: a rotor sample r metres from the tower's axis
    gains f * r * sigma / z pixels of sigma; the tower's own samples (on the axis) none. (With the state, the
    default, that error is the state's, not each sample's: tests/core/test_graph_nacelle.py.)"""
    T = _arc_path(1)[0]
    corr = _exact_measure(T)(T)
    cfg = replace(GraphConfig(line_effective_samples=None, nacelle_yaw_state=False), point_sigma_px=1.0,
                  line_sigma_px=1.0)
    plain = BodyWidths(3.4, 3.6, 3.2, 3.2)
    axis = (TURBINE.base_ned_m[0], TURBINE.base_ned_m[1])
    ms = KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg, plain).measurements(corr, T)
    mn = KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg, replace(plain, tower_axis_ne_m=axis)).measurements(corr, T)
    assert cfg.nacelle_yaw_sigma_deg == 3.0
    z = (T @ MOUNT.T_body_cam).inverse().apply(ms.world_ned_m)[:, 2]
    r = np.hypot(ms.world_ned_m[:, 0] - axis[0], ms.world_ned_m[:, 1] - axis[1])
    f = 0.5 * (CAM.fx_px + CAM.fy_px)
    tower = np.concatenate([np.zeros(ms.n_points, bool), corr.line_index == 0])
    np.testing.assert_allclose(mn.sigma_px[tower], ms.sigma_px[tower], rtol=1e-6)
    blade = np.concatenate([np.zeros(ms.n_points, bool), corr.line_index >= 2])
    body = cfg.blade_axis_sigma_chords * 3.2
    expected = np.sqrt(1.0 + (f * np.hypot(body, r[blade] * np.radians(3.0)) / z[blade]) ** 2)
    np.testing.assert_allclose(mn.sigma_px[blade], expected)
    assert np.max(mn.sigma_px[blade] / ms.sigma_px[blade]) > 3.0  # the far blade samples weigh far less


def test_keyframe_whose_image_no_pose_explains_loses_its_image_factor() -> None:
    """Half the lines 12 px one way, half the other (a network seeing something else): after the update the
    fit stays far above max_fit_rms_px, so the image factor is removed and the keyframe follows the chain."""
    gt = _arc_path(12)
    gps = _heading_drift_chain(gt, 0.0, np.zeros(3))

    def scrambled(c: Correspondences) -> Correspondences:
        sign = np.where(np.arange(c.n_lines) % 2 == 0, 1.0, -1.0)[:, None]
        return replace(c, line_uv_px=c.line_uv_px + 12.0 * sign * c.line_normal_px)

    measures = [_exact_measure(T) if i < 8 else _altered_measure(T, scrambled) for i, T in enumerate(gt)]
    res = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam), gt, gps, measures)
    assert all(r.n_lines > 0 and not r.image_rejected for r in res[:8])
    for r in res[8:]:
        assert r.image_rejected and r.n_lines == 0 and r.n_points == 0 and r.degenerate
        assert r.T_world_body.distance_to(r.T_world_body_predicted)[0] < 0.05
    # The same inputs with the check off: the scrambled lines stay in the graph.
    off = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, GraphConfig(max_fit_rms_px=None)), gt, gps, measures)
    assert all(r.n_lines > 0 for r in off[8:])


def test_first_association_sigma_floor_applies_to_measurements_made_at_the_prediction() -> None:
    T = _arc_path(1)[0]
    corr = _exact_measure(T)(T)
    cfg = replace(PAPER_GRAPH, point_sigma_px=0.05, line_sigma_px=0.05, prediction_sigma_px=1.0)
    est = KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg)
    np.testing.assert_allclose(est.measurements(corr).sigma_px, 0.05)
    np.testing.assert_allclose(est.measurements(corr, sigma_floor_px=cfg.prediction_sigma_px).sigma_px, 1.0)
    with pytest.raises(ConfigError, match="prediction_sigma_px"):
        GraphConfig(prediction_sigma_px=0.0)


def test_rebuild_falls_back_to_qr_when_cholesky_refuses_a_nearly_indeterminate_graph() -> None:
    import gtsam

    from companion.core.graph import _Isam2Backend, _SolverFailureError, keyframe_key

    # A tight prior, then a chain whose rotations are fixed only through millimetre translations over metre
    # lever arms: information spread over ~1e12, which GTSAM's Cholesky reports as indeterminate.
    n = 50
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(keyframe_key(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
    step = gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0] * 3 + [1e-3] * 3))
    for i in range(1, n):
        graph.add(
            gtsam.BetweenFactorPose3(keyframe_key(i - 1), keyframe_key(i), gtsam.Pose3(gtsam.Rot3(), [1, 0, 0]), step)
        )
    for i in range(n):
        values.insert(keyframe_key(i), gtsam.Pose3(gtsam.Rot3.Rx(0.3 * i), [1.1 * i, 0.2, 0.0]))
    backend = _Isam2Backend(GraphConfig(relinearize_window_keyframes=None))
    with pytest.raises(_SolverFailureError):
        backend.update(graph, values, [], None)
    backend.rebuild(values, [])  # must not raise
    for _ in range(5):
        backend.iterate()
    est = backend.estimates()
    assert len(est) == n
    last = est[keyframe_key(n - 1)]
    np.testing.assert_allclose(last.translation(), [n - 1.0, 0.0, 0.0], atol=0.05)


def test_single_instance_subset_keeps_the_landmarks_a_turbine_has_one_of() -> None:
    from companion.core.graph import single_instance_subset

    T = _arc_path(1)[0]
    corr = _exact_measure(T)(T)
    assert set(corr.point_index) & {1, 2} and set(corr.point_index) - {0, 1, 2} and set(corr.line_index) > {0, 1}
    sub = single_instance_subset(corr)
    assert set(sub.point_index) <= {0, 1, 2} and set(sub.line_index) <= {0, 1}
    keep = np.isin(corr.line_index, [0, 1])
    np.testing.assert_array_equal(sub.line_uv_px, corr.line_uv_px[keep])
    np.testing.assert_array_equal(sub.line_world_ned_m, corr.line_world_ned_m[keep])
    np.testing.assert_array_equal(sub.point_uv_px, corr.point_uv_px[np.isin(corr.point_index, [0, 1, 2])])


def test_telemetry_prior_bounds_what_a_biased_network_does_to_a_weakly_fixed_pose() -> None:
    """Only the tower in view, and the network's tower line slightly sheared (a consistent 2-4 px error
    along its length). With roll held by the tilt factor, only a large sideways move and turn explain it:
    the images fix that direction weakly. On a loose chain a weak prior from every keyframe's (here exact)
    GPS/IMU pose holds it, the first keyframe's prior alone does not; the default chain holds it itself."""
    gt = []
    for i in range(30):
        eye = np.array([-12.0, 0.3 * i, -30.0 - 0.5 * i])
        gt.append(look_at(eye, [0.0, 0.3 * i, -30.0 - 0.5 * i]) @ MOUNT.T_body_cam.inverse())
    dense = TURBINE.skeleton(s_tower=60)

    def sheared(T: Pose) -> Callable[[Pose], Correspondences]:
        full = _exact_measure(T, skeleton=dense)

        def measure(q: Pose) -> Correspondences:
            c = full(q)
            du = 0.03 * (c.line_uv_px[:, 1] - CAM.cy_px)
            return replace(c, line_uv_px=c.line_uv_px + np.stack([du, np.zeros_like(du)], axis=1))

        return measure

    def worst_error_m(cfg: GraphConfig) -> float:
        res = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg), gt, gt, [sheared(T) for T in gt])
        return max(r.T_world_body.distance_to(g)[0] for r, g in zip(res, gt, strict=True))

    # A loose chain (0.1 m per step): over a long enough stretch, any chain lets a consistent bias through.
    # The prior taken as white (telemetry_correlation_s None): the GPS/IMU poses here are exact. The first
    # keyframe's prior is 1 m in both (else it follows the receiver's 3 m: this test is about the others).
    loose = GraphConfig(odom_sigma_translation_m=0.1, telemetry_correlation_s=None, prior_sigma_translation_m=1.0)
    free = worst_error_m(loose)
    held = worst_error_m(replace(loose, telemetry_sigma_translation_m=3.0, telemetry_sigma_rotation_rad=0.05))
    assert free > 0.4 and held < 0.5 * free, (free, held)
    # The default chain (0.03 m per step, the GPS/IMU displacement's real precision) resists it by itself.
    assert worst_error_m(GraphConfig()) < 0.5 * free
    with pytest.raises(ConfigError, match="telemetry_sigma_rotation_rad"):
        GraphConfig(telemetry_sigma_rotation_rad=-1.0)


def test_seeded_graph_starts_from_the_carried_correction_and_isam2_equals_batch() -> None:
    """A graph restarted after a tracking loss begins at the carried correction applied to the GPS/IMU pose,
    not at the bare GPS/IMU pose."""
    gt = _arc_path(12)
    gps = _gps_chain(gt, np.random.default_rng(21), 0.05, 1.0)
    correction = correction_from_poses(gt[0], gps[0])  # what the previous graph had learnt of the GPS/IMU error
    seed = GraphSeed(correction, 0.2, np.radians(0.3))
    # out of view: the seeded graph carries the correction along the GPS/IMU chain
    world = replace(P2P, relative_motion_frame=RelativeMotionFrame.WORLD)
    est = KeyframeEstimator(CAM, MOUNT.T_body_cam, world, seed=seed)
    res = _run(est, gt[:3], gps[:3], [_empty_measure] * 3)
    for r, g in zip(res, gps, strict=False):
        assert r.T_world_body.is_close(apply_correction(correction, g), 1e-6, 1e-7)
    bare = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, P2P), gt[:3], gps[:3], [_empty_measure] * 3)
    assert bare[0].T_world_body.is_close(gps[0], 1e-6, 1e-7)
    # the seed's sigmas are the first keyframe's prior: that is its covariance when nothing else is known
    P0 = est.covariance(0)
    np.testing.assert_allclose(np.sqrt(np.diag(P0)), [0.2] * 3 + [np.radians(0.3)] * 3, rtol=0.05)  # (t, r) order
    # with images, iSAM2 and batch Gauss-Newton agree on the seeded graph
    cfg = replace(P2P, relinearize_threshold_rad=1e-9, relinearize_threshold_m=1e-9, relinearize_window_keyframes=None)
    measures = [_exact_measure(T, jitter_px=0.5, seed=i) for i, T in enumerate(gt)]
    isam = KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg, seed=seed)
    batch = BatchGaussNewton(CAM, MOUNT.T_body_cam, replace(cfg, batch_relative_error_tol=1e-14), seed=seed)
    _run(isam, gt, gps, measures)
    _run(batch, gt, gps, measures)
    isam.refine(max_iterations=30, tol=1e-12)
    batch.refine(max_iterations=5, tol=1e-12)
    for k, T in isam.estimates().items():
        dt, dr = T.distance_to(batch.estimates()[k])
        assert dt < 1e-6 and dr < 1e-6, (k, dt, dr)
    with pytest.raises(ValidationError, match="seed sigmas"):
        GraphSeed(correction, 0.0, 0.01)
    with pytest.raises(ValidationError, match="seed sigmas"):
        GraphSeed(correction, float("nan"), 0.01)


def test_relative_motion_moves_by_the_gps_displacement_in_world_frame() -> None:
    g0 = Pose(so3_exp([0.01, -0.02, 0.4]), [10.0, -4.0, -30.0])
    g1 = Pose(so3_exp([0.02, -0.01, 0.5]), [11.0, -3.2, -30.4])
    est0 = Pose(so3_exp([0.01, -0.02, 0.45]), [10.6, -4.5, -30.2])  # the graph has corrected heading and position
    rel = relative_motion(g0, g1, est0, RelativeMotionFrame.WORLD)
    moved = est0 @ rel
    np.testing.assert_allclose(moved.t - est0.t, g1.t - g0.t, atol=1e-12)
    np.testing.assert_allclose(moved.R, est0.R @ g0.R.T @ g1.R, atol=1e-12)
    assert relative_motion(g0, g1, est0, RelativeMotionFrame.BODY).is_close(g0.inverse() @ g1, 1e-12, 1e-12)
    assert PAPER_GRAPH.relative_motion_frame is RelativeMotionFrame.BODY
    assert GraphConfig().relative_motion_frame is RelativeMotionFrame.WORLD


def test_heading_error_of_the_gps_imu_does_not_bend_the_chain() -> None:
    """GNSS position and compass heading err independently (3 deg, 1.2 m here). A graph that knows both
    corrections carries them exactly along 30 keyframes without images with world-frame relative motion;
    the body-frame (dead-reckoning) factor turns every step by the heading error and drifts off."""
    gt = _arc_path(30)
    heading = so3_exp([0.0, 0.0, np.radians(3.0)])
    offset = np.array([1.0, -0.6, 0.3])
    gps = [Pose(heading @ T.R, T.t + offset) for T in gt]
    seed = GraphSeed(correction_from_poses(gt[0], gps[0]), 0.05, np.radians(0.1))

    def worst_m(frame: RelativeMotionFrame) -> float:
        est = KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(GraphConfig(), relative_motion_frame=frame), seed=seed)
        res = _run(est, gt, gps, [_empty_measure] * len(gt))
        return max(r.T_world_body.distance_to(g)[0] for r, g in zip(res, gt, strict=True))

    world, body = worst_m(RelativeMotionFrame.WORLD), worst_m(RelativeMotionFrame.BODY)
    assert world < 1e-6 and body > 0.5, (world, body)


def test_predict_is_where_the_next_keyframe_is_associated_first() -> None:
    """``predict`` (the pipeline's prior heatmaps come from it) is the prediction ``add_keyframe`` then uses."""
    gt = _arc_path(5)
    gps = _heading_drift_chain(gt, 0.2, np.array([0.8, -0.5, 0.2]))
    seed = GraphSeed(correction_from_poses(gt[0], gps[0]), 0.1, np.radians(0.2))
    est = KeyframeEstimator(CAM, MOUNT.T_body_cam, seed=seed)
    assert est.predict(gps[0]).is_close(gt[0], 1e-9, 1e-9)
    for i, (T, g) in enumerate(zip(gt, gps, strict=True)):
        predicted = est.predict(g)
        r = est.add_keyframe(i * DT_USEC, g, _exact_measure(T, jitter_px=0.3, seed=i))
        assert r.T_world_body_predicted.is_close(predicted, 1e-12, 1e-12)
        if i:
            assert not predicted.is_close(g, 1e-3, 1e-3)  # the last estimate moved, not the bare GPS/IMU pose


def test_ambiguous_line_samples_weigh_as_their_own_sigma() -> None:
    """A sample flagged ambiguous (another body's projection passes near) gets ``ambiguous_line_sigma_px``;
    the others keep ``line_sigma_px``; unflagged correspondences and the paper graph weigh every sample alike."""
    T = _arc_path(1)[0]
    corr = _exact_measure(T)(T)
    flags = np.zeros(corr.n_lines, dtype=bool)
    flags[::3] = True
    flagged = replace(corr, line_ambiguous=flags)
    cfg = GraphConfig(line_sigma_px=1.5, ambiguous_line_sigma_px=3.0, line_effective_samples=None)
    est = KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg)
    sig = est.measurements(flagged).sigma_px[corr.n_points :]
    np.testing.assert_allclose(sig[flags], 3.0)
    np.testing.assert_allclose(sig[~flags], 1.5)
    np.testing.assert_allclose(est.measurements(corr).sigma_px[corr.n_points :], 1.5)
    # Subsets carry the flags with their samples.
    keep = np.arange(corr.n_lines) % 2 == 0
    sub = flagged.subset(np.ones(corr.n_points, dtype=bool), keep)
    np.testing.assert_array_equal(sub.line_ambiguous, flags[keep])
    off = KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(cfg, ambiguous_line_sigma_px=None))
    np.testing.assert_allclose(off.measurements(flagged).sigma_px[corr.n_points :], 1.5)
    assert PAPER_GRAPH.ambiguous_line_sigma_px is None
    with pytest.raises(ValidationError, match="ambiguity flags"):
        est.measurements(replace(corr, line_ambiguous=flags[:-1]))
    with pytest.raises(ConfigError, match="ambiguous_line_sigma_px"):
        GraphConfig(ambiguous_line_sigma_px=0.0)


def test_drift_rate_factor_carries_the_gps_drift_trend_where_the_images_stop() -> None:
    """A steady GPS/IMU position drift (0.06 m/s): while the images fix the pose the graph learns the correction
    and its rate; for the 7.5 s without images the drift-rate factor carries the trend on, while the chain
    alone holds the last correction (and falls behind the drift by its rate times the time since)."""
    gt = _arc_path(40)
    rate = np.array([0.05, -0.03, 0.0])  # m/s, world NED
    gps = [Pose(g.R, g.t + np.array([0.3, 0.2, 0.0]) + rate * i * DT_USEC * 1e-6) for i, g in enumerate(gt)]
    measures = [_exact_measure(T, jitter_px=0.3, seed=i) if i < 25 else _empty_measure for i, T in enumerate(gt)]
    # the default chain and tilt prior, with images weighted as exact (1 px) so that they fix the pose
    defaults = GraphConfig()
    cfg = replace(
        P2P,
        relative_motion_frame=defaults.relative_motion_frame,
        odom_sigma_translation_m=defaults.odom_sigma_translation_m,
        odom_sigma_rotation_rad=defaults.odom_sigma_rotation_rad,
        tilt_sigma_rad=defaults.tilt_sigma_rad,
    )
    assert defaults.drift_rate_sigma_m_per_s_sqrt_s is None and cfg.drift_rate_sigma_m_per_s_sqrt_s is None
    with_rate = _run(
        KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(cfg, drift_rate_sigma_m_per_s_sqrt_s=0.003)), gt, gps, measures
    )
    without = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg), gt, gps, measures)
    for r in (with_rate, without):  # the images held both to a few centimetres
        assert np.linalg.norm(r[24].T_world_body.t - gt[24].t) < 0.1
    err_with = np.linalg.norm(with_rate[-1].T_world_body.t - gt[-1].t)
    err_without = np.linalg.norm(without[-1].T_world_body.t - gt[-1].t)
    assert err_without > 0.4  # 0.5 m measured: 0.058 m/s x 7.5 s behind the drift
    assert err_with < 0.5 * err_without, (err_with, err_without)  # 0.2 m measured


def test_isam2_agrees_with_batch_with_the_drift_rate_factor() -> None:
    gt = _arc_path(20)
    chain = _gps_chain(gt, np.random.default_rng(5), 0.03, 0.3)
    gps = [Pose(g.R, g.t + np.array([0.02, -0.01, 0.0]) * i) for i, g in enumerate(chain)]
    measures = [_exact_measure(T, jitter_px=0.7, seed=i) if i % 4 else _empty_measure for i, T in enumerate(gt)]
    cfg = replace(
        P2P,
        drift_rate_sigma_m_per_s_sqrt_s=0.003,
        relinearize_threshold_rad=1e-9,
        relinearize_threshold_m=1e-9,
        relinearize_window_keyframes=None,
    )
    isam = KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg)
    batch = BatchGaussNewton(CAM, MOUNT.T_body_cam, replace(cfg, batch_relative_error_tol=1e-14))
    r_isam, r_batch = _run(isam, gt, gps, measures), _run(batch, gt, gps, measures)
    isam.refine()
    E_isam, E_batch = isam.estimates(), batch.estimates()
    for i in E_batch:
        dt, dr = E_isam[i].distance_to(E_batch[i])
        assert dt < 1e-5 and dr < 1e-7, (i, dt, dr)
    assert len(r_isam) == len(r_batch)
    # ... and the factor is in both: without it the same flight ends elsewhere.
    plain = KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(cfg, drift_rate_sigma_m_per_s_sqrt_s=None))
    _run(plain, gt, gps, measures)
    plain.refine()
    E_plain = plain.estimates()
    assert max(E_plain[i].distance_to(E_batch[i])[0] for i in E_batch) > 1e-3


def test_drift_rate_factor_is_left_out_where_a_short_fixed_lag_has_marginalised_its_first_keyframe() -> None:
    """A fixed lag shorter than two keyframe steps (0.3 s against 0.5 s) has dropped keyframe k-2 by the time k
    arrives: no factor may name it (GTSAM would fail the solve, which a fixed-lag smoother cannot recover from)."""
    gt = _arc_path(8)
    gps = _gps_chain(gt, np.random.default_rng(5), 0.03, 0.3)
    measures = [_exact_measure(T, jitter_px=0.7, seed=i) for i, T in enumerate(gt)]
    short = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, GraphConfig(fixed_lag_s=0.3)), gt, gps, measures)
    assert not any(r.solver_failure for r in short)
    full = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, GraphConfig(fixed_lag_s=1.2)), gt, gps, measures)
    assert not any(r.solver_failure for r in full)
