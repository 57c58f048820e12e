"""The emulated EKF2 vision fusion: profiles B and C, the EV bias estimator, the delayed horizon, resets."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from companion.core.frames import (
    euler_rpy_from_rotation,
    quat_wxyz_from_rotation,
    rotation_from_euler_rpy,
    rotation_from_quat_wxyz,
)
from sitl.closed_loop import fusion_for_profile
from sitl.ekf_fusion import FusionConfig, VisionFusion
from sitl.mock_autopilot import EstimateMessage, ReceivedEstimate, VehicleState

TRUTH_POS = np.array([30.0, -10.0, -50.0])
TRUTH_YAW = math.radians(40.0)


def estimate(t: int, pos: Any, yaw: float, sigma_m: float = 0.05, sigma_yaw: float = 0.01, reset: int = 0,
             frame: str = "MAV_FRAME_LOCAL_NED") -> ReceivedEstimate:
    cov = np.diag([sigma_m**2] * 3 + [1e-4, 1e-4, sigma_yaw**2])[np.triu_indices(6)]
    q = quat_wxyz_from_rotation(rotation_from_euler_rpy(0.0, 0.0, yaw))
    return ReceivedEstimate(t, EstimateMessage.VISION_POSITION_ESTIMATE, t, t, frame, tuple(pos), (0.0, 0.0, yaw),
                            tuple(q), tuple(cov), reset, 1, 195)  # type: ignore[arg-type]


def yaw_of(s: VehicleState) -> float:
    return float(euler_rpy_from_rotation(rotation_from_quat_wxyz(s.q_wxyz))[2])


def drifted() -> VehicleState:
    """The GPS/IMU solution 3 m / 2 deg off the truth."""
    return VehicleState.hover(TRUTH_POS + [3.0, -2.0, 1.0], TRUTH_YAW + math.radians(2.0))


def fly(fusion: VisionFusion, nav: VehicleState, seconds: float, t0: int = 1_000_000, reset: int = 0,
        offset: Any = (0.0, 0.0, 0.0)) -> tuple[int, VehicleState]:
    """``seconds`` of 30 Hz vision of the truth (+ ``offset``), GNSS at 5 Hz, the state sampled at 30 Hz."""
    rng = np.random.default_rng(0)
    t = t0
    out = fusion.correct(t, nav)
    for k in range(int(seconds * 30)):
        t += 33_333
        if k % 6 == 0:
            fusion.on_gps(t)
        pos = TRUTH_POS + np.asarray(offset) + rng.normal(0, 0.05, 3)
        fusion.on_estimate(estimate(t, pos, TRUTH_YAW + rng.normal(0, 0.01), reset=reset))
        out = fusion.correct(t, nav)
    return t, out


def test_profile_b_keeps_the_position_on_gnss_and_takes_the_heading() -> None:
    """Profile B: the EV bias estimator absorbs the vision-GNSS difference; EV yaw is reset onto, then fused."""
    fusion = fusion_for_profile("B")
    nav = drifted()
    t, out = fly(fusion, nav, 5.0)
    assert np.linalg.norm(out.pos_ned_m - nav.pos_ned_m) < 0.3  # PX4's position stays GNSS-anchored
    assert np.linalg.norm(fusion.ev_position_bias_m - (TRUTH_POS - nav.pos_ned_m)) < 0.3
    assert abs(math.degrees(yaw_of(out) - TRUTH_YAW)) < 0.2
    assert fusion.yaw_reset_count == 1 and fusion.position_reset_count == 0  # the yaw reset at the start
    st = fusion.stats
    assert st.position_accepted > 140 and st.position_rejected == 0 and st.yaw_rejected == 0


def test_profile_c_resets_onto_vision_and_follows_it() -> None:
    """Profile C (EKF2_GPS_CTRL 6): vision is the only horizontal position source; the height stays on GNSS."""
    fusion = fusion_for_profile("C")
    assert not fusion.config.fuse_gps and fusion.config.fuse_gps_height
    nav = drifted()
    t, out = fly(fusion, nav, 3.0)
    assert np.linalg.norm(out.pos_ned_m[:2] - TRUTH_POS[:2]) < 0.1
    assert abs(out.pos_ned_m[2] - nav.pos_ned_m[2]) < 0.3  # vertical: EV through the height bias, GNSS-anchored
    assert fusion.position_reset_count == 1 and fusion.reset_counter == 2  # the horizontal and the yaw reset
    # a reset_counter change: PX4 resets onto the new estimate (a step), no gating
    t, out = fly(fusion, nav, 1.0, t0=t, reset=1, offset=(2.0, 0.0, 0.0))
    assert out.pos_ned_m[0] == pytest.approx(TRUTH_POS[0] + 2.0, abs=0.1)
    assert fusion.stats.resets == 1 and fusion.position_reset_count == 2


def test_outliers_are_gated_and_a_new_reset_counter_is_not() -> None:
    fusion = fusion_for_profile("C")
    nav = drifted()
    t, out = fly(fusion, nav, 3.0)
    before = out.pos_ned_m.copy()
    fusion.on_estimate(estimate(t + 33_333, TRUTH_POS + [4.0, 0.0, 0.0], TRUTH_YAW))  # one bad keyframe
    out = fusion.correct(t + 400_000, nav)
    assert fusion.stats.position_rejected == 1
    assert np.linalg.norm(out.pos_ned_m - before) < 0.05


def test_estimates_are_fused_on_the_delayed_horizon_and_reach_the_output_with_its_lag() -> None:
    """EKF2_EV_DELAY 100 ms: the horizon (max of it and EKF2_GPS_DELAY 110 ms) waits; then EKF2_TAU_POS lags."""
    cfg = FusionConfig.from_px4_params({"EKF2_EV_CTRL": 11, "EKF2_GPS_CTRL": 6, "EKF2_EV_DELAY": 100.0})
    assert cfg.ev_delay_s == pytest.approx(0.1) and cfg.horizon_s == pytest.approx(0.11)
    fusion = VisionFusion(cfg)
    nav = VehicleState.hover((0.0, 0.0, -10.0))
    for k in range(40):  # 0.4 s of navigation history at 100 Hz
        fusion.correct(1_000_000 + 10_000 * k, nav)
    t = 1_390_000
    fusion.on_estimate(estimate(t, (1.0, 0.0, -10.0), 0.0))  # stamped t: fused at t - 100 ms, when the horizon
    assert fusion.correct(t + 5_000, nav).pos_ned_m[0] == pytest.approx(0.0)  # ... reaches it (t + 10 ms)
    out = fusion.correct(t + 20_000, nav)
    assert out.pos_ned_m[0] == pytest.approx(1.0, abs=1e-6)  # the start of fusion: a reset, applied at once
    fusion.on_estimate(estimate(t + 30_000, (1.5, 0.0, -10.0), 0.0, sigma_m=0.01))
    first = fusion.correct(t + 150_000, nav).pos_ned_m[0]
    later = fusion.correct(t + 1_500_000, nav).pos_ned_m[0]
    assert 1.0 < first < later - 0.1  # the output follows the state's correction with EKF2_TAU_POS


def test_heading_corrections_turn_the_motion_only_without_gnss_velocity() -> None:
    """Without GNSS velocity (EKF2_GPS_CTRL bit 2) a heading correction turns the integrated motion."""
    for gps_ctrl, moves in ((6, False), (2, True)):
        fusion = VisionFusion(FusionConfig.from_px4_params({"EKF2_EV_CTRL": 8, "EKF2_GPS_CTRL": gps_ctrl}))
        s = VehicleState.hover((0.0, 0.0, -10.0))
        t = 1_000_000
        for k in range(5):
            fusion.correct(t + 20_000 * k, s)
        fusion.on_estimate(estimate(t + 80_000, (0.0, 0.0, -10.0), math.radians(5.0)))  # yaw 5 deg
        start = None
        for k in range(5, 260):  # 5 s forward at 2 m/s north
            tk = t + 20_000 * k
            nav = VehicleState((2.0 * (tk - t) * 1e-6, 0.0, -10.0), (2.0, 0.0, 0.0), s.q_wxyz)
            out = fusion.correct(tk, nav)
            start = out.pos_ned_m - nav.pos_ned_m if start is None else start
        east = float((out.pos_ned_m - nav.pos_ned_m)[1] - start[1])
        assert (abs(east) > 0.5) == moves, (gps_ctrl, east)  # 10 m north turned by 5 deg: ~0.8 m east


def test_config_from_px4_params_and_frames() -> None:
    cfg = FusionConfig.from_px4_params({"EKF2_EV_CTRL": 9, "EKF2_EV_NOISE_MD": 1, "EKF2_EVP_GATE": 3.0})
    assert (cfg.fuse_horizontal, cfg.fuse_vertical, cfg.fuse_yaw) == (True, False, True)
    assert not cfg.use_message_covariance and cfg.ev_pos_gate_sigma == 3.0 and cfg.fuse_gps
    fusion = VisionFusion(cfg)
    fusion.on_estimate(estimate(2000, (5.0, 5.0, -10.0), 0.0, frame="MAV_FRAME_MOCAP_NED"))
    assert fusion.stats.unsupported_frame == 1  # PX4 drops MOCAP_NED odometry too


def test_an_injected_ekf_reset_steps_the_output_and_its_counter() -> None:
    fusion = fusion_for_profile("B")
    nav = VehicleState.hover((0.0, 0.0, -10.0))
    before = fusion.correct(1_000_000, nav)
    fusion.inject_reset((1.5, 0.0, 0.0), math.radians(3.0))
    after = fusion.correct(1_010_000, nav)
    assert after.pos_ned_m[0] - before.pos_ned_m[0] == pytest.approx(1.5)
    assert math.degrees(yaw_of(after) - yaw_of(before)) == pytest.approx(3.0)
    assert fusion.reset_counter == 2


def test_profile_c_starts_on_the_estimate_whatever_the_navigation_position_noise() -> None:
    """Profile C's reset at the start of fusion is taken on the horizon (110 ms back) and the position then
    carried on the navigation velocity: the navigation position's epoch-to-epoch noise between the horizon and
    now must not step the published position past the estimate (0.54 m once in the default scenario)."""
    fusion = fusion_for_profile("C")
    rng = np.random.default_rng(5)
    vel = np.array([2.0, 1.0, 0.0])

    def truth(t: int) -> np.ndarray:
        return TRUTH_POS + vel * t * 1e-6

    def nav(t: int) -> VehicleState:  # 3 m off, with 0.3 m per-axis noise on each sample, velocity exact
        p = truth(t) + np.array([3.0, -2.0, 1.0]) + np.append(rng.normal(0.0, 0.3, 2), 0.0)
        return VehicleState(p, vel, quat_wxyz_from_rotation(rotation_from_euler_rpy(0.0, 0.0, TRUTH_YAW)),
                            np.zeros(3), armed=True, in_air=True)

    worst = 0.0
    for k in range(60):  # 2 s at 30 Hz; estimates of the truth from 0.5 s on
        t = 1_000_000 + k * 33_333
        if k % 6 == 0:
            fusion.on_gps(t)
        if k >= 15:
            fusion.on_estimate(estimate(t, truth(t), TRUTH_YAW))
        out = fusion.correct(t, nav(t))
        if fusion.position_reset_count:
            worst = max(worst, float(np.linalg.norm(out.pos_ned_m[:2] - truth(t)[:2])))
    assert fusion.position_reset_count == 1
    assert worst < 0.05, worst  # on the estimate from the reset on (0.57 m when the noise was carried in)
