"""Smooth simulated flight over the inspection plan: continuity, limits, kinematic consistency."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics
from companion.core.frames import CameraMount, euler_rpy_from_rotation, rotation_from_quat_wxyz
from companion.core.heatmaps import project_skeleton
from companion.core.skeleton import TurbineModel
from companion.errors import ValidationError
from sitl.flight import G_NED, FlightOptions, Trajectory, VehicleState, ViewGap, build_trajectory
from sitl.inspection_plan import InspectionPlan, PlanOptions, plan_inspection

TURBINE = TurbineModel(base_ned_m=(60.0, 20.0, 0.0), nacelle_yaw_deg=200.0, rotor_phase_deg=60.0)
MOUNT = CameraMount(pitch_deg=15.0)
DT_US = 10_000
Flown = tuple[InspectionPlan, Trajectory]


@pytest.fixture(scope="module")
def plan_and_traj() -> Flown:
    plan = plan_inspection(TURBINE, PlanOptions())
    return plan, build_trajectory(plan, FlightOptions(cruise_speed_m_s=3.0), MOUNT)


def _grid(traj: Trajectory) -> np.ndarray:
    return np.arange(0, traj.duration_usec + 1, DT_US, dtype=np.int64)


def test_flight_starts_and_ends_at_rest_on_the_ground(plan_and_traj: Flown) -> None:
    plan, traj = plan_and_traj
    s0, s1 = traj.state_at(0), traj.state_at(traj.duration_usec)
    for st in (s0, s1):
        np.testing.assert_allclose(st.pos_ned_m, plan.start_ned_m, atol=1e-6)
        np.testing.assert_allclose(st.vel_ned_m_s, 0.0, atol=1e-6)
        np.testing.assert_allclose(st.accel_frd_m_s2, [0.0, 0.0, -9.80665], atol=1e-4)
        assert not st.in_air
    mid = traj.state_at(traj.duration_usec // 2)
    assert mid.in_air and mid.armed and -mid.pos_ned_m[2] > 20.0
    before = traj.state_at(-5_000_000)
    assert not before.armed and not before.in_air


def test_speed_acceleration_and_rates_respect_the_limits(plan_and_traj: Flown) -> None:
    _, traj = plan_and_traj
    sm = traj.sample(_grid(traj))
    speed = np.linalg.norm(sm.vel_ned_m_s, axis=1)
    assert speed.max() <= 3.0 * 1.01
    assert speed.max() >= 2.9  # it does cruise
    acc = np.linalg.norm(np.gradient(sm.vel_ned_m_s, DT_US / 1e6, axis=0), axis=1)
    assert acc.max() < 1.5  # 0.8 along the path, 1.0 lateral
    assert np.degrees(np.abs(sm.ang_vel_frd_rad_s[:, 2])).max() < 30.0 * 1.1
    rpy = np.degrees(np.array([euler_rpy_from_rotation(rotation_from_quat_wxyz(q)) for q in sm.q_wxyz[::50]]))
    assert np.abs(rpy[:, 0]).max() < 1e-6 and np.abs(rpy[:, 1]).max() <= 10.0 + 1e-6
    assert 150.0 < traj.duration_usec / 1e6 < 300.0


def test_trajectory_is_continuous_and_kinematically_consistent(plan_and_traj: Flown) -> None:
    _, traj = plan_and_traj
    dt = DT_US / 1e6
    sm = traj.sample(_grid(traj))
    # position differentiates to velocity, velocity to acceleration (specific force + gravity)
    v_num = np.gradient(sm.pos_ned_m, dt, axis=0)
    np.testing.assert_allclose(v_num[1:-1], sm.vel_ned_m_s[1:-1], atol=2e-3)
    R = np.array([rotation_from_quat_wxyz(q) for q in sm.q_wxyz])
    a_ned = np.einsum("nij,nj->ni", R, sm.accel_frd_m_s2) + G_NED
    a_num = np.gradient(sm.vel_ned_m_s, dt, axis=0)
    np.testing.assert_allclose(a_num[2:-2], a_ned[2:-2], atol=0.05)
    # attitude differentiates to the body rates: R_k^T R_k+1 ~ exp(omega dt)
    from scipy.spatial.transform import Rotation

    rel = Rotation.from_matrix(np.einsum("nji,njk->nik", R[:-1], R[1:])).as_rotvec() / dt
    np.testing.assert_allclose(rel, 0.5 * (sm.ang_vel_frd_rad_s[:-1] + sm.ang_vel_frd_rad_s[1:]), atol=2e-3)
    # no jumps: bounded jerk, quaternion sign continuity irrelevant (w >= 0)
    jerk = np.linalg.norm(np.gradient(a_num, dt, axis=0), axis=1)
    assert jerk[5:-5].max() < 5.0


def test_duration_compresses_time(plan_and_traj: Flown) -> None:
    plan, slow = plan_and_traj
    fast = build_trajectory(plan, FlightOptions(cruise_speed_m_s=3.0, duration_s=90.0), MOUNT)
    assert fast.duration_usec == 90_000_000
    assert fast.time_scale < 0.5
    assert fast.length_m == pytest.approx(slow.length_m)
    # same path: the position at the same fraction of the motion is the same
    for f in (0.3, 0.6):
        ts = int(2e6 + f * (slow.duration_usec - 4e6))
        tf = int(2e6 + f * (fast.duration_usec - 4e6))
        assert np.linalg.norm(slow.state_at(ts).pos_ned_m - fast.state_at(tf).pos_ned_m) < 1.0


def test_camera_keeps_the_turbine_in_view(plan_and_traj: Flown) -> None:
    _, traj = plan_and_traj
    cam = CameraIntrinsics.from_fov(640, 480, 90.0)
    sk = TURBINE.skeleton()
    times = np.arange(0, traj.duration_usec, 500_000)
    n = [sum(x is not None for x in project_skeleton(cam, traj.camera_pose_at(int(t)), sk).lines_uv_px) for t in times]
    assert np.mean(np.array(n) >= 2) >= 0.85


def test_view_gap_turns_the_camera_away() -> None:
    plan = plan_inspection(TURBINE, PlanOptions())
    gap = ViewGap(start_s=60.0, end_s=70.0, yaw_offset_deg=180.0, ramp_s=2.0)
    base = build_trajectory(plan, FlightOptions(), MOUNT)
    traj = build_trajectory(plan, FlightOptions(view_gaps=(gap,)), MOUNT)
    cam = CameraIntrinsics.from_fov(640, 480, 90.0)
    sk = TURBINE.skeleton()
    mid = 65_000_000
    assert project_skeleton(cam, base.camera_pose_at(mid), sk).visible_fraction() > 0.0
    assert project_skeleton(cam, traj.camera_pose_at(mid), sk).visible_fraction() == 0.0
    np.testing.assert_allclose(traj.state_at(mid).pos_ned_m, base.state_at(mid).pos_ned_m)
    outside = traj.state_at(50_000_000)
    np.testing.assert_allclose(outside.q_wxyz, base.state_at(50_000_000).q_wxyz, atol=1e-12)
    # yaw offset ramps smoothly: rates stay finite and bounded
    sm = traj.sample(np.arange(58_000_000, 72_000_000, 10_000))
    assert np.degrees(np.abs(sm.ang_vel_frd_rad_s[:, 2])).max() < 200.0


def test_segment_names_follow_the_plan(plan_and_traj: Flown) -> None:
    plan, traj = plan_and_traj
    seen: list[str] = []
    for t in range(0, traj.duration_usec, 250_000):
        name = traj.segment_at(t)
        if not seen or seen[-1] != name:
            seen.append(name)
    names = plan.segment_names()
    assert seen[0] == "takeoff" and seen[-1] == "landing"
    assert [n for n in names if n in seen] == seen  # visited in plan order


def test_bad_inputs_are_rejected() -> None:
    with pytest.raises(ValidationError):
        FlightOptions(cruise_speed_m_s=0.0)
    with pytest.raises(ValidationError):
        FlightOptions(duration_s=2.0)
    with pytest.raises(ValidationError):
        ViewGap(start_s=10.0, end_s=5.0)
    with pytest.raises(ValidationError, match="pos_ned_m"):
        VehicleState(0, [np.nan, 0, 0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0], [0, 0, -9.8], True, True)
    with pytest.raises(ValidationError, match="q_wxyz"):
        VehicleState(0, [0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, -9.8], True, True)
