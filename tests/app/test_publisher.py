"""EstimatePublisher: carry-forward with telemetry motion, covariance, gating, sending rules."""

from __future__ import annotations

import numpy as np

from companion.app.pipeline import KeyframeOutput, KeyframeTimings
from companion.app.publisher import EstimatePublisher, correction_from_keyframe
from companion.core.correction_filter import CorrectionFilterConfig, pose_from_xi
from companion.core.frames import Pose, so3_exp
from companion.core.health import HealthConfig, HealthInputs, HealthState, KeyframeHealth
from companion.core.search import Correspondences

T_TEL = Pose(so3_exp([0.02, -0.01, 1.2]), [30.0, -12.0, -45.0])
#: the truth is 1.5 m north and 0.8 deg of heading away from the telemetry
C_TRUE = Pose(so3_exp([0.0, 0.0, np.radians(0.8)]), [1.5, 0.0, 0.0])
COV = np.diag([0.05**2] * 3 + [np.radians(0.2) ** 2] * 3)


def _kf(i: int, t_usec: int, T_tel: Pose, reinit: bool = False) -> KeyframeOutput:
    empty = np.zeros((7, 2, 2), np.float32)
    return KeyframeOutput(
        i,
        t_usec,
        i,
        T_tel,
        T_tel,
        C_TRUE @ T_tel,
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
    pub = EstimatePublisher(CorrectionFilterConfig(), HealthConfig())
    for i in range(3):
        t = 100_000 * (i + 1)
        pub.on_keyframe(_kf(i, t, T_TEL), _inputs(t))
    assert pub.health.state is HealthState.TRACKING
    return pub


def test_correction_from_keyframe_recovers_the_correction():
    xi, cov = correction_from_keyframe(C_TRUE @ T_TEL, COV, T_TEL)
    assert pose_from_xi(xi).is_close(C_TRUE, 1e-9, 1e-9)
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_nothing_is_sent_before_tracking():
    pub = EstimatePublisher(CorrectionFilterConfig(), HealthConfig())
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
    assert est.T_world_body.is_close(C_TRUE @ moved, 1e-3, 1e-4)
    assert est.reset_counter == 0
    cov = est.covariance_6x6
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert len(est.covariance_urt21()) == 21
    # position sigma near the keyframes' 5 cm (plus a little random walk); heading sigma near 0.2 deg
    assert 0.01 < np.sqrt(cov[0, 0]) < 0.2 and np.degrees(np.sqrt(cov[5, 5])) < 1.0


def test_one_bad_keyframe_cannot_make_the_published_pose_jump():
    pub = _tracking_publisher()
    bad = _kf(3, 400_000, T_TEL)
    bad = KeyframeOutput(**{**bad.__dict__, "T_world_body": Pose(C_TRUE.R, C_TRUE.t + [4.0, 0, 0]) @ T_TEL})
    verdict = pub.on_keyframe(bad, _inputs(400_000))
    assert not verdict.gate.accepted
    est = pub.estimate(400_000, T_TEL)
    assert est is not None and np.linalg.norm(est.T_world_body.t - (C_TRUE @ T_TEL).t) < 0.05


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
    assert est is None or np.linalg.norm(est.T_world_body.t - (C_TRUE @ T_TEL).t) < 0.05
    assert pub.implausible == 10


def test_keyframe_that_does_not_fit_the_model_is_refused():
    pub = _tracking_publisher()
    poor = KeyframeOutput(**{**_kf(3, 400_000, T_TEL).__dict__, "fit_rms_px": 6.0})
    verdict = pub.on_keyframe(poor, _inputs(400_000))
    assert not verdict.gate.accepted
    assert not pub.health.keyframe_is_good(KeyframeHealth(6, 40, 0.01, True, 6.0))
