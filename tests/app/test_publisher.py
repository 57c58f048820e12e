"""EstimatePublisher: carry-forward with telemetry motion, covariance, gating, sending rules."""

from __future__ import annotations

import numpy as np

from companion.app.pipeline import KeyframeOutput, KeyframeTimings
from companion.app.publisher import EstimatePublisher, correction_from_keyframe
from companion.core.correction_filter import CorrectionFilterConfig, apply_correction, pose_from_xi
from companion.core.frames import Pose, so3_exp
from companion.core.health import HealthConfig, HealthInputs, HealthState, KeyframeHealth
from companion.core.search import Correspondences

T_TEL = Pose(so3_exp([0.02, -0.01, 1.2]), [30.0, -12.0, -45.0])
#: the truth is 1.5 m north and 0.8 deg of heading away from the telemetry
C_TRUE = Pose(so3_exp([0.0, 0.0, np.radians(0.8)]), [1.5, 0.0, 0.0])
COV = np.diag([0.05**2] * 3 + [np.radians(0.2) ** 2] * 3)
#: the filter without the persistent-error floor: its covariance is then the keyframes' alone
NO_FLOOR = CorrectionFilterConfig(
    persistent_sigma_position_m=0.0, persistent_sigma_roll_pitch_deg=0.0, persistent_sigma_yaw_deg=0.0,
    persistent_model="constant",
)
#: Health that carries a correction without good keyframes for at most 4 s (``max_carry_s``; the default carries
#: it while its sigma stays trusted, up to 30 s): these tests lose the turbine.
LOSE_AFTER_4S = HealthConfig(max_carry_s=4.0)


def _kf(i: int, t_usec: int, T_tel: Pose, reinit: bool = False) -> KeyframeOutput:
    empty = np.zeros((7, 2, 2), np.float32)
    return KeyframeOutput(
        i,
        t_usec,
        i,
        T_tel,
        T_tel,
        apply_correction(C_TRUE, T_tel),
        COV,
        6,
        40,
        False,
        reinit,
        0.3,
        empty,
        empty,
        Correspondences.empty(),
        KeyframeTimings(0, 0, 0, 0),
    )


def _inputs(t: int, visible: float = 1.0) -> HealthInputs:
    return HealthInputs(t, 0.0, 0.0, visible)


def _tracking_publisher() -> EstimatePublisher:
    pub = EstimatePublisher(NO_FLOOR, LOSE_AFTER_4S)
    for i in range(3):
        t = 100_000 * (i + 1)
        pub.on_keyframe(_kf(i, t, T_TEL), _inputs(t))
    assert pub.health.state is HealthState.TRACKING
    return pub


def test_correction_from_keyframe_recovers_the_correction():
    xi, cov = correction_from_keyframe(apply_correction(C_TRUE, T_TEL), COV, T_TEL)
    assert pose_from_xi(xi).is_close(C_TRUE, 1e-9, 1e-9)
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_nothing_is_sent_before_tracking():
    pub = EstimatePublisher(CorrectionFilterConfig(), LOSE_AFTER_4S)
    assert pub.estimate(0, T_TEL) is None
    pub.on_keyframe(_kf(0, 100_000, T_TEL), _inputs(100_000))
    assert pub.health.state is not HealthState.TRACKING
    assert pub.estimate(100_000, T_TEL) is None


def test_carry_forward_applies_the_correction_to_new_telemetry():
    pub = _tracking_publisher()
    moved = T_TEL @ Pose(so3_exp([0.0, 0.0, 0.1]), [2.0, 0.5, -0.3])  # the vehicle moved on
    pub.tick(_inputs(350_000))
    est = pub.estimate(350_000, moved)
    assert est is not None
    assert est.T_world_body.is_close(apply_correction(C_TRUE, moved), 1e-3, 1e-4)
    assert est.reset_counter == 0
    cov = est.covariance_6x6
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert len(est.covariance_urt21()) == 21
    # position sigma near the keyframes' 5 cm (plus a little random walk); heading sigma near 0.2 deg
    assert 0.01 < np.sqrt(cov[0, 0]) < 0.2 and np.degrees(np.sqrt(cov[5, 5])) < 1.0


def test_one_bad_keyframe_cannot_make_the_published_pose_jump():
    pub = _tracking_publisher()
    bad = _kf(3, 400_000, T_TEL)
    bad = KeyframeOutput(
        **{**bad.__dict__, "T_world_body": apply_correction(Pose(C_TRUE.R, C_TRUE.t + [4.0, 0, 0]), T_TEL)}
    )
    verdict = pub.on_keyframe(bad, _inputs(400_000))
    assert not verdict.gate.accepted
    est = pub.estimate(400_000, T_TEL)
    assert est is not None and np.linalg.norm(est.T_world_body.t - (apply_correction(C_TRUE, T_TEL)).t) < 0.05


