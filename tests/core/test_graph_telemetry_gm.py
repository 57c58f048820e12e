"""The GPS/IMU position error as a Gauss-Markov process in the pose graph (``GraphConfig.telemetry_gauss_markov``):
the factor's residual and Jacobians, an RTK chain held to the telemetry against a network whose error wanders,
and a telemetry error that is not a Gauss-Markov process (a step, then an integrated random walk)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.core.correction_filter import (
    CorrectionFilter,
    CorrectionFilterConfig,
    correction_from_poses,
    xi_from_pose,
)
from companion.core.factors import telemetry_gauss_markov_factor, to_gtsam_pose
from companion.core.frames import Pose, so3_exp
from companion.core.graph import GraphConfig, KeyframeEstimator
from companion.core.graph.estimator import GPS_FIX_TYPE_RTK_FIXED
from companion.errors import ValidationError
from tests.core.test_graph import CAM, DT_USEC, MOUNT, _arc_path, _exact_measure, _run


def test_factor_residual_is_the_error_transition_and_its_jacobians_match_numerical_ones() -> None:
    import gtsam

    rng = np.random.default_rng(3)
    A = Pose(so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 5, 3))
    B = Pose(so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 5, 3))
    g_a, g_b = A.t + [0.3, -0.2, 0.1], B.t + [0.25, -0.1, 0.3]
    dt, tau, sigma, jitter = 0.5, 60.0, 2.5, 0.01
    f = telemetry_gauss_markov_factor((1, 2), g_a, g_b, dt, sigma, tau, jitter)
    v = gtsam.Values()
    v.insert(1, to_gtsam_pose(A))
    v.insert(2, to_gtsam_pose(B))
    phi = np.exp(-dt / tau)
    e_expect = (g_b - B.t) - phi * (g_a - A.t)
    s = np.sqrt(sigma**2 * (1 - phi**2) + (1 + phi**2) * jitter**2)
    assert f.error(v) == pytest.approx(0.5 * float(e_expect @ e_expect) / s**2, rel=1e-9)
    lin = f.linearize(v)
    Hs, b = lin.jacobian()
    # numerical Jacobians of the whitened residual with respect to each pose's tangent
    for col, (key, P) in enumerate(((1, A), (2, B))):
        for j in range(6):
            d = np.zeros(6)
            d[j] = 1e-6
            vp = gtsam.Values(v)
            vp.update(key, to_gtsam_pose(P).retract(d))
            Pa, Pb = (vp.atPose3(1), vp.atPose3(2))
            e_p = (g_b - Pb.translation()) - phi * (g_a - Pa.translation())
            num = (e_p - e_expect) / 1e-6 / s
            np.testing.assert_allclose(Hs[:, 6 * col + j], num, atol=1e-5)
    np.testing.assert_allclose(-b, e_expect / s, atol=1e-9)
    with pytest.raises(ValidationError, match="Gauss-Markov"):
        telemetry_gauss_markov_factor((1, 2), g_a, g_b, 0.0, sigma, tau, jitter)


def _wandering_network(T_gt: Pose, bias_ned_m: np.ndarray):
    """Exact correspondences of the pose ``bias_ned_m`` away from the truth: a network whose position error
    changes with the view (here slowly, keyframe by keyframe), as the shipped CNN's does."""
    return _exact_measure(Pose(T_gt.R, T_gt.t + bias_ned_m))


def _rms_m(res, truth) -> float:  # type: ignore[no-untyped-def]
    return float(np.sqrt(np.mean([r.T_world_body.distance_to(g)[0] ** 2 for r, g in zip(res, truth, strict=True)])))


RTK = GraphConfig(
    telemetry_sigma_translation_m=0.05,
    telemetry_sigma_rotation_rad=np.radians(3.0),
    nacelle_yaw_sigma_deg=None,
    prior_sigma_translation_m=1.0,
    telemetry_gauss_markov=True,
    image_position_floor_m=None,  # the chain itself; the pass-through has its own test
)


