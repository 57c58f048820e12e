"""GPS/IMU error model: progressive drift, white noise sizes, determinism, purity in time; each part of the
real GNSS/INS model measured on a long sample (variance, time constant, step size, reset counters, outages)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from companion.core.frames import euler_rpy_from_rotation, quat_angle_rad, rotation_from_quat_wxyz
from companion.errors import ValidationError
from sitl.flight import Trajectory, TrajectorySamples
from sitl.gps_imu_error import ErrorConfig, ErrorModel, profile_config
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


# ---- the parts of a real GNSS/INS (issue 19): statistics on long samples, fixed seeds -----------------------
def _still(ts_usec: np.ndarray, pos: tuple[float, float, float] = (0.0, 0.0, -20.0)) -> TrajectorySamples:
    """A vehicle at rest (truth) at the given times."""
    n = len(ts_usec)
    return TrajectorySamples(
        ts_usec.astype(np.int64),
        np.tile(np.asarray(pos, float), (n, 1)),
        np.zeros((n, 3)),
        np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        np.zeros((n, 3)),
        np.tile([0.0, 0.0, -9.80665], (n, 1)),
        np.ones(n, dtype=bool),
        np.ones(n, dtype=bool),
    )


#: everything off: each test switches on the part it measures
QUIET = profile_config(
    "benign",
    position_drift_m=0.0,
    heading_drift_deg=0.0,
    tilt_drift_deg=0.0,
    gps_noise_m=0.0,
    vel_noise_m_s=0.0,
    attitude_noise_deg=0.0,
    drift_reach_s=100.0,
    imu_rate_hz=1.0,  # white noises are off: a short table keeps hundreds of seeds fast
    gps_rate_hz=1.0,
)


def test_profiles_build_and_scale() -> None:
    assert profile_config("benign") == ErrorConfig()
    real, rtk, harsh = (profile_config(p) for p in ("realistic", "rtk", "harsh"))
    assert real.receiver == harsh.receiver == "standard" and rtk.receiver == "rtk"
    assert real.position_drift_m == 0.0 and real.gps_noise_m <= 0.05  # an EKF's output, not raw GNSS
    assert 1.0 <= real.origin_offset_h_m <= 3.0 and 1.0 <= real.origin_offset_v_m <= 5.0
    assert rtk.origin_offset_h_m <= 0.05 and rtk.raw_gnss_noise_m <= 0.05
    for k in ("origin_offset_h_m", "origin_offset_v_m", "wander_h_m", "survey_h_m", "heading_offset_deg"):
        assert getattr(harsh, k) >= 2.0 * getattr(real, k)
    with pytest.raises(ValidationError, match="profile"):
        profile_config("gentle")
    with pytest.raises(ValidationError, match="step_min_m"):
        profile_config("harsh", step_min_m=4.0)


def test_origin_offset_is_constant_with_the_stated_spread() -> None:
    cfg = replace(QUIET, origin_offset_h_m=1.5, origin_offset_v_m=3.0)
    offs = np.array([ErrorModel(cfg, seed=s).origin_offset_ned_m for s in range(600)])
    std = offs.std(axis=0)
    assert std[:2] == pytest.approx([1.5, 1.5], rel=0.12) and std[2] == pytest.approx(3.0, rel=0.12)
    em = ErrorModel(cfg, seed=5)
    ts = np.arange(0, 200_000_000, 5_000_000)
    err = em.corrupt_samples(_still(ts)).pos_ned_m - np.array([0.0, 0.0, -20.0])
    np.testing.assert_allclose(err, np.tile(em.origin_offset_ned_m, (len(ts), 1)), atol=1e-12)  # from take-off


def test_wander_is_gauss_markov_with_its_variance_and_time_constant() -> None:
    tau, sig_h, sig_v = 60.0, 0.8, 1.2
    cfg = replace(QUIET, wander_h_m=sig_h, wander_v_m=sig_v, wander_tau_s=tau, horizon_s=30_000.0)
    em = ErrorModel(cfg, seed=11)
    ts = np.arange(0, 30_000_000_000, 2_000_000)  # every 2 s over 30000 s: 250 time constants
    e = em.errors_at(ts).position_error_ned_m
    std = e.std(axis=0)
    assert std[:2] == pytest.approx([sig_h, sig_h], rel=0.2) and std[2] == pytest.approx(sig_v, rel=0.2)
    lag = int(tau / 2.0)
    x = e / std
    rho = float(np.mean([np.mean(x[:-lag, i] * x[lag:, i]) for i in range(3)]))
    assert rho == pytest.approx(np.exp(-1.0), abs=0.08)  # autocorrelation e^-1 at one time constant
    # stationary: already full size at take-off (across seeds), not a drift from zero
    x0 = np.array(
        [ErrorModel(replace(cfg, horizon_s=None), seed=s).errors_at([0]).position_error_ned_m[0] for s in range(300)]
    )
    assert x0[:, :2].std() == pytest.approx(sig_h, rel=0.15)
    # the velocity reported carries the wander's rate
    ts = np.arange(0, 200_000_000, 100_000)
    tel = em.corrupt_samples(_still(ts))
    rate = np.gradient(em.errors_at(ts).position_error_ned_m, 0.1, axis=0)
    assert float(np.abs(tel.vel_ned_m_s - rate).mean()) < 0.1 * float(np.abs(rate).mean())
    assert float(np.abs(rate).max()) < 0.5  # smooth, an EKF's output: no 0.5 m/s jitter


def test_heading_offset_wander_and_tower_interference() -> None:
    cfg = replace(QUIET, heading_wander_deg=1.0, heading_wander_tau_s=100.0, horizon_s=40_000.0)
    h = ErrorModel(cfg, seed=4).errors_at(np.arange(0, 40_000_000_000, 5_000_000)).heading_error_rad
    assert h is not None and np.degrees(h.std()) == pytest.approx(1.0, rel=0.2)
    offs = [ErrorModel(replace(QUIET, heading_offset_deg=2.0), seed=s).heading_offset_rad for s in range(400)]
    assert np.degrees(np.std(offs)) == pytest.approx(2.0, rel=0.12)
    # magnetometer: amp at the tower, half at the range, small far away; the telemetry's yaw shows it
    tower = ((50.0, 0.0, 0.0), 80.0)
    mag = replace(QUIET, mag_interference_deg=4.0, mag_interference_range_m=20.0)
    em = ErrorModel(mag, seed=2, tower=tower)
    pos = np.array([[50.0, 0.0, -40.0], [50.0, 20.0, -40.0], [50.0, 200.0, -40.0], [50.0, 0.0, -100.0]])
    hd = np.degrees(em.errors_at(np.zeros(4, dtype=np.int64), pos).heading_error_rad)
    assert np.abs(hd) == pytest.approx([4.0, 2.0, 4.0 / 1001.0, 2.0], rel=1e-6)  # 20 m above the top: half
    tel = em.corrupt_samples(_still(np.array([0]), (50.0, 20.0, -40.0)))
    assert np.degrees(_yaw(tel.q_wxyz))[0] == pytest.approx(hd[1], abs=1e-9)
    assert ErrorModel(mag, seed=2).errors_at([0], pos[:1]).heading_error_rad[0] == 0.0  # no tower: none


def test_position_steps_rate_size_and_rise() -> None:
    cfg = replace(
        QUIET,
        step_rate_per_min=2.0,
        step_min_m=0.5,
        step_max_m=3.0,
        step_rise_s=1.0,
        wander_tau_s=8e4,
        horizon_s=6000.0,
    )
    em = ErrorModel(cfg, seed=9)
    steps = em.steps
    assert abs(len(steps) - 200) < 3 * np.sqrt(200)  # Poisson, 2 a minute over 100 minutes
    mags = np.array([np.linalg.norm(d) for _, d in steps])
    assert mags.min() >= 0.5 and mags.max() <= 3.0 and mags.mean() == pytest.approx(1.75, abs=0.15)
    assert all(d[2] == 0.0 for _, d in steps)  # horizontal
    t0, d0 = steps[0]
    e = em.errors_at(np.array([t0 - 0.01, t0 + 0.5, t0 + 1.0]) * 1e6).position_error_ned_m
    jump = e[2] - e[0]
    assert jump == pytest.approx(np.asarray(d0) * np.exp(-1.0 / 8e4), abs=1e-6)  # complete after the rise
    assert 0.3 < np.linalg.norm(e[1] - e[0]) / np.linalg.norm(d0) < 0.7  # half way at half the rise
    assert em.status_at(int((t0 + 2) * 1e6)).reset_counter == 0  # a step is not a reset


def test_resets_jump_and_increment_the_counters() -> None:
    cfg = replace(
        QUIET,
        pos_reset_rate_per_min=1.0,
        pos_reset_m=1.5,
        yaw_reset_rate_per_min=1.0,
        yaw_reset_deg=3.0,
        wander_tau_s=8e4,
        heading_wander_tau_s=8e4,
        horizon_s=6000.0,
    )
    em = ErrorModel(cfg, seed=3)
    resets = em.resets
    assert abs(len(resets) - 200) < 3 * np.sqrt(200)
    pos_r = [r for r in resets if r[2] == 0.0]
    yaw_r = [r for r in resets if r[2] != 0.0]
    for t, d, _ in pos_r[:20]:
        before, after = em.errors_at(np.array([t - 1e-3, t + 1e-3]) * 1e6).position_error_ned_m
        assert np.linalg.norm(d) == pytest.approx(1.5) and after - before == pytest.approx(np.asarray(d), abs=1e-4)
    for t, _, h in yaw_r[:20]:
        hb, ha = em.errors_at(np.array([t - 1e-3, t + 1e-3]) * 1e6).heading_error_rad
        assert abs(h) == pytest.approx(np.radians(3.0)) and ha - hb == pytest.approx(h, abs=1e-6)
    # the counters count them, ODOMETRY's is their sum, the deltas are the last ones
    t_end = resets[30][0]
    st = em.status_at(int(t_end * 1e6) + 1)
    assert st.xy_reset_counter == sum(1 for r in pos_r if r[0] <= t_end)
    assert st.heading_reset_counter == sum(1 for r in yaw_r if r[0] <= t_end)
    assert st.reset_counter == st.xy_reset_counter + st.heading_reset_counter == 31
    counts = [em.status_at(int(t * 1e6)).reset_counter for t in np.arange(0, 3000, 7.0)]
    assert all(b >= a for a, b in zip(counts, counts[1:], strict=False)) and counts[-1] > counts[0]


def test_gnss_outage_dead_reckons_then_resets() -> None:
    cfg = replace(QUIET, outage_rate_per_min=1.0, outage_s=5.0, outage_drift_m_s2=0.1, horizon_s=3000.0)
    em = ErrorModel(cfg, seed=6)
    outs = em.outages_s
    assert 25 < len(outs) < 60 and all(b - a == pytest.approx(5.0) for a, b in outs)
    a, b = outs[0]
    e = em.errors_at(np.array([a - 0.1, a + 2.0, b - 1e-3, b + 1e-3]) * 1e6)
    drift = np.linalg.norm(e.position_error_ned_m, axis=1)
    assert drift[0] == 0.0 and drift[1] == pytest.approx(0.5 * 0.1 * 2.0**2, rel=1e-3)
    assert drift[2] == pytest.approx(0.5 * 0.1 * 5.0**2, rel=1e-3) and drift[3] == 0.0
    assert e.outage is not None and list(e.outage) == [False, True, True, False]
    mid = _still(np.array([int((a + 2.0) * 1e6)])).state(0)
    assert not em.gnss_at(mid).fix and not em.status_at(mid.time_usec).gnss_fix
    # GPS_RAW_INT fix_type as each receiver class reports it: 0 in the outage, else 3 (standard) / 6 (rtk, fixed)
    before = _still(np.array([int((a - 0.1) * 1e6)])).state(0)
    assert em.gnss_at(mid).fix_type == 0 and em.gnss_at(before).fix_type == 3
    rtk = ErrorModel(replace(cfg, receiver="rtk"), seed=6)
    assert rtk.gnss_at(before).fix_type == 6 and rtk.gnss_at(mid).fix_type == 0
    assert np.linalg.norm(em.corrupt(mid).vel_ned_m_s) == pytest.approx(0.2, rel=1e-3)  # a t
    st = em.status_at(int((b + 0.01) * 1e6))
    assert st.gnss_fix and st.xy_reset_counter == 1
    assert np.linalg.norm(st.last_xy_reset_delta_ned_m) == pytest.approx(1.25, rel=1e-3)


def test_output_is_smooth_and_raw_gnss_carries_the_noise() -> None:
    cfg = profile_config(
        "realistic", step_rate_per_min=0.0, pos_reset_rate_per_min=0.0, outage_rate_per_min=0.0, drift_reach_s=300.0
    )
    em = ErrorModel(cfg, seed=1)
    ts = np.arange(0, 300_000_000, 20_000)  # 50 Hz
    truth = _still(ts)
    tel = em.corrupt_samples(truth)
    err = tel.pos_ned_m - truth.pos_ned_m
    hf = err - em.errors_at(ts).gnss_error_ned_m  # what is left beyond the slow GNSS error: the output jitter
    assert float(hf.std()) == pytest.approx(cfg.gps_noise_m, rel=0.2) and float(hf.std()) < 0.05
    raw = np.array([em.gnss_at(truth.state(i)).pos_ned_m for i in range(0, len(ts), 10)]) - truth.pos_ned_m[0]
    raw_hf = raw - err[::10]
    assert float(raw_hf.std()) == pytest.approx(cfg.raw_gnss_noise_m, rel=0.15)


def test_survey_error_spread() -> None:
    cfg = replace(QUIET, survey_h_m=1.5, survey_v_m=1.0, survey_yaw_deg=3.0)
    surveys = [ErrorModel(cfg, seed=k).survey() for k in range(500)]
    s = np.array([[*e.base_ned_m, e.nacelle_yaw_deg] for e in surveys])
    assert s.std(axis=0) == pytest.approx([1.5, 1.5, 1.0, 3.0], rel=0.12)
    assert ErrorModel(ErrorConfig(), seed=1).survey().base_ned_m == (0.0, 0.0, 0.0)
