"""estimate_to_send: the one publish-tick decision ``companion run`` and the offline flights share
(companion.app.runner, sitl.offline.tick_estimate): the publisher's estimate, held by the guard or a stale frame,
else sent with the guard's covariance inflation."""

from __future__ import annotations

import numpy as np

from companion.app.publisher import EstimatePublisher
from companion.app.runner import estimate_to_send
from companion.app.telemetry_intake import SendDecision
from companion.core.correction_filter import CorrectionFilterConfig
from companion.core.health import HealthConfig
from tests.app.test_publisher import T_TEL, _tracking_publisher

T_USEC = 400_000


def test_no_estimate_before_a_lock_is_suppressed_not_held() -> None:
    unlocked = EstimatePublisher(CorrectionFilterConfig(), HealthConfig())
    tick = estimate_to_send(unlocked, SendDecision(False, "doubted telemetry"), T_USEC, T_TEL)
    assert tick.estimate is None and tick.suppressed and tick.held is None


def test_the_guard_holds_first_then_the_frame() -> None:
    pub = _tracking_publisher()
    held = estimate_to_send(pub, SendDecision(False, "stale telemetry 0.6 s"), T_USEC, T_TEL, frame_current=False)
    assert held.estimate is None and not held.suppressed and held.held == "stale"
    origin = estimate_to_send(pub, SendDecision(True), T_USEC, T_TEL, frame_current=False)
    assert origin.estimate is None and origin.held == "origin"


def test_the_guards_inflation_is_added_to_the_publishers_covariance() -> None:
    pub = _tracking_publisher()
    plain = estimate_to_send(pub, SendDecision(True), T_USEC, T_TEL)
    assert plain.estimate is not None and not plain.inflated and plain.held is None
    extra = np.diag([0.5**2] * 3 + [np.radians(1.0) ** 2] * 3)
    inflated = estimate_to_send(pub, SendDecision(True, "doubted", extra), T_USEC, T_TEL)
    assert inflated.estimate is not None and inflated.inflated
    np.testing.assert_allclose(inflated.estimate.covariance_6x6, plain.estimate.covariance_6x6 + extra)
    np.testing.assert_allclose(inflated.estimate.T_world_body.t, plain.estimate.T_world_body.t)