def test_rtk_chain_stays_with_the_telemetry_where_the_network_wanders() -> None:
    """RTK telemetry (2 cm here) and a network whose position error wanders by +-0.6 m:
    as a Gauss-Markov process the chain keeps to the telemetry; with the inflated priors it wandered with the
    network (``rtk`` flights: 0.09-0.35 m against the telemetry's 0.02-0.13 m)."""
    n = 40
    gt = _arc_path(n, radius_m=20.0)
    rng = np.random.default_rng(5)
    gps = [Pose(T.R, T.t + rng.normal(0.0, 0.02, 3)) for T in gt]
    bias = 0.6 * np.sin(np.arange(n) / 4.0)[:, None] * [0.6, 0.8, 0.0]
    measures = [_wandering_network(T, b) for T, b in zip(gt, bias, strict=True)]
    gm = _rms_m(_run(KeyframeEstimator(CAM, MOUNT.T_body_cam, RTK), gt, gps, measures), gt)
    inflated = _run(
        KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(RTK, telemetry_gauss_markov=False)), gt, gps, measures
    )
    telemetry = float(np.sqrt(np.mean([(g.t - T.t) @ (g.t - T.t) for g, T in zip(gps, gt, strict=True)])))
    assert gm < 2.0 * telemetry + 0.02, (gm, telemetry)
    assert gm < 0.5 * _rms_m(inflated, gt), (gm, _rms_m(inflated, gt))


def test_a_telemetry_error_that_is_no_gauss_markov_process_is_still_corrected_by_the_images() -> None:
    """A standard receiver (2.5 m) whose error is not the process the factor assumes: a constant 2.3 m offset
    and an integrated random walk on it (the ``benign`` model's shape). The images pull the chain to the truth
    as they did with the inflated priors (the process is a weak prior there, not a model the images must fit)."""
    n = 40
    gt = _arc_path(n)
    rng = np.random.default_rng(9)
    walk = np.cumsum(np.cumsum(rng.normal(0.0, 0.01, (n, 3)), axis=0), axis=0)
    gps = [Pose(T.R, T.t + [2.0, -1.0, 0.5] + w) for T, w in zip(gt, walk, strict=True)]
    measures = [_exact_measure(T, jitter_px=0.5, seed=i) for i, T in enumerate(gt)]
    std = replace(RTK, telemetry_sigma_translation_m=2.5)
    gm = _run(KeyframeEstimator(CAM, MOUNT.T_body_cam, std), gt, gps, measures)
    inflated = _run(
        KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(std, telemetry_gauss_markov=False)), gt, gps, measures
    )
    late = float(np.mean([r.T_world_body.distance_to(g)[0] for r, g in zip(gm[-8:], gt[-8:], strict=True)]))
    first = gps[0].distance_to(gt[0])[0]
    assert late < 0.15 * first, (late, first)
    assert _rms_m(gm, gt) < 1.1 * _rms_m(inflated, gt) + 0.02, (_rms_m(gm, gt), _rms_m(inflated, gt))


def test_cauchy_relative_motion_gives_way_to_a_step_and_is_validated() -> None:
    """``odom_cauchy_k``: within a few sigmas the relative motion is the Gaussian factor, a step of tens of
    sigmas weighs almost nothing (an EKF reset the images contradict breaks the chain there)."""
    import gtsam

    from companion.core.factors import relative_motion_factor
    from companion.errors import ConfigError

    rel = Pose(np.eye(3), np.array([1.0, 0.0, 0.0]))
    v = gtsam.Values()
    v.insert(1, to_gtsam_pose(Pose(np.eye(3), np.zeros(3))))
    for dx, ratio_lo, ratio_hi in ((0.03, 0.7, 1.0), (2.0, 0.0, 0.02)):  # 1 sigma; a 2 m step (67 sigma)
        v2 = gtsam.Values(v)
        v2.insert(2, to_gtsam_pose(Pose(np.eye(3), np.array([1.0 + dx, 0.0, 0.0]))))
        gauss = relative_motion_factor(1, 2, rel, 0.03, 0.002).error(v2)
        cauchy = relative_motion_factor(1, 2, rel, 0.03, 0.002, cauchy_k=2.0).error(v2)
        assert ratio_lo <= cauchy / gauss <= ratio_hi, (dx, cauchy, gauss)
    with pytest.raises(ConfigError, match="odom_cauchy_k"):
        GraphConfig(odom_cauchy_k=0.0)


