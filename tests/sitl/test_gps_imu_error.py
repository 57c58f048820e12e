"""GPS/IMU error model: progressive drift, white noise sizes, determinism, purity in time."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.frames import euler_rpy_from_rotation, quat_angle_rad, rotation_from_quat_wxyz
from companion.errors import ValidationError
from sitl.flight import Trajectory
from sitl.gps_imu_error import ErrorConfig, ErrorModel
from sitl.scenario import load_scenario


@pytest.fixture(scope="module")
def default_flight() -> tuple[Trajectory, ErrorModel]:
    sc = load_scenario("onshore_default")
    return sc.trajectory(), sc.error_model()


def _yaw(q: np.ndarray) -> np.ndarray:
    return np.array([euler_rpy_from_rotation(rotation_from_quat_wxyz(x))[2] for x in q])


def test_default_scenario_error_grows_to_2m_and_2deg(default_flight: tuple[Trajectory, ErrorModel]) -> None:
    traj, em = default_flight
    ts = np.arange(0, traj.duration_usec + 1, 20_000)
    gt = traj.sample(ts)
    tel = em.corrupt_samples(gt)
    err = np.linalg.norm(tel.pos_ned_m - gt.pos_ned_m, axis=1)
    dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (_yaw(tel.q_wxyz) - _yaw(gt.q_wxyz))))))
    n = len(ts)
    # small at the start, >= 2 m / 2 deg at the end (average over the last 2 s, so noise cannot decide it)
    assert err[: n // 20].mean() < 1.0 and dyaw[: n // 20].max() < 0.3
    assert err[-100:].mean() >= 2.0
    assert dyaw[-100:].mean() >= 2.0
    drift = em.errors_at(ts).drift_ned_m
    assert np.linalg.norm(drift[-1]) >= 2.0
    # growth is progressive: the drift in the second half is larger than in the first
    dn = np.linalg.norm(drift, axis=1)
    assert dn[n // 2 :].mean() > 2.0 * dn[: n // 2].mean()
    # white GPS noise on top: 0.3-0.5 m per axis
    white = tel.pos_ned_m - gt.pos_ned_m - drift
    assert 0.3 <= float(np.std(white[:, 0])) <= 0.5 and 0.3 <= float(np.std(white[:, 1])) <= 0.5


def test_attitude_error_is_slow_not_noisy(default_flight: tuple[Trajectory, ErrorModel]) -> None:
    traj, em = default_flight
    ts = np.arange(0, traj.duration_usec, 20_000)
    gt, tel = traj.sample(ts), em.corrupt_samples(traj.sample(ts))
    err = np.array([quat_angle_rad(a, b) for a, b in zip(gt.q_wxyz, tel.q_wxyz, strict=True)])
    assert np.degrees(np.abs(np.diff(err))).max() < 0.1  # no jumps between 50 Hz samples
    # the IMU noise is there (body rates and specific force), small
    d_gyro = tel.ang_vel_frd_rad_s - gt.ang_vel_frd_rad_s
    assert 0.001 < float(np.std(d_gyro)) < 0.01
    assert 0.01 < float(np.std(tel.accel_frd_m_s2 - gt.accel_frd_m_s2)) < 0.1


def test_velocity_error_matches_the_drift_rate(default_flight: tuple[Trajectory, ErrorModel]) -> None:
    traj, em = default_flight
    ts = np.arange(0, traj.duration_usec, 100_000)
    gt, tel = traj.sample(ts), em.corrupt_samples(traj.sample(ts))
    rate = np.gradient(em.errors_at(ts).drift_ned_m, 0.1, axis=0)
    resid = tel.vel_ned_m_s - gt.vel_ned_m_s - rate
    assert float(np.std(resid)) < 0.08  # only the 0.05 m/s velocity noise is left


def test_deterministic_and_pure_in_time(default_flight: tuple[Trajectory, ErrorModel]) -> None:
    traj, _ = default_flight
    cfg = ErrorConfig(drift_reach_s=traj.duration_usec / 1e6)
    a, b, other = ErrorModel(cfg, seed=7), ErrorModel(cfg, seed=7), ErrorModel(cfg, seed=8)
    ts = np.arange(0, traj.duration_usec, 37_000)
    gt = traj.sample(ts)
    ta, tb, to = a.corrupt_samples(gt), b.corrupt_samples(gt), other.corrupt_samples(gt)
    np.testing.assert_array_equal(ta.pos_ned_m, tb.pos_ned_m)
    np.testing.assert_array_equal(ta.q_wxyz, tb.q_wxyz)
    assert np.abs(ta.pos_ned_m - to.pos_ned_m).max() > 0.1
    # one state at a time, in any order, gives the same telemetry as the batch
    order = np.random.default_rng(0).permutation(len(ts))[:40]
    for i in order:
        st = a.corrupt(traj.state_at(int(ts[i])))
        np.testing.assert_allclose(st.pos_ned_m, ta.pos_ned_m[i], atol=1e-12)
        np.testing.assert_allclose(st.q_wxyz, ta.q_wxyz[i], atol=1e-12)
        np.testing.assert_allclose(st.accel_frd_m_s2, ta.accel_frd_m_s2[i], atol=1e-12)
        assert st.time_usec == ts[i] and st.in_air == bool(ta.in_air[i])


def test_zero_errors_give_the_truth(default_flight: tuple[Trajectory, ErrorModel]) -> None:
    traj, _ = default_flight
    zero = ErrorConfig(
        position_drift_m=0.0,
        heading_drift_deg=0.0,
        tilt_drift_deg=0.0,
        gps_noise_m=0.0,
        vel_noise_m_s=0.0,
        attitude_noise_deg=0.0,
        gyro_noise_rad_s=0.0,
        accel_noise_m_s2=0.0,
    )
    st = traj.state_at(40_000_000)
    tel = ErrorModel(zero, 3).corrupt(st)
    np.testing.assert_allclose(tel.pos_ned_m, st.pos_ned_m, atol=1e-12)
    assert quat_angle_rad(tel.q_wxyz, st.q_wxyz) < 1e-9


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ValidationError, match="gps_noise_m"):
        ErrorConfig(gps_noise_m=-1.0)
    with pytest.raises(ValidationError):
        ErrorConfig(position_drift_m=float("inf"))
    with pytest.raises(ValidationError, match="horizon_s"):
        ErrorConfig(drift_reach_s=100.0, horizon_s=50.0)