def test_stops_sending_when_lost():
    pub = _tracking_publisher()
    t = 300_000
    while pub.health.state is not HealthState.LOST:
        t += 33_333
        pub.tick(_inputs(t, visible=0.0))
        assert t < 10_000_000
    assert pub.estimate(t, T_TEL) is None


def test_implausible_keyframe_is_refused_and_never_reinitialises():
    pub = _tracking_publisher()
    wild = _kf(3, 400_000, T_TEL)
    for i in range(10):  # far more than max_consecutive_rejections
        t = 400_000 + 100_000 * i
        far = KeyframeOutput(**{**wild.__dict__, "time_usec": t, "T_world_body": Pose(T_TEL.R, T_TEL.t + [20.0, 0, 0])})
        verdict = pub.on_keyframe(far, _inputs(t))
        assert verdict.gate.outcome.value == "implausible" and not verdict.gate.accepted
    est = pub.estimate(t, T_TEL)
    assert est is None or np.linalg.norm(est.T_world_body.t - (apply_correction(C_TRUE, T_TEL)).t) < 0.05
    assert pub.implausible == 10


def test_keyframe_that_does_not_fit_the_model_is_refused():
    pub = _tracking_publisher()
    poor = KeyframeOutput(**{**_kf(3, 400_000, T_TEL).__dict__, "fit_rms_px": 6.0})
    verdict = pub.on_keyframe(poor, _inputs(400_000))
    assert not verdict.gate.accepted
    assert not pub.health.keyframe_is_good(KeyframeHealth(6, 40, 0.01, True, 6.0))


def _lose_and_reacquire(pub: EstimatePublisher, t: int, T_tel: Pose, C: Pose) -> int:
    """Turbine out of view until LOST, then good keyframes (correction ``C``) until health re-initialises."""
    while pub.health.state is not HealthState.LOST:
        t += 100_000
        pub.tick(_inputs(t, visible=0.0))
    i = 10
    while True:
        t += 100_000
        kf = KeyframeOutput(**{**_kf(i, t, T_tel).__dict__, "T_world_body": apply_correction(C, T_tel)})
        if pub.on_keyframe(kf, _inputs(t)).health.reinitialise:
            return t
        i += 1
        assert t < 60_000_000


def test_tracking_loss_carries_the_correction_into_the_new_graph():
    pub = _tracking_publisher()
    moved = T_TEL @ Pose(so3_exp([0.0, 0.0, 0.3]), [8.0, -3.0, 1.0])  # where the turbine is back in view
    t = _lose_and_reacquire(pub, 300_000, moved, C_TRUE)
    seed = pub.reinit_seed(t + 50_000, moved)
    assert seed is not None
    assert seed.correction.is_close(C_TRUE, 1e-3, 1e-4)
    # the keyframes' 5 cm / 0.2 deg, plus the random walk over the ~5 s gap: a few decimetres, a fraction of a degree
    assert 0.02 < seed.sigma_translation_m < 0.5 and 0.001 < seed.sigma_rotation_rad < np.radians(1.0)
    # the filter keeps its state: the first keyframe of the new graph is gated against the carried correction
    first = KeyframeOutput(
        **{**_kf(20, t + 100_000, moved, reinit=True).__dict__, "T_world_body": apply_correction(C_TRUE, moved)}
    )
    assert pub.on_keyframe(first, _inputs(t + 100_000)).gate.outcome.value == "accepted"
    other = Pose(C_TRUE.R, C_TRUE.t + [0.0, 2.0, 0.0])  # 2 m from the carried correction: an outlier
    second = KeyframeOutput(**{**_kf(21, t + 200_000, moved).__dict__, "T_world_body": apply_correction(other, moved)})
    assert not pub.on_keyframe(second, _inputs(t + 200_000)).gate.accepted