def test_rtk_telemetry_position_is_passed_through_with_the_graphs_attitude_and_checked() -> None:
    """A receiver better than the images (``image_position_floor_m``): the keyframe's position is the
    telemetry's with its sigma, the attitude the graph's (the images', not the compass's 1 deg off). A graph
    position the telemetry's disagrees with (an RTK solution dropped to float: 0.8 m) is sent instead, the
    disagreement added to its covariance."""
    n = 12
    gt = _arc_path(n, radius_m=20.0)
    rng = np.random.default_rng(2)
    yaw_off = so3_exp([0.0, 0.0, np.radians(1.0)])
    gps = [Pose(yaw_off @ T.R, T.t + rng.normal(0.0, 0.02, 3)) for T in gt]
    measures = [_exact_measure(T, jitter_px=0.3, seed=i) for i, T in enumerate(gt)]
    est = KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(RTK, image_position_floor_m=0.15))
    fixed = GPS_FIX_TYPE_RTK_FIXED
    res = [est.add_keyframe(i * DT_USEC, g, m, fixed) for i, (g, m) in enumerate(zip(gps, measures, strict=True))]
    for r, g, T in zip(res, gps, gt, strict=True):
        np.testing.assert_allclose(r.T_world_body.t, g.t)
        np.testing.assert_allclose(np.diag(r.covariance_6x6)[:3], 0.05**2)
        assert np.degrees(r.T_world_body.distance_to(T)[1]) < 0.5
    graph = Pose(gt[-1].R, gt[-1].t)
    floated = Pose(gps[-1].R, gt[-1].t + [0.8, 0.0, 0.0])
    cov = np.diag([0.05**2] * 3 + [1e-4] * 3)
    sent, sent_cov = est._pass_through(graph, cov, floated, GPS_FIX_TYPE_RTK_FIXED)
    assert sent is graph and sent_cov[0, 0] > 0.8**2


@pytest.mark.parametrize("fix_type", [None, 3, 4, 5])
def test_rtk_pass_through_needs_an_rtk_fixed_solution(fix_type: int | None) -> None:
    """GPS_RAW_INT ``fix_type`` below RTK fixed (5 float, 4 DGPS, 3 3D fix) or none known: the receiver's position
    is 0.2-3 m off, not the class's sigma, so the keyframe reports the graph's estimate (as for a standard receiver)
    and the correction filter carries its image floor (>= 0.6 m), not the receiver's 0.058 m. With 6: pass-through.
    The telemetry 0.8 m off from the last keyframe on (an RTK solution dropped to float)."""
    n = 12
    gt = _arc_path(n, radius_m=20.0)
    rng = np.random.default_rng(2)
    gps = [Pose(T.R, T.t + rng.normal(0.0, 0.02, 3)) for T in gt]
    gps[-1] = Pose(gps[-1].R, gps[-1].t + np.array([0.8, 0.0, 0.0]))
    measures = [_exact_measure(T, jitter_px=0.3, seed=i) for i, T in enumerate(gt)]
    cfg = replace(RTK, image_position_floor_m=0.15)
    carried = {}
    for fix in (fix_type, GPS_FIX_TYPE_RTK_FIXED):
        est = KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg)
        filt = CorrectionFilter(CorrectionFilterConfig(persistent_model="adaptive"))
        for i, (g, m) in enumerate(zip(gps, measures, strict=True)):
            r = est.add_keyframe(i * DT_USEC, g, m, fix if i == n - 1 else GPS_FIX_TYPE_RTK_FIXED)
            xi = xi_from_pose(correction_from_poses(r.T_world_body, g))
            filt.predict(DT_USEC * 1e-6)
            filt.update(xi, r.covariance_6x6)
        graph = est.estimates()[n - 1]
        if fix == GPS_FIX_TYPE_RTK_FIXED:
            np.testing.assert_allclose(r.T_world_body.t, gps[-1].t)  # as before: the telemetry's position
        else:
            np.testing.assert_allclose(r.T_world_body.t, graph.t)  # the graph's own estimate
            # not the telemetry's (the graph's own chain holds the RTK class's sigma too, so it stays near it)
            assert np.linalg.norm(r.T_world_body.t - gps[-1].t) > 1e-6
        carried[fix] = filt.carried_sigmas()[0]
    assert carried[fix_type] >= CorrectionFilterConfig().persistent_floor_position_m
    assert carried[GPS_FIX_TYPE_RTK_FIXED] < 0.15


