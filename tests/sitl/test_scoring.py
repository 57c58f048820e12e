"""Scoring: APE against known offsets, TUM round trip (and evo's reader), plot, goals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.core.frames import Pose, so3_exp
from companion.errors import DataError
from companion.io.tum import make_trajectory
from sitl.flight import FlightOptions, Trajectory, build_trajectory
from sitl.inspection_plan import plan_inspection
from sitl.scenario import Goals, load_scenario
from sitl.scoring import (
    check_goals,
    plot_flight,
    read_tum,
    score,
    stamped_from_samples,
    write_tum,
)


@pytest.fixture(scope="module")
def flight() -> Trajectory:
    sc = load_scenario("onshore_default")
    return build_trajectory(plan_inspection(sc.turbine, sc.plan_options), FlightOptions(duration_s=60.0))


def _offset(traj: Trajectory, times: np.ndarray, dt_m: np.ndarray, rot_deg: float, name: str):  # type: ignore[no-untyped-def]
    s = traj.sample(times)
    R_off = so3_exp(np.radians(rot_deg) * np.array([0.0, 0.0, 1.0]))
    poses = [Pose(R_off @ Pose.from_quat_wxyz(q, p).R, p + dt_m) for q, p in zip(s.q_wxyz, s.pos_ned_m, strict=True)]
    return make_trajectory(name, times, poses)


def test_known_offsets(flight: Trajectory) -> None:
    t_tel = np.arange(0, flight.duration_usec, 20_000)
    t_est = np.arange(1_234, flight.duration_usec, 33_333)  # other, irregular stamps
    tel = _offset(flight, t_tel, np.array([1.0, 2.0, 2.0]), 2.0, "telemetry")
    est = _offset(flight, t_est, np.array([0.0, 0.1, 0.0]), 0.25, "estimate")
    sc = score(flight, tel, est)
    assert sc.ape_translation_rmse_m.telemetry == pytest.approx(3.0, abs=1e-9)
    assert sc.ape_translation_rmse_m.estimate == pytest.approx(0.1, abs=1e-9)
    assert sc.ape_rotation_rmse_deg.telemetry == pytest.approx(2.0, abs=1e-6)
    assert sc.ape_rotation_rmse_deg.estimate == pytest.approx(0.25, abs=1e-6)
    assert sc.translation_improvement == pytest.approx(30.0, rel=1e-6)
    assert sc.telemetry_poses == len(t_tel) and sc.estimate_poses == len(t_est)
    rep = sc.to_report()
    assert rep["ape_translation_rmse_m"] == {"telemetry": pytest.approx(3.0), "estimate": pytest.approx(0.1)}
    assert set(rep["ape_rotation_rmse_deg"]) == {"telemetry", "estimate"}


def test_growing_error_rmse_matches_numpy(flight: Trajectory) -> None:
    t = np.arange(0, flight.duration_usec, 50_000)
    s = flight.sample(t)
    frac = t / t[-1]
    poses = [
        Pose.from_quat_wxyz(q, p + [3.0 * f, 0.0, 0.0]) for q, p, f in zip(s.q_wxyz, s.pos_ned_m, frac, strict=True)
    ]
    sc = score(flight, make_trajectory("tel", t, poses), make_trajectory("est", [], []))
    assert sc.ape_translation_rmse_m.telemetry == pytest.approx(float(np.sqrt(np.mean((3.0 * frac) ** 2))), rel=1e-9)
    assert sc.ape_translation_rmse_m.estimate is None and sc.translation_improvement is None
    assert sc.estimate_poses == 0


def test_recorded_groundtruth_is_interpolated(flight: Trajectory) -> None:
    gt_rec = stamped_from_samples("groundtruth", flight.sample(np.arange(0, flight.duration_usec + 1, 20_000)))
    t = np.arange(5_000, flight.duration_usec - 5_000, 77_777)
    tel = _offset(flight, t, np.array([0.5, 0.0, 0.0]), 1.0, "telemetry")
    a, b = score(flight, tel, tel), score(gt_rec, tel, tel)
    assert b.ape_translation_rmse_m.telemetry == pytest.approx(a.ape_translation_rmse_m.telemetry, abs=5e-3)
    assert b.ape_rotation_rmse_deg.telemetry == pytest.approx(a.ape_rotation_rmse_deg.telemetry, abs=5e-2)
    # poses outside the ground truth's time range are not scored
    late = _offset(flight, np.array([flight.duration_usec // 2, flight.duration_usec + 10**6]), np.zeros(3), 0.0, "x")
    assert score(gt_rec, late, late).telemetry_poses == 1


def test_tum_round_trip_and_evo_reads_it(tmp_path: Path, flight: Trajectory) -> None:
    from evo.tools import file_interface

    traj = stamped_from_samples("groundtruth", flight.sample(np.arange(0, 10_000_000, 100_003)))
    p = tmp_path / "groundtruth.tum"
    assert write_tum(p, traj) == len(traj.poses)
    back = read_tum(p)
    np.testing.assert_array_equal(back.times_usec, traj.times_usec)
    for a, b in zip(back.poses, traj.poses, strict=True):
        assert a.is_close(b, atol_m=1e-6, atol_rad=1e-8)
    first = next(line for line in p.read_text().splitlines() if not line.startswith("#")).split()
    assert len(first) == 8  # timestamp_s tx ty tz qx qy qz qw
    ev = file_interface.read_tum_trajectory_file(str(p))
    np.testing.assert_allclose(ev.positions_xyz, np.stack([q.t for q in traj.poses]), atol=1e-6)
    np.testing.assert_allclose(ev.orientations_quat_wxyz, np.stack([q.q_wxyz for q in traj.poses]), atol=1e-8)


def test_bad_tum_files(tmp_path: Path) -> None:
    p = tmp_path / "bad.tum"
    p.write_text("# header\n0.0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0\n")
    with pytest.raises(DataError, match=r"bad\.tum:3"):
        read_tum(p)
    with pytest.raises(DataError, match="not found"):
        read_tum(tmp_path / "missing.tum")


def test_plot(tmp_path: Path, flight: Trajectory) -> None:
    t = np.arange(0, flight.duration_usec, 100_000)
    tel = _offset(flight, t, np.array([1.0, 0.0, 0.0]), 1.0, "telemetry")
    est = _offset(flight, t, np.array([0.1, 0.0, 0.0]), 0.1, "estimate")
    out = plot_flight(tmp_path / "flight.png", flight, tel, est, title="test", gaps_s=[(10.0, 15.0)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000


def test_goals(flight: Trajectory) -> None:
    t = np.arange(0, flight.duration_usec, 100_000)
    tel = _offset(flight, t, np.array([2.0, 0.0, 0.0]), 2.0, "telemetry")
    good = score(flight, tel, _offset(flight, t, np.array([0.2, 0.0, 0.0]), 0.3, "estimate"))
    bad = score(flight, tel, _offset(flight, t, np.array([0.5, 0.0, 0.0]), 0.3, "estimate"))
    g = Goals()
    ok = check_goals(g, good, publish_rate_hz=29.5, configured_rate_hz=30.0, keyframe_latency_p99_ms=100.0)
    assert [c.name for c in ok] == [
        "estimate_translation_rmse_m",
        "estimate_rotation_rmse_deg",
        "improvement_factor",
        "publish_rate_deviation",
        "keyframe_latency_p99_ms",
    ]
    assert all(c.passed for c in ok)
    failed = {c.name for c in check_goals(g, bad, 25.0, 30.0, None) if not c.passed}
    assert failed == {
        "estimate_translation_rmse_m",
        "improvement_factor",
        "publish_rate_deviation",
        "keyframe_latency_p99_ms",
    }


def test_rotation_error_matches_evo(flight: Trajectory) -> None:
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D

    from sitl.scoring import rotation_error_deg

    rng = np.random.default_rng(1)
    s = flight.sample(np.arange(0, flight.duration_usec, 300_000))
    gt = [Pose.from_quat_wxyz(q, p) for q, p in zip(s.q_wxyz, s.pos_ned_m, strict=True)]
    est = [Pose(so3_exp(rng.normal(0, 0.05, 3)) @ g.R, g.t) for g in gt]
    stamps = s.time_usec / 1e6
    ref_e = PoseTrajectory3D(poses_se3=[g.as_matrix() for g in gt], timestamps=stamps)
    est_e = PoseTrajectory3D(poses_se3=[e.as_matrix() for e in est], timestamps=stamps)
    ape = metrics.APE(metrics.PoseRelation.rotation_angle_deg)
    ape.process_data((ref_e, est_e))
    mine = rotation_error_deg(np.stack([g.R for g in gt]), np.stack([e.R for e in est]))
    np.testing.assert_allclose(mine, ape.error, atol=1e-6)


def test_covariance_consistency_tells_an_honest_covariance_from_an_overconfident_one():
    from sitl.scoring import covariance_consistency

    flight = load_scenario("onshore_default").trajectory()
    rng = np.random.default_rng(4)
    times = list(range(0, 60_000_000, 100_000))
    sigma_m, sigma_yaw = 0.5, np.radians(0.5)
    poses = []
    for t in times:
        G = flight.pose_at(t)
        poses.append(Pose(so3_exp([0.0, 0.0, rng.normal(0.0, sigma_yaw)]) @ G.R, G.t + rng.normal(0.0, sigma_m, 3)))
    honest = np.diag([sigma_m**2] * 3 + [1e-6, 1e-6, sigma_yaw**2])
    c = covariance_consistency(flight, times, poses, [honest] * len(times))
    assert c["n"] == len(times)
    assert 2.5 < c["position_nees_mean"] < 3.5 and 0.7 < c["yaw_nees_mean"] < 1.3
    assert c["position_beyond_95"] < 0.1 and c["position_sigma_median_m"] == pytest.approx(sigma_m)
    bold = covariance_consistency(flight, times, poses, [honest / 9.0] * len(times))  # claims 3x better
    assert bold["position_nees_mean"] > 20 and bold["position_beyond_95"] > 0.5
    unknown = covariance_consistency(flight, times, poses, [None] * len(times))
    assert unknown["n"] == 0 and unknown["position_nees_mean"] is None