def test_link_loss_restarts_from_the_bare_gps_imu_pose():
    pub = _tracking_publisher()
    t = 300_000
    pub.tick(HealthInputs(t, 10.0, 10.0, 1.0))  # heartbeat and telemetry gone: the autopilot may have reset
    assert pub.health.state is HealthState.WAITING_FOR_AUTOPILOT
    for i in range(5):
        t += 100_000
        status = pub.on_keyframe(_kf(10 + i, t, T_TEL), _inputs(t)).health
        if status.reinitialise:
            break
    assert status.reinitialise and status.reinit_cause is not None and status.reinit_cause.value == "link_lost"
    assert pub.reinit_seed(t, T_TEL) is None
    # a fresh filter (GPS/IMU prior): a first keyframe 2 m from the old correction is accepted
    other = Pose(C_TRUE.R, C_TRUE.t + [0.0, 2.0, 0.0])
    first = KeyframeOutput(
        **{**_kf(20, t + 100_000, T_TEL, reinit=True).__dict__, "T_world_body": apply_correction(other, T_TEL)}
    )
    assert pub.on_keyframe(first, _inputs(t + 100_000)).gate.accepted


def test_a_short_link_blip_over_a_continuous_frame_carries_the_correction():
    pub = _tracking_publisher()
    t = 300_000
    pub.tick(HealthInputs(t, 1.0, 1.0, 1.0))  # a 1 s blip: telemetry stale
    assert pub.health.state is HealthState.WAITING_FOR_AUTOPILOT
    for i in range(5):
        t += 100_000
        status = pub.on_keyframe(_kf(10 + i, t, T_TEL), _inputs(t)).health
        if status.reinitialise:
            break
    assert status.reinit_cause is not None and status.reinit_cause.value == "link_lost"
    # the caller saw no EKF reset and no jump of the telemetry over the blip: the correction is carried
    seed = pub.reinit_seed(t, T_TEL, frame_continuous=True)
    assert seed is not None and seed.correction.is_close(C_TRUE, 1e-3, 1e-4)
    other = Pose(C_TRUE.R, C_TRUE.t + [0.0, 2.0, 0.0])  # and the filter kept it: 2 m off is an outlier
    first = KeyframeOutput(
        **{**_kf(20, t + 100_000, T_TEL, reinit=True).__dict__, "T_world_body": apply_correction(other, T_TEL)}
    )
    assert not pub.on_keyframe(first, _inputs(t + 100_000)).gate.accepted


def test_correction_older_than_carry_over_loss_s_is_not_carried():
    pub = EstimatePublisher(CorrectionFilterConfig(carry_over_loss_s=3.0), LOSE_AFTER_4S)
    for i in range(3):
        pub.on_keyframe(_kf(i, 100_000 * (i + 1), T_TEL), _inputs(100_000 * (i + 1)))
    t = _lose_and_reacquire(pub, 300_000, T_TEL, C_TRUE)  # lost 4 s after the last accepted keyframe
    assert pub.reinit_seed(t, T_TEL) is None
    off = EstimatePublisher(CorrectionFilterConfig(carry_over_loss_s=0.0), LOSE_AFTER_4S)
    for i in range(3):
        off.on_keyframe(_kf(i, 100_000 * (i + 1), T_TEL), _inputs(100_000 * (i + 1)))
    t = _lose_and_reacquire(off, 300_000, T_TEL, C_TRUE)
    assert off.reinit_seed(t, T_TEL) is None


def test_persistent_error_is_added_to_the_published_covariance_and_the_carried_seed():
    floors = CorrectionFilterConfig(
        persistent_sigma_position_m=0.5, persistent_sigma_roll_pitch_deg=0.1, persistent_sigma_yaw_deg=0.4,
        persistent_model="constant",
    )
    pubs = []
    for cfg in (NO_FLOOR, floors):
        pub = EstimatePublisher(cfg, LOSE_AFTER_4S)
        for i in range(3):
            pub.on_keyframe(_kf(i, 100_000 * (i + 1), T_TEL), _inputs(100_000 * (i + 1)))
        pub.tick(_inputs(350_000))
        pubs.append(pub)
    bare, floored = (p.estimate(350_000, T_TEL) for p in pubs)
    assert bare is not None and floored is not None
    added = np.diag(floored.covariance_6x6) - np.diag(bare.covariance_6x6)
    np.testing.assert_allclose(added, [0.25] * 3 + [np.radians(0.1) ** 2] * 2 + [np.radians(0.4) ** 2], rtol=1e-6)
    assert floored.T_world_body.is_close(bare.T_world_body, 1e-12, 1e-12)  # the pose itself is unchanged
    t = _lose_and_reacquire(pubs[1], 350_000, T_TEL, C_TRUE)
    seed = pubs[1].reinit_seed(t, T_TEL)
    assert seed is not None and seed.sigma_translation_m >= 0.5 and seed.sigma_rotation_rad >= np.radians(0.4)
