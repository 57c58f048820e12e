"""TelemetryBuffer interpolation, gaps, staleness and range (ClockMapper: tests/io/test_clock.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.frames import quat_angle_rad, quat_wxyz_from_rotation, rotation_from_euler_rpy
from companion.io.telemetry import (
    AttitudeSample,
    PoseStatus,
    PositionSample,
    TelemetryBuffer,
    TelemetryBufferConfig,
)


def q_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    q = quat_wxyz_from_rotation(rotation_from_euler_rpy(0.0, 0.0, yaw_rad))
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def yaw_of(T) -> float:  # type: ignore[no-untyped-def]
    return math.atan2(T.R[1, 0], T.R[0, 0])


def filled(rate_att_hz: float = 50.0, rate_pos_hz: float = 30.0, duration_s: float = 2.0,
           yaw_rate: float = 0.5, vel: tuple[float, float, float] = (2.0, -1.0, 0.5),
           config: TelemetryBufferConfig | None = None) -> TelemetryBuffer:
    """Constant yaw rate and constant velocity, starting at t = 1 s."""
    buf = TelemetryBuffer(config)
    t0 = 1_000_000
    for k in range(int(duration_s * rate_att_hz) + 1):
        t = t0 + int(k * 1e6 / rate_att_hz)
        buf.add(AttitudeSample(t, q_yaw(yaw_rate * (t - t0) * 1e-6)))
    for k in range(int(duration_s * rate_pos_hz) + 1):
        t = t0 + int(k * 1e6 / rate_pos_hz)
        dt = (t - t0) * 1e-6
        buf.add(PositionSample(t, (vel[0] * dt, vel[1] * dt, vel[2] * dt), vel))
    return buf


def test_interpolates_between_samples() -> None:
    buf = filled()
    t = 1_000_000 + 1_234_567  # between samples of both streams
    look = buf.pose_at(t)
    assert look.status is PoseStatus.OK and look.T_world_body is not None
    dt = 1.234567
    np.testing.assert_allclose(look.T_world_body.t, [2.0 * dt, -1.0 * dt, 0.5 * dt], atol=1e-9)
    assert yaw_of(look.T_world_body) == pytest.approx(0.5 * dt, abs=1e-6)
    assert look.vel_ned_m_s == pytest.approx((2.0, -1.0, 0.5))
    assert look.extrapolated_usec == 0


def test_slerp_takes_the_short_way_across_the_sign_flip() -> None:
    buf = TelemetryBuffer()
    buf.add(AttitudeSample(0 + 1, q_yaw(math.radians(179.0))))
    q = q_yaw(math.radians(-179.0))
    buf.add(AttitudeSample(20_001, (-q[0], -q[1], -q[2], -q[3])))  # same rotation, opposite sign
    buf.add(PositionSample(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    buf.add(PositionSample(20_001, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    look = buf.pose_at(10_001)
    assert look.ok and look.T_world_body is not None
    assert abs(abs(yaw_of(look.T_world_body)) - math.pi) < 1e-6  # 180 deg, not 0 deg


def test_gap_is_reported() -> None:
    buf = TelemetryBuffer(TelemetryBufferConfig(max_gap_usec=100_000))
    for t in (1_000_000, 1_020_000, 1_300_000, 1_320_000):  # 280 ms hole in attitude
        buf.add(AttitudeSample(t, q_yaw(0.0)))
    for t in range(1_000_000, 1_330_000, 10_000):
        buf.add(PositionSample(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert buf.pose_at(1_010_000).status is PoseStatus.OK
    gap = buf.pose_at(1_150_000)
    assert gap.status is PoseStatus.GAP and gap.T_world_body is None
    assert "attitude" in gap.detail


def test_extrapolates_within_margin_and_refuses_beyond() -> None:
    buf = filled(config=TelemetryBufferConfig(max_extrapolation_usec=50_000))
    last = buf.latest_time_usec()
    assert last == 3_000_000
    near = buf.pose_at(last + 30_000)
    assert near.status is PoseStatus.OK and near.T_world_body is not None
    assert near.extrapolated_usec == 30_000
    dt = 2.03
    np.testing.assert_allclose(near.T_world_body.t, [2.0 * dt, -1.0 * dt, 0.5 * dt], atol=1e-6)
    assert yaw_of(near.T_world_body) == pytest.approx(0.5 * dt, abs=1e-4)  # constant-rate extrapolation
    stale = buf.pose_at(last + 80_000)
    assert stale.status is PoseStatus.STALE and stale.T_world_body is None


def test_no_data_and_out_of_range() -> None:
    buf = TelemetryBuffer(TelemetryBufferConfig(capacity=10))
    assert buf.pose_at(5).status is PoseStatus.NO_DATA
    buf.add(AttitudeSample(1_000_000, q_yaw(0.0)))
    look = buf.pose_at(1_000_000)
    assert look.status is PoseStatus.NO_DATA and "position" in look.detail
    for k in range(30):  # capacity 10: the oldest 20 fall out
        buf.add(AttitudeSample(1_000_000 + k * 10_000, q_yaw(0.0)))
        buf.add(PositionSample(1_000_000 + k * 10_000, (float(k), 0.0, 0.0), (1.0, 0.0, 0.0)))
    assert buf.pose_at(1_050_000).status is PoseStatus.OUT_OF_RANGE
    ok = buf.pose_at(1_255_000)
    assert ok.ok and ok.T_world_body is not None
    assert ok.T_world_body.t[0] == pytest.approx(25.5)


def test_non_finite_and_out_of_order_samples_are_dropped() -> None:
    buf = filled(duration_s=0.2)
    n_rej = buf.rejected
    assert not buf.add_attitude(AttitudeSample(1_500_000, (math.nan, 0.0, 0.0, 1.0)))
    assert not buf.add_position(PositionSample(1_500_000, (math.inf, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert not buf.add_attitude(AttitudeSample(1_000_000 + 1000, q_yaw(3.0)))  # older than newest
    assert buf.rejected == n_rej + 3
    look = buf.pose_at(1_100_000)
    assert look.ok and look.T_world_body is not None
    assert np.all(np.isfinite(look.T_world_body.t))
    # a position with unknown velocity is kept for interpolation but cannot be extrapolated
    buf.add(PositionSample(1_300_000, (1.0, 1.0, 1.0), (math.nan, math.nan, math.nan)))
    buf.add(AttitudeSample(1_300_000, q_yaw(0.0)))
    assert buf.pose_at(1_300_000).ok
    assert buf.pose_at(1_310_000).status is PoseStatus.STALE


def test_ring_keeps_the_newest_samples_over_many_wraps() -> None:
    buf = TelemetryBuffer(TelemetryBufferConfig(capacity=64))
    for k in range(1000):
        t = 1_000_000 + 10_000 * k
        buf.add(AttitudeSample(t, q_yaw(0.001 * k)))
        buf.add(PositionSample(t, (float(k), 0.0, 0.0), (100.0, 0.0, 0.0)))
    t_last = 1_000_000 + 10_000 * 999
    assert buf.pose_at(t_last - 64 * 10_000).status is PoseStatus.OUT_OF_RANGE
    look = buf.pose_at(t_last - 5_000)
    assert look.ok and look.T_world_body is not None
    assert look.T_world_body.t[0] == pytest.approx(998.5)
    assert quat_angle_rad(look.T_world_body.q_wxyz, q_yaw(0.001 * 998.5)) < 1e-6
