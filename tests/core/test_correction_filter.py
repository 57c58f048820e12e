"""Correction Kalman filter: smoothing, Mahalanobis gate, forced re-initialisation, GTSAM covariance mapping."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.core.correction_filter import (
    CorrectionFilter,
    CorrectionFilterConfig,
    GateOutcome,
    apply_correction,
    correction_from_poses,
    correction_measurement,
    pose_from_xi,
    xi_from_pose,
)
from companion.core.frames import Pose, so3_exp, so3_log
from companion.errors import ValidationError

TRUE_XI = np.array([2.0, -1.5, 0.8, 0.01, -0.02, 0.05])  # x, y, z (m), rx, ry, rz (rad)
SIG = np.array([0.5, 0.5, 0.5, 0.01, 0.01, 0.01])
COV = np.diag(SIG**2)


#: The filter fusing keyframes as independent measurements (``fuse_keyframes``), without the wander state.
FUSE = CorrectionFilterConfig(
    fuse_keyframes=True, wander_sigma_position_m=0.0, wander_sigma_roll_pitch_deg=0.0, wander_sigma_yaw_deg=0.0
)


def _noisy(rng: np.random.Generator) -> np.ndarray:
    return TRUE_XI + rng.normal(0.0, SIG)


def test_first_update_initialises_and_apply_composes():
    f = CorrectionFilter()
    assert not f.initialised and f.correction.is_close(Pose.identity())
    r = f.update(TRUE_XI, COV)
    assert r.outcome is GateOutcome.INITIALISED and r.accepted and not r.reset_required
    assert np.allclose(f.xi, TRUE_XI) and np.allclose(f.covariance, COV)
    T_tel = Pose(so3_exp([0.1, 0.2, -0.3]), [10.0, 20.0, -30.0])
    C = pose_from_xi(TRUE_XI)
    T = f.apply(T_tel)
    assert np.allclose(T.t, T_tel.t + TRUE_XI[:3]) and np.allclose(T.R, C.R @ T_tel.R)
    assert np.allclose(C.t, TRUE_XI[:3]) and np.allclose(so3_log(C.R), TRUE_XI[3:])


def test_correction_round_trip():
    T_tel = Pose(so3_exp([0.1, 0.2, -0.3]), [10.0, 20.0, -30.0])
    T_opt = Pose(so3_exp([0.12, 0.18, -0.25]), [11.0, 19.0, -29.0])
    assert apply_correction(correction_from_poses(T_opt, T_tel), T_tel).is_close(T_opt, 1e-12, 1e-12)


def test_correction_holds_independent_position_and_heading_errors_anywhere():
    """GNSS position error and heading error are separate drifts: a correction measured at one place
    corrects the telemetry exactly 150 m away. The pose product T_opt @ T_tel^-1 would rotate the position
    about the local origin: off by the heading error times the distance flown."""
    heading_err = so3_exp([0.0, 0.0, np.radians(2.5)])
    pos_err = np.array([1.5, -0.8, 0.3])

    def telemetry(T_true: Pose) -> Pose:
        return Pose(heading_err @ T_true.R, T_true.t + pos_err)

    A = Pose(so3_exp([0.02, -0.01, 0.7]), [20.0, 5.0, -30.0])
    B = Pose(so3_exp([0.01, 0.03, 2.1]), [-90.0, 110.0, -60.0])
    C = correction_from_poses(A, telemetry(A))
    assert apply_correction(C, telemetry(B)).is_close(B, 1e-9, 1e-9)
    product = A @ telemetry(A).inverse()
    assert np.linalg.norm((product @ telemetry(B)).t - B.t) > 5.0


def test_smooths_noisy_corrections():
    rng = np.random.default_rng(4)
    f = CorrectionFilter(FUSE)
    single = []
    for _ in range(40):
        f.predict(0.5)
        z = _noisy(rng)
        single.append(np.abs(z - TRUE_XI))
        assert f.update(z, COV).accepted
    err = np.abs(f.xi - TRUE_XI)
    assert np.all(err < 0.5 * np.mean(single, axis=0))
    assert np.all(np.sqrt(np.diag(f.covariance)) < 0.5 * SIG)
    assert f.rejected_total < 0.05 * 600  # the bias does not move the innovations: the 99 % gate refuses ~1 %


def test_outlier_is_rejected_and_counted():
    rng = np.random.default_rng(5)
    f = CorrectionFilter()
    for _ in range(10):
        f.predict(0.5)
        f.update(_noisy(rng), COV)
    before = f.xi
    jump = TRUE_XI + np.array([15.0, 0, 0, 0, 0, 0])
    r = f.update(jump, COV)
    assert r.outcome is GateOutcome.REJECTED and not r.accepted
    assert r.mahalanobis_sq > CorrectionFilterConfig().gate_chi2
    assert (r.consecutive_rejections, r.rejected_total) == (1, 1)
    assert np.allclose(f.xi, before)
    r = f.update(_noisy(rng), COV)
    assert r.outcome is GateOutcome.ACCEPTED and r.consecutive_rejections == 0 and r.rejected_total == 1


def test_consecutive_rejections_force_reinitialisation():
    rng = np.random.default_rng(6)
    f = CorrectionFilter(CorrectionFilterConfig(max_consecutive_rejections=3))
    for _ in range(10):
        f.predict(0.5)
        f.update(_noisy(rng), COV)
    moved = TRUE_XI + np.array([0.0, 12.0, 0.0, 0.0, 0.0, 0.2])  # e.g. the GPS re-converged elsewhere
    outcomes = [f.update(moved, COV) for _ in range(3)]
    assert [o.outcome for o in outcomes] == [
        GateOutcome.REJECTED,
        GateOutcome.REJECTED,
        GateOutcome.REINITIALISED,
    ]
    last = outcomes[-1]
    assert last.reset_required and last.consecutive_rejections == 3 and last.reinitialised_total == 1
    assert np.allclose(f.xi, moved)
    assert f.update(moved, COV).outcome is GateOutcome.ACCEPTED


def test_predict_grows_covariance():
    cfg = CorrectionFilterConfig(
        random_walk_translation_m_per_sqrt_s=0.1,
        random_walk_rotation_deg_per_sqrt_s=0.2,
        wander_sigma_position_m=0.0,
        wander_sigma_roll_pitch_deg=0.0,
        wander_sigma_yaw_deg=0.0,
    )
    f = CorrectionFilter(cfg)
    f.predict(1.0)  # before initialisation: nothing to predict
    assert not f.initialised
    f.reset(TRUE_XI, COV)
    f.predict(4.0)
    expected = np.diag(COV) + 4.0 * np.array([0.01] * 3 + [np.radians(0.2) ** 2] * 3)
    assert np.allclose(np.diag(f.covariance), expected)
    assert np.allclose(f.xi, TRUE_XI)
    with pytest.raises(ValidationError):
        f.predict(-1.0)


def test_rotation_innovation_wraps_around_pi():
    f = CorrectionFilter(FUSE)
    cov = np.diag([0.25] * 3 + [np.radians(10.0) ** 2] * 3)
    f.reset(np.array([0, 0, 0, 0, 0, np.radians(175.0)]), cov)
    r = f.update(np.array([0, 0, 0, 0, 0, np.radians(-175.0)]), cov)  # 10 deg away, not 350
    assert r.accepted and r.mahalanobis_sq < 2.0
    yaw = so3_log(f.correction.R)[2]
    assert abs(abs(np.degrees(yaw)) - 180.0) < 1.0


def test_invalid_measurements_rejected():
    f = CorrectionFilter()
    with pytest.raises(ValidationError, match="shape"):
        f.update(np.zeros(5), COV)
    with pytest.raises(ValidationError, match="finite"):
        f.update(np.array([np.nan, 0, 0, 0, 0, 0]), COV)
    with pytest.raises(ValidationError, match="positive definite"):
        f.update(TRUE_XI, -COV)
    with pytest.raises(ValidationError, match="6x6"):
        f.update(TRUE_XI, np.eye(3))
    assert not f.initialised


def test_correction_measurement_maps_gtsam_covariance():
    rng = np.random.default_rng(7)
    T_tel = Pose(so3_exp([0.05, -0.1, 1.2]), [40.0, -25.0, -60.0])
    T_opt = Pose(so3_exp([0.06, -0.09, 1.23]), [41.0, -24.0, -59.5])
    L = np.diag([0.01, 0.012, 0.02, 0.3, 0.4, 0.5])  # rot (rad), trans (m), GTSAM order
    L[3, 0] = 0.002
    cov_gtsam = L @ L.T
    xi, cov = correction_measurement(T_opt, cov_gtsam, T_tel)
    assert np.allclose(xi, xi_from_pose(correction_from_poses(T_opt, T_tel)))
    # Monte Carlo: perturb T_opt on the right (body frame) as GTSAM does; empirical covariance of xi.
    d = rng.multivariate_normal(np.zeros(6), cov_gtsam, size=20000)
    R_opt = T_opt.R @ Rotation.from_rotvec(d[:, :3]).as_matrix()  # (n, 3, 3)
    t_opt = T_opt.t + d[:, 3:] @ T_opt.R.T
    R_c = R_opt @ T_tel.R.T
    t_c = t_opt - T_tel.t
    samples = np.concatenate([t_c, Rotation.from_matrix(R_c).as_rotvec()], axis=1)
    emp = np.cov(samples.T)
    sd = np.sqrt(np.diag(cov))
    assert np.allclose(np.sqrt(np.diag(emp)), sd, rtol=0.05)
    corr, corr_emp = cov / np.outer(sd, sd), emp / np.outer(sd, sd)
    assert np.abs(corr - corr_emp).max() < 0.05


def test_wander_grows_bounded_and_a_wandering_offset_is_tracked():
    """The offset's Gauss-Markov wander: its variance over a carry grows as sigma^2 (1 - exp(-2 dt / tau)),
    bounded (a random walk's would not be), and a filter fed with a wandering offset follows it."""
    cfg = CorrectionFilterConfig(
        random_walk_translation_m_per_sqrt_s=0.01,
        random_walk_rotation_deg_per_sqrt_s=0.01,
        fuse_keyframes=True,
        wander_sigma_position_m=1.0,
        wander_sigma_roll_pitch_deg=0.1,
        wander_sigma_yaw_deg=2.0,
        wander_tau_s=60.0,
    )
    f = CorrectionFilter(cfg)
    f.reset(TRUE_XI, COV)
    sw = np.array([1.0] * 3 + list(np.radians([0.1, 0.1, 2.0])))
    rw = np.array([0.01] * 3 + [np.radians(0.01)] * 3) ** 2
    for dt in (0.5, 10.0, 600.0):
        g = CorrectionFilter(cfg)
        g.reset(TRUE_XI, COV)
        for _ in range(10):
            g.predict(dt / 10)
        expected = np.diag(COV) + rw * dt + sw**2 * (1.0 - np.exp(-2.0 * dt / 60.0))
        assert np.allclose(np.diag(g.covariance), expected, rtol=1e-9)
    assert np.all(np.diag(g.covariance) < np.diag(COV) + rw * 600 + sw**2 * 1.0001)
    # A first-order Gauss-Markov offset (tau 60 s, 1 m) measured every 0.3 s with 0.3 m noise: tracked to
    # within its measurement noise, and the filter's covariance covers the error (NEES near 3).
    rng = np.random.default_rng(4)
    dt, tau = 0.3, 60.0
    phi = np.exp(-dt / tau)
    w = rng.normal(0.0, 1.0, 3)
    b = np.array([2.0, -1.0, 0.5])
    sig_m = np.array([0.3, 0.3, 0.3, 0.002, 0.002, 0.004])
    f = CorrectionFilter(cfg)
    nees, rejected = [], 0
    for k in range(2000):
        w = phi * w + rng.normal(0.0, np.sqrt(1.0 - phi**2), 3)
        truth = np.concatenate([b + w, [0.0, 0.0, 0.01]])
        if k:
            f.predict(dt)
        r = f.update(truth + rng.normal(0.0, sig_m), np.diag(sig_m**2))
        rejected += not r.accepted
        if k > 200:
            e = f.xi[:3] - truth[:3]
            nees.append(float(e @ np.linalg.solve(f.covariance[:3, :3], e)))
    assert 2.0 < np.mean(nees) < 4.5
    assert rejected < 0.03 * 2000  # the 99 % gate refuses about 1 % of consistent measurements


def test_adopting_keyframes_takes_each_accepted_correction_and_its_covariance():
    """The default: the graph's estimate already holds the earlier keyframes, so an accepted one is adopted,
    not fused again (its covariance does not shrink below the graph's); outliers are still gated."""
    rng = np.random.default_rng(5)
    f = CorrectionFilter()
    assert not f.config.fuse_keyframes
    for _ in range(20):
        f.predict(0.3)
        z = _noisy(rng)
        assert f.update(z, COV).accepted
        assert np.allclose(f.xi, z) and np.allclose(f.covariance, COV)
    f.predict(0.3)
    assert f.update(TRUE_XI + np.array([5.0, 0, 0, 0, 0, 0]), COV).outcome is GateOutcome.REJECTED
    assert np.allclose(f.xi, z)


# ---- the persistent error: constant, or adaptive (covariance matching of the innovations) --------------------
def _adaptive(**kw: object) -> CorrectionFilterConfig:
    """Adaptive, with floors below what the tests put in (the shipped floors carry the flights' slow error)."""
    floors = {"persistent_floor_position_m": 0.15, "persistent_floor_roll_pitch_deg": 0.1,
              "persistent_floor_yaw_deg": 0.15}
    return CorrectionFilterConfig(persistent_model="adaptive", **{**floors, **kw})  # type: ignore[arg-type]


#: A drift model quieter than the shipped one (1 m, 2 deg wander): the estimate's scatter comes mostly from the drift
#: it subtracts (pairs 6 s apart), and with the shipped model a 30 s window's yaw estimate scatters to ~0.4 deg on no
#: undeclared error at all (below the shipped 0.6 deg floor).
QUIET = {"wander_sigma_position_m": 0.3, "wander_sigma_yaw_deg": 0.5}


def _fly_adaptive(
    cfg: CorrectionFilterConfig, unmodelled: np.ndarray, n: int = 600, dt: float = 0.3, seed: int = 7,
    bias: np.ndarray | None = None,
) -> CorrectionFilter:
    """Keyframes every ``dt`` s of an offset that drifts exactly as the filter's process model says (random walk
    plus Gauss-Markov wander), each measured with the covariance it declares (``R``) plus an error it does not
    declare: white with sigmas ``unmodelled`` (xi order), or the constant ``bias``."""
    rng = np.random.default_rng(seed)
    f = CorrectionFilter(cfg)
    c = cfg
    rw_rot = np.radians(c.random_walk_rotation_deg_per_sqrt_s)
    rw = np.array([c.random_walk_translation_m_per_sqrt_s] * 3 + [rw_rot] * 3)
    rp, yw = np.radians(c.wander_sigma_roll_pitch_deg), np.radians(c.wander_sigma_yaw_deg)
    s_w = np.array([c.wander_sigma_position_m] * 3 + [rp, rp, yw])
    phi = np.exp(-dt / c.wander_tau_s)
    b, w = TRUE_XI.copy(), np.zeros(6)
    R_sig = np.array([0.15, 0.15, 0.15, 0.001, 0.001, 0.002])
    R = np.diag(R_sig**2)
    for _ in range(n):
        f.predict(dt)
        b = b + rw * np.sqrt(dt) * rng.normal(size=6)
        w = phi * w + s_w * np.sqrt(1.0 - phi * phi) * rng.normal(size=6)
        err = rng.normal(0.0, R_sig) + (bias if bias is not None else rng.normal(0.0, unmodelled))
        f.update(b + w + err, R)
    return f


def test_constant_persistent_error_is_the_configured_sigmas():
    f = CorrectionFilter(CorrectionFilterConfig(persistent_model="constant"))
    f.update(TRUE_XI, COV)
    c = f.config
    rp, yw = np.radians(c.persistent_sigma_roll_pitch_deg), np.radians(c.persistent_sigma_yaw_deg)
    assert np.allclose(f.persistent_variances(), np.array([c.persistent_sigma_position_m] * 3 + [rp, rp, yw]) ** 2)
    sp, sy = f.carried_sigmas()
    assert sp == pytest.approx(np.sqrt(0.25 + 0.36)) and sy == pytest.approx(np.hypot(np.degrees(0.01), 0.6))


def test_adaptive_persistent_sigma_converges_to_the_unmodelled_error():
    """Synthetic keyframes whose undeclared error is known (0.4 m per axis, 0.25 deg roll/pitch, 0.5 deg yaw, white),
    on an offset that drifts as the filter's model says: the covariance-matching estimate (pairs 6 s apart, the last
    120 s) finds it within 15 %, where the constant says 0.6 m / 0.6 deg;
    with no undeclared error it stays at its floors (0.15 m, 0.1 / 0.15 deg)."""
    true = np.array([0.4, 0.4, 0.4, np.radians(0.25), np.radians(0.25), np.radians(0.5)])
    # The gate tests a keyframe against the declared covariances only; opened here so that every innovation is
    # counted. In flight the estimate sees accepted innovations only: an undeclared error large enough to be refused
    # is underestimated (the refusals themselves, then health, deal with that).
    cfg = _adaptive(gate_chi2=1e9, persistent_window_s=120.0, **QUIET)
    f = _fly_adaptive(cfg, true)
    s = f.persistent_estimator.sigmas()
    assert s[0] == pytest.approx(0.4, rel=0.15)
    assert np.degrees(s[1]) == pytest.approx(0.25, rel=0.15)
    assert np.degrees(s[2]) == pytest.approx(0.5, rel=0.15)
    assert np.allclose(f.persistent_variances(), np.array([s[0]] * 3 + [s[1], s[1], s[2]]) ** 2)
    clean = _fly_adaptive(_adaptive(**QUIET), np.zeros(6), seed=8).persistent_estimator
    assert np.allclose(clean.sigmas(), cfg.persistent_config().floors())
    assert all(99 <= n <= 101 for n in clean.counts())  # 30 s of keyframes every 0.3 s


def test_adaptive_persistent_sigma_cannot_see_an_error_every_keyframe_shares():
    """The model broken: the same 0.4 m / 0.5 deg bias in every keyframe (the network's consistent offset). It cancels
    in the innovations, so the estimate stays at its floor: the floor, not the estimate, has to carry such an
    error (companion.core.persistent_error, "What it cannot see")."""
    bias = np.array([0.4, -0.4, 0.4, 0.0, 0.0, np.radians(0.5)])
    cfg = _adaptive(**QUIET)
    f = _fly_adaptive(cfg, np.zeros(6), bias=bias)
    assert f.rejected_total < 0.05 * 600  # the bias does not move the innovations: the 99 % gate refuses ~1 %
    assert np.allclose(f.persistent_estimator.sigmas(), cfg.persistent_config().floors())
    assert np.linalg.norm(f.xi[:3] - TRUE_XI[:3]) > 0.4  # the correction does carry the bias


def test_adaptive_persistent_sigma_starts_at_its_floor_and_skips_innovations_against_a_reset():
    cfg = _adaptive(persistent_min_pairs=10, persistent_lag_s=0.0)
    f = CorrectionFilter(cfg)
    floors = cfg.persistent_config().floors()
    f.reset(np.zeros(6), np.diag([9.0] * 3 + [0.01] * 3))  # the GPS/IMU prior
    f.predict(0.3)
    assert f.update(TRUE_XI + 0.5 * SIG, COV).accepted  # a large innovation against the prior: not an image error
    assert f.persistent_estimator.counts() == (0, 0, 0)
    assert np.allclose(f.persistent_estimator.sigmas(), floors)
    noisy = [TRUE_XI + (1.0 if k % 2 else -1.0) * np.array([0.8, 0.8, 0.8, 0.0, 0.0, 0.0]) for k in range(10)]
    for k, z in enumerate(noisy):  # keyframes 1.6 m apart with a declared 0.5 m: an undeclared error
        f.predict(0.3)
        assert f.update(z, COV * np.array([1.0] * 3 + [1.0] * 3)).accepted or k == 0
        assert np.allclose(f.persistent_estimator.sigmas(), floors) or k == 9  # too few pairs: the floor
    assert f.persistent_estimator.counts() == (10, 10, 10)
    assert f.persistent_estimator.sigmas()[0] > 0.8  # enough pairs: the estimate


def test_adaptive_persistent_error_is_none_on_a_receiver_position():
    """RTK pass-through: a keyframe whose position is the telemetry's (correction position exactly zero) carries the
    receiver's sigma in its covariance, and no image position error (only the survey's few cm); its yaw still gets the
    image's."""
    cfg = _adaptive()
    f = CorrectionFilter(cfg)
    xi = np.array([0.0, 0.0, 0.0, 0.001, -0.002, 0.01])
    R = np.diag([0.05**2] * 3 + [1e-6, 1e-6, 4e-6])
    for _ in range(20):
        f.predict(0.3)
        f.update(xi, R)
    v = f.persistent_variances()
    assert np.allclose(v[:3], cfg.persistent_floor_receiver_position_m**2) and v[5] > 0.0
    f.predict(2.0)  # the receiver's position error does not grow with the carry; the heading's does
    assert np.allclose(f.covariance[:3, :3], R[:3, :3]) and f.covariance[5, 5] > R[5, 5]
    assert f.persistent_estimator.counts()[0] == 0  # no position innovation counted
    f.predict(0.3)
    f.update(xi + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0]), R + np.diag([0.5, 0.5, 0.5, 0, 0, 0]))
    assert np.all(f.persistent_variances()[:3] > 0.02)  # an image position again (the check failed)
    f.predict(0.3)  # the bare GPS/IMU position of a standard receiver (2.5 m): not vouched for, the floor stays
    f.update(xi, np.diag([2.5**2] * 3 + [1e-6, 1e-6, 4e-6]))
    assert np.all(f.persistent_variances()[:3] > 0.02)
    f.reset(np.zeros(6), np.diag([9.0] * 3 + [1e-4] * 3))  # the GPS/IMU prior is no receiver measurement either
    assert np.all(f.persistent_variances()[:3] > 0.02)


def test_persistent_model_config_is_checked():
    with pytest.raises(ValidationError, match="persistent_model"):
        CorrectionFilterConfig(persistent_model="magic")
    with pytest.raises(ValidationError, match="below its floor"):
        CorrectionFilterConfig(persistent_floor_position_m=1.0, persistent_ceiling_position_m=0.5)
