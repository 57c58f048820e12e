"""The nacelle yaw as a state of the pose graph (real GTSAM): a turbine description whose nacelle yaw is 3 deg off
(a survey's error), seen along an arc. With the state the graph finds the rotor's turn and keeps the drone
where the GPS/IMU trajectory and the tower put it; without it the estimate follows the surveyed rotor."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.core.camera import project_points
from companion.core.frames import FloatArray, Pose, so3_exp, so3_log
from companion.core.graph import BatchGaussNewton, BodyWidths, GraphConfig, KeyframeEstimator
from companion.core.graph.nacelle import model_pose, rotate_points
from companion.core.search import Correspondences
from companion.core.skeleton import TurbineModel
from tests.core.test_graph import CAM, DT_USEC, MOUNT, _arc_path

TRUE = TurbineModel()
SURVEY_ERROR_DEG = 3.0
SURVEYED = replace(TRUE, nacelle_yaw_deg=TRUE.nacelle_yaw_deg + SURVEY_ERROR_DEG)
AXIS = (TRUE.base_ned_m[0], TRUE.base_ned_m[1])
WIDTHS = BodyWidths.of(TRUE.appearance, AXIS)
#: The GPS/IMU error: a constant world offset (the origin's) and a compass heading 2 deg off.
OFFSET_M = np.array([1.5, -1.0, 0.8])


def _survey_measure(T_gt: Pose, jitter_px: float, seed: int):
    """measure(): the true turbine's projections at the true pose, each matched to the surveyed description's
    landmark of the same index (what the active search gives: it only knows the description)."""
    rng = np.random.default_rng(seed)
    true_sk, model_sk = TRUE.skeleton(), SURVEYED.skeleton()
    T_cam_world = (T_gt @ MOUNT.T_body_cam).inverse()
    ls_true, li, _ = true_sk.line_samples()
    ls_model, li_model, _ = model_sk.line_samples()
    assert np.array_equal(li, li_model)
    pp = project_points(CAM, T_cam_world, true_sk.points_ned_m)
    pl = project_points(CAM, T_cam_world, ls_true)
    okp, okl = pp.in_image, pl.in_image
    # search normals: perpendicular to each sample's line in the image, from a neighbouring sample
    ends = true_sk.line_endpoints_ned_m
    d = project_points(CAM, T_cam_world, ls_true + 0.01 * (ends[li, 1] - ends[li, 0])).uv_px - pl.uv_px
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    normals = np.stack([-d[:, 1], d[:, 0]], axis=1)[okl]
    up = pp.uv_px[okp] + rng.normal(0.0, jitter_px, (int(okp.sum()), 2))
    ul = pl.uv_px[okl] + rng.normal(0.0, jitter_px, (int(okl.sum()), 2))
    pts_m, ls_m = model_sk.points_ned_m[okp], ls_model[okl]

    def measure(T_world_body: Pose) -> Correspondences:
        Tq = (T_world_body @ MOUNT.T_body_cam).inverse()
        return Correspondences(
            np.nonzero(okp)[0], pts_m, np.nan_to_num(project_points(CAM, Tq, pts_m).uv_px), up,
            np.ones(len(up)), li[okl], ls_m, np.nan_to_num(project_points(CAM, Tq, ls_m).uv_px), ul, normals,
            np.ones(len(ul)),
        )

    return measure


def _flight(n: int = 40, offset_m: FloatArray = OFFSET_M, heading_err_deg: float = 2.0):
    gt = _arc_path(n)
    err = so3_exp(np.array([0.0, 0.0, np.radians(heading_err_deg)]))
    gps = [Pose(err @ T.R, T.t + offset_m) for T in gt]
    measures = [_survey_measure(T, 0.5, i) for i, T in enumerate(gt)]
    return gt, gps, measures


#: A standard GNSS (the shipped defaults: an offset correlated over a minute, the compass), with the 1 m first
#: prior these flights were written for (the default follows the receiver's 2.5 m: on this short synthetic arc
#: the state's sigma is then 1.6 deg instead of 1.1).
CFG = GraphConfig(
    telemetry_sigma_translation_m=2.5,
    telemetry_sigma_rotation_rad=float(np.radians(3.0)),
    prior_sigma_translation_m=1.0,
)
#: An RTK receiver: the GPS/IMU positions within centimetres, so the trajectory fixes the world's yaw.
RTK = replace(CFG, telemetry_sigma_translation_m=0.05, telemetry_correlation_s=None, prior_sigma_translation_m=0.05)


def _fly(est, gps, measures) -> list:
    return [est.add_keyframe(i * DT_USEC, g, m) for i, (g, m) in enumerate(zip(gps, measures, strict=True))]


def _errors(est, gt) -> tuple[float, float]:
    """Mean position (m) and yaw (deg) error of the final estimates."""
    poses = est.estimates()
    dp = [np.linalg.norm(poses[i].t - T.t) for i, T in enumerate(gt)]
    dy = [abs(np.degrees(so3_log(poses[i].R @ T.R.T)[2])) for i, T in enumerate(gt)]
    return float(np.mean(dp)), float(np.mean(dy))


def test_model_pose_sees_the_description_as_the_turned_turbine() -> None:
    T = _arc_path(1)[0]
    P = TRUE.skeleton().points_ned_m
    Q = rotate_points(P, AXIS, np.radians(3.0))
    M = model_pose(T, AXIS, np.radians(3.0))
    np.testing.assert_allclose(T.inverse().apply(Q), M.inverse().apply(P), atol=1e-9)
    # the surveyed description turned by minus its error is the true turbine (NED yaw sense)
    np.testing.assert_allclose(
        rotate_points(SURVEYED.skeleton().points_ned_m, AXIS, -np.radians(SURVEY_ERROR_DEG)), P, atol=1e-9
    )


def test_graph_recovers_a_3_deg_nacelle_yaw_error_and_isam2_agrees_with_batch() -> None:
    """With centimetre GPS/IMU positions (RTK) the trajectory fixes the world's yaw: the rotor's turn is found."""
    gt, gps, measures = _flight(offset_m=np.array([0.03, -0.02, 0.02]), heading_err_deg=0.5)
    isam = KeyframeEstimator(CAM, MOUNT.T_body_cam, RTK, WIDTHS)
    res = _fly(isam, gps, measures)
    psi, sigma = isam.nacelle_yaw or (np.nan, np.nan)
    assert np.degrees(psi) == pytest.approx(-SURVEY_ERROR_DEG, abs=0.3)  # the survey's error, turned back
    assert np.degrees(sigma) < 0.5 and abs(psi + np.radians(SURVEY_ERROR_DEG)) < 3.0 * sigma
    assert res[-1].nacelle_yaw_rad == psi and res[-1].nacelle_yaw_sigma_rad == sigma
    pos_m, yaw_deg = _errors(isam, gt)
    assert pos_m < 0.1 and yaw_deg < 0.2

    batch = BatchGaussNewton(CAM, MOUNT.T_body_cam, RTK, WIDTHS)
    _fly(batch, gps, measures)
    isam.refine()
    psi_i, sigma_i = isam.nacelle_yaw or (np.nan, np.nan)
    psi_b, sigma_b = batch.nacelle_yaw or (np.nan, np.nan)
    assert np.degrees(psi_b) == pytest.approx(np.degrees(psi_i), abs=0.02)
    assert sigma_b == pytest.approx(sigma_i, rel=0.05)
    pi, pb = isam.estimates(), batch.estimates()
    for i in range(len(gt)):
        dt, dr = pi[i].distance_to(pb[i])
        assert dt < 0.01 and np.degrees(dr) < 0.02


def test_with_a_standard_gnss_the_state_is_honest_and_better_than_the_surveyed_rotor() -> None:
    """A standard GNSS (2.5 m, its offset correlated for a minute; the compass 2 deg off): a 30 m arc fixes the
    world's yaw only to about a degree and a half, and the state says so; without the state the estimate
    follows the surveyed rotor, twice as far off."""
    gt, gps, measures = _flight()
    with_state = KeyframeEstimator(CAM, MOUNT.T_body_cam, CFG, WIDTHS)
    without = KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(CFG, nacelle_yaw_state=False), WIDTHS)
    res = _fly(with_state, gps, measures)
    _fly(without, gps, measures)
    assert without.nacelle_yaw is None
    psi, sigma = with_state.nacelle_yaw or (np.nan, np.nan)
    assert sigma < np.radians(SURVEY_ERROR_DEG) and abs(psi + np.radians(SURVEY_ERROR_DEG)) < 3.0 * sigma
    last = res[-1]
    err = last.T_world_body.t - gt[-1].t
    assert float(err @ np.linalg.solve(last.covariance_6x6[:3, :3], err)) < 7.81  # within its 95 % bound (3 DoF)
    pos_s, yaw_s = _errors(with_state, gt)
    pos_w, yaw_w = _errors(without, gt)
    assert pos_w > 1.5 * pos_s and yaw_w > 1.5 * yaw_s


def test_a_restarted_graph_keeps_the_yaw_it_was_given() -> None:
    gt, gps, measures = _flight(6)
    est = KeyframeEstimator(CAM, MOUNT.T_body_cam, CFG, WIDTHS, nacelle_prior=(np.radians(-2.9), np.radians(0.3)))
    _fly(est, gps, measures)
    psi, sigma = est.nacelle_yaw or (np.nan, np.nan)
    assert np.degrees(psi) == pytest.approx(-3.0, abs=0.3) and np.degrees(sigma) <= 0.3


def test_a_fixed_lag_smoother_keeps_the_state_past_its_window_and_tracks_full_isam2() -> None:
    """The fixed-lag smoother re-stamps the nacelle yaw with the newest keyframe's time at every update: 40
    keyframes through a 10-keyframe window, the old keyframes marginalised but not the state, whose estimate
    and sigma (the whole flight's information) stay those of the full iSAM2 on the same flight."""
    import gtsam

    gt, gps, measures = _flight()
    full = KeyframeEstimator(CAM, MOUNT.T_body_cam, CFG, WIDTHS)
    lag = KeyframeEstimator(CAM, MOUNT.T_body_cam, replace(CFG, fixed_lag_keyframes=10), WIDTHS)
    r_full, r_lag = _fly(full, gps, measures), _fly(lag, gps, measures)
    assert sorted(lag.estimates()) == list(range(30, 40))  # the window moved on
    stamps = lag._backend._smoother.timestamps()  # type: ignore[attr-defined]
    assert stamps[int(gtsam.symbol("n", 0))] == stamps[int(gtsam.symbol("x", 39))]  # still the newest
    psi_f, sigma_f = full.nacelle_yaw or (np.nan, np.nan)
    psi_l, sigma_l = lag.nacelle_yaw or (np.nan, np.nan)
    assert sigma_f < 0.5 * np.radians(SURVEY_ERROR_DEG)  # the flight told the state something
    assert np.degrees(psi_l) == pytest.approx(np.degrees(psi_f), abs=0.01)
    assert sigma_l == pytest.approx(sigma_f, rel=0.01)
    for a, b in zip(r_lag, r_full, strict=True):
        assert a.T_world_body.distance_to(b.T_world_body)[0] < 0.01
        assert a.nacelle_yaw_rad is not None and b.nacelle_yaw_rad is not None
        assert abs(np.degrees(a.nacelle_yaw_rad - b.nacelle_yaw_rad)) < 0.01
    np.testing.assert_allclose(r_lag[-1].covariance_6x6, r_full[-1].covariance_6x6, rtol=0.02, atol=1e-9)
