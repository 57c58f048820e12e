"""The fusion-independent anchor: the autopilot's fused offset and heading are taken out of its telemetry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.frames import euler_rpy_from_rotation, quat_wxyz_from_rotation, rotation_from_euler_rpy
from companion.core.frames import rotation_from_quat_wxyz as rot
from companion.core.gnss_anchor import AnchorConfig, GnssAnchor
from companion.errors import ValidationError


def yaw(q: np.ndarray) -> float:
    return float(euler_rpy_from_rotation(rot(q))[2])


def q_of(yaw_rad: float, roll_rad: float = 0.05) -> np.ndarray:
    return quat_wxyz_from_rotation(rotation_from_euler_rpy(roll_rad, 0.02, yaw_rad))


def nav_pos(t: float) -> np.ndarray:
    """The vehicle flies north-east at 2 m/s (this is also what GNSS reports, noise aside)."""
    return np.array([2.0 * t, 1.0 * t, -30.0])


def test_position_offset_fused_after_the_start_is_removed_and_the_one_before_kept() -> None:
    a = GnssAnchor(AnchorConfig(reference_s=10.0))
    vel = np.array([2.0, 1.0, 0.0])
    origin_offset = np.array([1.0, -0.5, 0.2])  # EKF origin vs home, lever arm: there before any fusion
    fused = np.zeros(3)
    out = []
    for k in range(300):  # 10 s at 30 Hz, GNSS at 5 Hz
        t = k / 30.0
        t_usec = int(t * 1e6)
        if k == 90:
            a.start()  # the first estimate goes out at 3 s
        if k > 90:
            fused = np.minimum(fused + 0.02, 1.5)  # the autopilot then moves onto the app's correction
        p_ap = nav_pos(t) + origin_offset + fused
        out.append(a.position(t_usec, p_ap, vel) - (nav_pos(t) + origin_offset))
        if k % 6 == 0:
            a.gnss(t_usec, nav_pos(t))
    out_a = np.array(out)
    assert np.allclose(out_a[:90], 0.0)  # before the start: the autopilot's position as it is
    # after: what it fused is gone, except for what it fused since the last fix (6 ticks x 0.035 m)
    assert np.max(np.linalg.norm(out_a[91:], axis=1)) < 0.21
    assert a.state.fixes == 50 and a.started
    assert np.allclose(a.state.offset_ned_m, fused, atol=0.13)


def test_by_default_the_position_is_anchored_on_gnss_absolutely() -> None:
    """Profile C before the first estimate: the autopilot's position has drifted on GNSS velocity alone; from the
    first estimate on the app's telemetry is on GNSS, not on the drifted position."""
    a = GnssAnchor()
    vel = np.array([2.0, 1.0, 0.0])
    drift = np.array([3.0, -2.0, 0.0])
    a.position(0, nav_pos(0.0) + drift, vel)
    a.gnss(0, nav_pos(0.0))
    assert np.allclose(a.position(1000, nav_pos(0.001) + drift, vel), nav_pos(0.001) + drift)  # not yet sending
    a.start()
    assert np.allclose(a.position(2000, nav_pos(0.002) + drift, vel), nav_pos(0.002), atol=1e-3)


def test_heading_the_autopilot_fused_is_removed_with_the_gyro() -> None:
    a = GnssAnchor()
    rate = math.radians(6.0)  # a steady turn
    out = []
    for k in range(500):  # 10 s at 50 Hz
        t = k / 50.0
        t_usec = int(t * 1e6)
        if k == 50:
            a.start()
        fused = 0.0 if k <= 50 else math.radians(min(3.0, 0.05 * (k - 50)))  # the autopilot takes the app's yaw
        true_yaw = 0.3 + rate * t
        roll = 0.05
        # FRD body rates of a level-ish turn: the heading rate seen through the roll
        a.gyro(t_usec, np.array([0.0, rate * math.sin(roll), rate * math.cos(roll)]))
        q = a.attitude(t_usec, q_of(true_yaw + fused, roll))
        out.append(math.degrees(yaw(q) - true_yaw))
        # roll and pitch are the autopilot's
        assert float(euler_rpy_from_rotation(rot(q))[0]) == pytest.approx(roll, abs=1e-6)
    assert max(abs(e) for e in out) < 0.05
    assert math.degrees(a.state.heading_offset_rad) == pytest.approx(3.0, abs=0.05)


