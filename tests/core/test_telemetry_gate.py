"""The telemetry gate: wild, non-finite and bursts of samples are refused; fast flight passes; steps re-anchor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.frames import quat_wxyz_from_rotation, rotation_from_euler_rpy
from companion.core.telemetry_gate import DoubtLevel, TelemetryDoubt, TelemetryGate, TelemetryGateConfig
from companion.errors import ValidationError


def q_rpy(r: float, p: float, y: float) -> tuple[float, ...]:
    return tuple(float(x) for x in quat_wxyz_from_rotation(rotation_from_euler_rpy(r, p, y)))


def manoeuvre(t_s: float) -> tuple[np.ndarray, np.ndarray, tuple[float, ...]]:
    """A hard but flyable manoeuvre: accelerates at 1.5 g to 18 m/s, rolls at +-170 deg/s, yaws at 180 deg/s."""
    a = 1.5 * 9.81
    t_acc = 18.0 / a
    if t_s < t_acc:
        x, vx = 0.5 * a * t_s**2, a * t_s
    else:
        x, vx = 0.5 * a * t_acc**2 + 18.0 * (t_s - t_acc), 18.0
    p = np.array([x, 0.3 * math.sin(2.0 * t_s), -30.0])
    v = np.array([vx, 0.6 * math.cos(2.0 * t_s), 0.0])
    roll = math.radians(45.0) * math.sin(math.radians(170.0) / math.radians(45.0) * t_s)  # peak 170 deg/s
    return p, v, q_rpy(roll, 0.1, math.radians(180.0) * t_s)


def test_a_fast_genuine_manoeuvre_passes_with_jittered_stamps() -> None:
    gate = TelemetryGate()
    rng = np.random.default_rng(3)
    for k in range(300):  # 6 s at 50 Hz, stamps jittered by +-3 ms (arrival stamping)
        t_s = k / 50.0
        t_usec = int(t_s * 1e6 + rng.uniform(-3000, 3000))
        p, v, q = manoeuvre(t_s)
        noisy_p = p + rng.normal(0.0, 0.3, 3)  # GPS-like position noise on top
        assert gate.check_position(t_usec, noisy_p, v + rng.normal(0.0, 0.05, 3)).accepted, k
        assert gate.check_attitude(t_usec, q).accepted, k
    assert gate.rejected == {}


def test_one_wild_sample_is_refused_and_its_neighbours_pass() -> None:
    gate = TelemetryGate()
    doubt = TelemetryDoubt()
    verdicts = []
    for k in range(90):
        t = k * 33_333
        if k == 40:
            v = gate.check_position(t, (955.0, 0.0, -30.0), (-1403.0, 0.0, 0.0))  # the junk sample of issue 20
        else:
            v = gate.check_position(t, (2.0 * k / 30.0, 0.0, -30.0), (2.0, 0.0, 0.0))
        if not v.accepted:
            doubt.reject(t, v)
        verdicts.append(v)
    assert [k for k, v in enumerate(verdicts) if not v.accepted] == [40]
    assert verdicts[40].field == "LOCAL_POSITION_NED.vx/vy/vz" and "speed" in verdicts[40].reason
    # a junk sample with a believable velocity is caught by its position instead
    bad = gate.check_position(90 * 33_333, (50.0, 0.0, -30.0), (2.0, 0.0, 0.0))
    assert not bad.accepted and bad.field == "LOCAL_POSITION_NED.x/y/z"
    # one rejection: doubtful (inflated) but still sending, for doubt_window_s
    st = doubt.state(90 * 33_333)
    assert st.level is DoubtLevel.DOUBTFUL and st.send_allowed and st.recent_rejections == 1
    assert doubt.state(40 * 33_333 + 5_100_000).level is DoubtLevel.TRUSTED
    infl = doubt.inflation_6x6()
    assert infl[0, 0] == pytest.approx(2.5**2) and infl[5, 5] == pytest.approx(math.radians(5.0) ** 2)


def test_nan_and_inf_are_refused_naming_the_field() -> None:
    gate = TelemetryGate()
    assert gate.check_position(0, (0.0, 0.0, -10.0), (0.0, 0.0, 0.0)).accepted
    v = gate.check_position(33_000, (0.0, math.nan, -10.0), (0.0, 0.0, 0.0))
    assert not v.accepted and v.field == "LOCAL_POSITION_NED.y"
    v = gate.check_position(66_000, (0.0, 0.0, -10.0), (0.0, 0.0, math.inf))
    assert not v.accepted and v.field == "LOCAL_POSITION_NED.vz"
    assert gate.check_attitude(0, (1.0, 0.0, 0.0, 0.0)).accepted
    v = gate.check_attitude(20_000, (math.nan, 0.0, 0.0, 1.0))
    assert not v.accepted and v.field == "ATTITUDE_QUATERNION.q1"
    v = gate.check_attitude(40_000, (0.7, 0.0, 0.0, 0.0))
    assert not v.accepted and "norm" in v.reason
    assert gate.check_attitude(60_000, (1.0, 0.0, 0.0, 0.0)).accepted  # the stream goes on
    assert gate.rejected == {"LOCAL_POSITION_NED.y": 1, "LOCAL_POSITION_NED.vz": 1, "ATTITUDE_QUATERNION.q1": 1,
                             "ATTITUDE_QUATERNION.q": 1}


def test_a_burst_of_junk_stops_the_sending_and_it_resumes_after_a_quiet_second() -> None:
    gate = TelemetryGate()
    doubt = TelemetryDoubt()
    rng = np.random.default_rng(7)
    t = 0
    levels: list[DoubtLevel] = []
    for k in range(120):  # 4 s at 30 Hz, junk from 3 s to 4 s interleaved with the real samples
        t = k * 33_333
        p, v = np.array([1.0 * k / 30.0, 0.0, -20.0]), np.array([1.0, 0.0, 0.0])
        if 90 <= k < 120 and k % 2 == 0:
            p, v = rng.uniform(-500, 500, 3), rng.uniform(-10, 10, 3)  # believable speeds, wild positions
        verdict = gate.check_position(t, p, v)
        if 90 <= k < 120 and k % 2 == 0:
            assert not verdict.accepted
        else:
            assert verdict.accepted, k
        if not verdict.accepted:
            doubt.reject(t, verdict)
        levels.append(doubt.state(t).level)
    assert set(levels[:90]) == {DoubtLevel.TRUSTED} and DoubtLevel.STOPPED in levels[90:]
    assert not gate.reanchored  # random junk never agrees with itself
    # stopped until 1 s without a rejection (the last at k=118, 3.93 s), then doubtful until 5 s, then trusted
    last = 118 * 33_333
    assert doubt.state(last + 900_000).level is DoubtLevel.STOPPED
    assert doubt.state(last + 1_100_000).level is DoubtLevel.DOUBTFUL
    assert doubt.state(last + 5_100_000).level is DoubtLevel.TRUSTED


def test_a_real_step_of_the_autopilot_estimate_reanchors_after_a_second() -> None:
    gate = TelemetryGate()
    out = []
    for k in range(120):  # 30 Hz; at k=30 the autopilot's position steps by 8 m (an EKF reset) and stays there
        p = np.array([0.5 * k / 30.0 + (8.0 if k >= 30 else 0.0), 0.0, -20.0])
        out.append(gate.check_position(k * 33_333, p, (0.5, 0.0, 0.0)))
    rejected = [k for k, v in enumerate(out) if not v.accepted]
    assert rejected == list(range(30, 61))  # one second of samples (30 periods of 33.333 ms are 1 us short)
    assert out[61].accepted and out[61].reanchored and gate.reanchored == 1
    assert all(v.accepted and not v.reanchored for v in out[62:])
    # attitude: a yaw realignment of 40 deg likewise
    for k in range(150):
        yaw = 0.1 * k / 50.0 + (math.radians(40.0) if k >= 50 else 0.0)
        v = gate.check_attitude(k * 20_000, q_rpy(0.0, 0.0, yaw))
        assert v.accepted == (k < 50 or k >= 100), k  # rejected for 1 s (50 samples), then re-anchored
    assert gate.reanchored == 2


def test_a_flip_is_refused_and_config_is_validated() -> None:
    gate = TelemetryGate()
    assert gate.check_attitude(0, q_rpy(0.0, 0.0, 0.0)).accepted
    v = gate.check_attitude(20_000, q_rpy(math.pi, 0.0, 0.0))  # 180 deg in 20 ms
    assert not v.accepted and "roll/pitch" in v.reason
    v = gate.check_attitude(40_000, q_rpy(0.0, 0.0, math.radians(30.0)))  # 30 deg of yaw in 40 ms
    assert not v.accepted and "yaw" in v.reason
    fresh = TelemetryGate()  # rolling and pitching at 200 deg/s together (each axis within MC_*RATE_MAX) passes
    for k in range(10):
        a = math.radians(200.0) * k / 50.0
        assert fresh.check_attitude(k * 20_000, q_rpy(a, a, 0.0)).accepted, k
    with pytest.raises(ValidationError, match="max_speed_m_s"):
        TelemetryGateConfig(max_speed_m_s=0.0)
    with pytest.raises(ValidationError, match="resume_after_s"):
        TelemetryGateConfig(resume_after_s=6.0)


def test_stamps_that_jump_against_the_autopilots_clock_are_refused_then_reanchored() -> None:
    gate = TelemetryGate()
    out = []
    for k in range(90):  # 2.4 m/s; the app's stamps jump 1.9 s ahead at k=15 (a mapping reset), the autopilot's do not
        t_app = k * 33_333 + (1_900_000 if k >= 15 else 0) + (k % 3) * 2_000  # and a few ms of jitter throughout
        out.append(gate.check_position(t_app, (2.4 * k / 30.0, 0.0, -20.0), (2.4, 0.0, 0.0), autopilot_usec=k * 33_333))
    assert all(v.accepted for v in out[:15])
    assert not out[15].accepted and out[15].field == "LOCAL_POSITION_NED.time_boot_ms" and "+1896 ms" in out[15].reason
    first = next(k for k in range(15, 90) if out[k].accepted)  # the new mapping holds: a new reference after 1 s
    assert out[first].reanchored and 44 <= first <= 47 and all(v.accepted for v in out[first:])


def test_the_smaller_of_the_two_clocks_intervals_bounds_the_motion() -> None:
    gate = TelemetryGate()
    for k in range(30):
        v = gate.check_position(k * 33_333, (2.4 * k / 30.0, 0.0, -20.0), (2.4, 0.0, 0.0), autopilot_usec=k * 33_333)
        assert v.accepted, k
    # a forged autopilot stamp an hour ahead does not widen the limits: 50 m off in 33 ms is still refused
    v = gate.check_position(31 * 33_333, (52.0, 0.0, -20.0), (2.4, 0.0, 0.0), autopilot_usec=3_600_000_000)
    assert not v.accepted and v.field == "LOCAL_POSITION_NED.time_boot_ms"
    assert gate.check_attitude(0, q_rpy(0.0, 0.0, 0.0), autopilot_usec=0).accepted
    v = gate.check_attitude(20_000, q_rpy(0.0, 0.0, 2.0), autopilot_usec=3_600_000_000)  # 115 deg of yaw
    assert not v.accepted