def test_cauchy_gauss_markov_factor_gives_way_to_a_step_and_is_validated() -> None:
    """``odom_cauchy_k`` on the Gauss-Markov factor too: within a sigma it is the Gaussian factor, a 2 m step
    (an EKF position reset: ~9 sigmas of a standard receiver's transition 0.25 s apart) costs a sixth of the
    Gaussian's (its pull: a twentieth). With a Gaussian loss that factor carried the step into the chain
    (tests/app/test_pipeline_lock.py)."""
    import gtsam

    dt, tau, sigma, jitter = 0.25, 60.0, 2.5, 0.005
    phi = np.exp(-dt / tau)
    s = np.sqrt(sigma**2 * (1 - phi**2) + (1 + phi**2) * jitter**2)
    v = gtsam.Values()
    v.insert(1, to_gtsam_pose(Pose(np.eye(3), np.zeros(3))))
    for dx, ratio_lo, ratio_hi in ((s, 0.7, 1.0), (2.0, 0.0, 0.2)):
        v2 = gtsam.Values(v)
        v2.insert(2, to_gtsam_pose(Pose(np.eye(3), np.array([dx, 0.0, 0.0]))))
        args = ((1, 2), np.zeros(3), np.zeros(3), dt, sigma, tau, jitter)
        gauss = telemetry_gauss_markov_factor(*args).error(v2)
        cauchy = telemetry_gauss_markov_factor(*args, cauchy_k=2.0).error(v2)
        assert ratio_lo <= cauchy / gauss <= ratio_hi, (dx, cauchy, gauss)
    with pytest.raises(ValidationError, match="Cauchy"):
        telemetry_gauss_markov_factor((1, 2), np.zeros(3), np.zeros(3), dt, sigma, tau, jitter, cauchy_k=-1.0)


def test_cauchy_relative_motion_keeps_the_rotation_at_a_position_step() -> None:
    """The Cauchy relative motion is two factors, translation and rotation, each with its own loss: at a 2 m
    position step the gyro's rotation still weighs as a Gaussian factor (one loss on the 6-D residual dropped
    it with the translation, and the step's keyframe took 1.7 deg of yaw to explain the step sideways)."""
    import gtsam

    from companion.core.factors import relative_motion_factors

    v = gtsam.Values()
    v.insert(1, to_gtsam_pose(Pose(np.eye(3), np.zeros(3))))
    v.insert(2, to_gtsam_pose(Pose(so3_exp([0.0, 0.0, 0.002]), np.array([2.0, 0.0, 0.0]))))  # 67 and 1 sigma
    ident = Pose(np.eye(3), np.zeros(3))
    assert len(relative_motion_factors(1, 2, ident, 0.03, 0.002)) == 1  # Gaussian: the paper's one factor
    trans, rot = relative_motion_factors(1, 2, ident, 0.03, 0.002, cauchy_k=2.0)
    assert rot.error(v) == pytest.approx(2.0**2 / 2.0 * np.log1p((1.0 / 2.0) ** 2), rel=1e-3)  # Cauchy, 1 sigma
    assert trans.error(v) < 0.02 * 0.5 * (2.0 / 0.03) ** 2


def test_first_prior_follows_the_receiver_and_is_not_counted_twice() -> None:
    """``prior_sigma_translation_m`` None: the first keyframe's position is as uncertain as the receiver says
    (2.5 m), also with the Gauss-Markov process's own ``N(0, sigma^2)`` (one prior, not two)."""
    from tests.core.test_graph import _empty_measure

    std = replace(RTK, telemetry_sigma_translation_m=2.5, prior_sigma_translation_m=None)
    assert std.first_prior_sigma_translation_m == 2.5
    assert replace(std, prior_sigma_translation_m=0.7).first_prior_sigma_translation_m == 0.7
    assert GraphConfig(telemetry_sigma_translation_m=None).first_prior_sigma_translation_m == 1.0
    gt = _arc_path(2)
    for cfg in (std, replace(std, telemetry_gauss_markov=False)):
        r = KeyframeEstimator(CAM, MOUNT.T_body_cam, cfg).add_keyframe(1_000_000, gt[0], _empty_measure)
        np.testing.assert_allclose(np.diag(r.covariance_6x6)[:3], 2.5**2, rtol=1e-3)