def test_an_ekf_reset_is_not_taken_for_motion() -> None:
    a = GnssAnchor()
    vel = np.array([2.0, 1.0, 0.0])
    a.position(0, nav_pos(0.0), vel)
    a.gnss(0, nav_pos(0.0))
    a.start()
    a.reset_counter(0, 7)
    step = np.array([0.0, 2.5, 0.0])
    out = []
    for k in range(1, 6):  # no GNSS fix in between: the counter tells
        t = k / 30.0
        if k == 3:
            a.reset_counter(int(t * 1e6) - 1000, 8)
        p_ap = nav_pos(t) + (step if k >= 3 else 0.0)
        out.append(a.position(int(t * 1e6), p_ap, vel) - nav_pos(t))
    assert np.max(np.abs(np.array(out))) < 1e-4 and a.state.resets == 1


def test_switched_off_it_passes_the_telemetry_through() -> None:
    a = GnssAnchor(AnchorConfig(position="autopilot", heading="autopilot"))
    a.position(0, np.zeros(3), np.zeros(3))
    a.gnss(0, np.array([5.0, 0.0, 0.0]))
    a.start()
    assert np.allclose(a.position(10_000, np.ones(3), np.zeros(3)), 1.0)
    assert np.allclose(a.attitude(10_000, q_of(0.4)), q_of(0.4))
    with pytest.raises(ValidationError, match="anchor.position"):
        AnchorConfig(position="raw")
    with pytest.raises(ValidationError, match="reference_s"):
        AnchorConfig(reference_s=-1.0)


def test_an_ekf_reset_whose_counter_comes_after_the_step_is_not_taken_for_motion() -> None:
    """ODOMETRY (the counter) and LOCAL_POSITION_NED (the step) are separate streams: the stepped positions may
    be in before the new counter. The step is found among them; the positions after the counter are right."""
    a = GnssAnchor()
    vel = np.array([2.0, 1.0, 0.0])
    a.position(0, nav_pos(0.0), vel)
    a.gnss(0, nav_pos(0.0))
    a.start()
    a.reset_counter(0, 7)
    step = np.array([1.5, -0.8, 0.0])
    out = []
    for k in range(1, 12):
        t = k / 30.0
        if k == 6:  # two stepped positions (k = 4, 5) arrived before it
            a.reset_counter(int(t * 1e6) - 1000, 8)
        p_ap = nav_pos(t) + (step if k >= 4 else 0.0)
        out.append(a.position(int(t * 1e6), p_ap, vel) - nav_pos(t))
    err = np.linalg.norm(np.array(out), axis=1)
    assert np.max(err[5:]) < 1e-4  # from the counter on
    assert np.max(err[3:5]) == pytest.approx(np.linalg.norm(step))  # before it, the step was not known yet
    assert a.state.resets == 1


def test_a_reset_counter_without_a_step_adds_nothing() -> None:
    a = GnssAnchor()
    vel = np.array([2.0, 1.0, 0.0])
    for k in range(12):
        t = k / 30.0
        if k == 0:
            a.gnss(0, nav_pos(0.0))
            a.start()
            a.reset_counter(0, 1)
        if k == 6:
            a.reset_counter(int(t * 1e6), 2)  # a yaw reset: the position does not step
        assert np.linalg.norm(a.position(int(t * 1e6), nav_pos(t), vel) - nav_pos(t)) < 1e-4
        if k == 0:
            a.gnss(0, nav_pos(0.0))


def _gnss_flight(jump: np.ndarray, jump_from_s: float, jump_to_s: float, seconds: float = 20.0,
                 noise_m: float = 0.03, cfg: AnchorConfig | None = None) -> tuple[GnssAnchor, np.ndarray, np.ndarray]:
    """30 Hz positions, 5 Hz GNSS with ``noise_m`` epoch noise per axis and a ``jump`` of its solution between
    ``jump_from_s`` and ``jump_to_s``; the autopilot's position is the truth here. Returns the anchor, the
    times (s) and the anchored position's error (m)."""
    rng = np.random.default_rng(3)
    a = GnssAnchor(cfg)
    vel = np.array([2.0, 1.0, 0.0])
    ts, err = [], []
    for k in range(int(seconds * 30)):
        t = k / 30.0
        t_usec = int(t * 1e6)
        if k == 30:
            a.start()
        out = a.position(t_usec, nav_pos(t), vel)
        ts.append(t)
        err.append(float(np.linalg.norm(out - nav_pos(t))))
        if k % 6 == 0:
            j = jump if jump_from_s <= t < jump_to_s else 0.0
            a.gnss(t_usec, nav_pos(t) + j + noise_m * rng.standard_normal(3))
    return a, np.array(ts), np.array(err)


