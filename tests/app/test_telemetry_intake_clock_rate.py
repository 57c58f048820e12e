"""The telemetry intake against an autopilot whose clock runs 5 % fast (a lockstep simulator, issue 25): its
velocities are per second of its clock, the app smooths on its own clock, so they are converted by the clock
mapping's rate; unconverted, the position smoother (tau 5 s) lagged 5 % x 3 m/s x 5 s = 0.75 m."""

from __future__ import annotations

import numpy as np
import pytest

from companion.app.telemetry_intake import TelemetryIntake
from companion.core.telemetry_filter import PositionSmoother
from companion.core.telemetry_gate import TelemetryGateConfig
from companion.io.telemetry import PositionSample, TelemetryBuffer


@pytest.mark.parametrize("rate", [0.95, 1.0, 1.05])
def test_the_smoothed_position_does_not_lag_at_another_clock_rate(rate: float) -> None:
    it = TelemetryIntake(TelemetryBuffer(), PositionSmoother(), TelemetryGateConfig(), clock=lambda: 0)
    v_true = np.array([3.0, 0.0, 0.0])  # m per second of the app's clock
    for k in range(600):  # 20 s at 30 Hz
        t = 1_000_000 + k * 33_333
        p = v_true * (t - 1_000_000) * 1e-6 + np.array([0.0, 0.0, -20.0])
        ap = int((t - 1_000_000) * rate) + 5_000_000
        assert it.on_position(PositionSample(t, tuple(p), tuple(v_true / rate), ap))  # its velocity: per its second
    smoothed = it.smoother.expected_position(t)
    assert smoothed is not None
    assert np.linalg.norm(smoothed - p) < 0.05, (rate, smoothed - p)