@pytest.mark.parametrize("size_m", [0.5, 3.0])
def test_a_short_gnss_jump_is_held_out_not_taken_as_motion(size_m: float) -> None:
    jump = size_m * np.array([0.6, 0.8, 0.0])
    a, ts, err = _gnss_flight(jump, 6.0, 9.0)  # a 3 s multipath step
    assert np.max(err[ts > 1.5]) < 0.2  # receiver noise only: the jump never reached the anchored position
    assert a.state.gnss_held >= 14 and a.state.gnss_steps == 0 and a.state.resets == 0
    assert a.state.held_m == 0.0  # back on the offset kept


def test_a_lasting_gnss_jump_is_taken_as_one_step_after_the_confirmation_time() -> None:
    jump = np.array([0.0, 2.0, 0.0])
    a, ts, err = _gnss_flight(jump, 6.0, 1e9)
    held = (ts > 6.0) & (ts < 6.0 + 4.9)
    assert np.max(err[held]) < 0.2  # held during the confirmation time
    assert np.all(np.abs(err[ts > 11.5] - 2.0) < 0.2)  # then GNSS's new level, as one step
    assert a.state.gnss_steps == 1 and a.state.resets == 1


def test_without_the_gate_a_gnss_jump_goes_straight_through() -> None:
    _, ts, err = _gnss_flight(np.array([0.0, 2.0, 0.0]), 6.0, 9.0, cfg=AnchorConfig(gnss_gate_m=0.0))
    assert np.max(err[(ts > 6.2) & (ts < 9.0)]) > 1.8


def test_noisy_fixes_are_not_held_for_their_noise() -> None:
    """A receiver with 0.5 m of epoch-to-epoch noise per axis: the gate widens with the innovations' scale."""
    a, _, _ = _gnss_flight(np.zeros(3), 0.0, 0.0, seconds=60.0, noise_m=0.5)
    assert a.state.gnss_held <= 0.02 * a.state.fixes and a.state.gnss_steps == 0


def test_what_the_autopilot_fuses_is_not_mistaken_for_a_gnss_jump() -> None:
    """Profile C: the autopilot's position moves onto the app's estimate (1.5 m within 0.3 s) while its velocity,
    GNSS's and the IMU's, does not: the gate, on the velocity, holds no fix, and the correction is removed."""
    rng = np.random.default_rng(5)
    a = GnssAnchor()
    vel = np.array([2.0, 1.0, 0.0])
    err = []
    for k in range(600):
        t = k / 30.0
        if k == 30:
            a.start()
        fused = np.array([1.5, 0.0, 0.0]) * min(1.0, max(0.0, (t - 8.0) / 0.3))
        out = a.position(int(t * 1e6), nav_pos(t) + fused, vel)
        err.append(float(np.linalg.norm(out - nav_pos(t))))
        if k % 6 == 0:
            a.gnss(int(t * 1e6), nav_pos(t) + 0.03 * rng.standard_normal(3))
    e = np.array(err)
    assert a.state.gnss_held == 0
    assert np.max(e[270:]) < 0.15  # from the fix after the move on (9 s): the fused 1.5 m is gone


def test_a_gnss_jump_the_autopilot_follows_is_not_held() -> None:
    """Profile B: EKF2 fuses GNSS lon/lat, so a fast move of the GNSS solution (2.4 m within 0.2 s, as the
    default scenario's benign errors have one) moves the autopilot's position too, while its velocity does
    not show it. The anchor then follows the autopilot, as without it: holding the fix dead-reckoned from a
    position both had left (2.6 m off once)."""
    rng = np.random.default_rng(3)
    a = GnssAnchor()
    vel = np.array([2.0, 1.0, 0.0])
    worst = 0.0
    for k in range(600):
        t = k / 30.0
        t_usec = int(t * 1e6)
        if k == 30:
            a.start()
        jump = np.array([2.4, 0.0, 0.0]) if 10.0 <= t < 10.4 else np.zeros(3)
        gnss_err = jump + 0.03 * rng.standard_normal(3)
        ap = nav_pos(t) + jump  # the autopilot moves with the fix it fused (a little behind: within 0.05 m)
        out = a.position(t_usec, ap, vel)
        worst = max(worst, float(np.linalg.norm(out - ap)))
        if k % 6 == 0:
            a.gnss(t_usec, nav_pos(t) + gnss_err)
    assert a.state.gnss_held == 0
    assert worst < 0.15  # the anchored position stays on the autopilot's (2.4 m off it when the fix was held)
