"""Group laws and conversions of companion.core.frames (property tests)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.frames import (
    CameraMount,
    GeodeticPoint,
    Pose,
    body_pose_from_camera,
    camera_pose,
    euler_rpy_from_rotation,
    geodetic_to_ned,
    interpolate_pose,
    look_at,
    ned_to_geodetic,
    pose_from_mavlink,
    quat_angle_rad,
    quat_wxyz_from_rotation,
    rotation_from_euler_rpy,
    rotation_from_quat_wxyz,
)
from companion.errors import ValidationError

finite = st.floats(-100.0, 100.0, allow_nan=False)
unit = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def quats(draw):
    q = np.array([draw(unit) for _ in range(4)])
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    return q


@st.composite
def poses(draw):
    return Pose.from_quat_wxyz(draw(quats()), [draw(finite) for _ in range(3)])


@settings(max_examples=60)
@given(poses())
def test_pose_times_inverse_is_identity(T):
    assert (T @ T.inverse()).is_close(Pose.identity(), 1e-9, 1e-9)
    assert (T.inverse() @ T).is_close(Pose.identity(), 1e-9, 1e-9)


@settings(max_examples=60)
@given(poses(), poses(), poses())
def test_composition_is_associative(A, B, C):
    assert ((A @ B) @ C).is_close(A @ (B @ C), 1e-8, 1e-9)


@settings(max_examples=60)
@given(poses(), st.lists(finite, min_size=3, max_size=3))
def test_apply_matches_composition(T, p):
    q = T.apply(p)
    assert np.allclose(T.inverse().apply(q), p, atol=1e-8)


@settings(max_examples=60)
@given(quats())
def test_q_and_minus_q_are_the_same_rotation(q):
    assert np.allclose(rotation_from_quat_wxyz(q), rotation_from_quat_wxyz(-q), atol=1e-12)
    assert quat_angle_rad(q, -q) == pytest.approx(0.0, abs=1e-6)
    # canonical sign: w >= 0
    assert quat_wxyz_from_rotation(rotation_from_quat_wxyz(q))[0] >= 0


@settings(max_examples=60)
@given(quats())
def test_quaternion_round_trip(q):
    R = rotation_from_quat_wxyz(q)
    q2 = quat_wxyz_from_rotation(R)
    assert quat_angle_rad(q, q2) < 1e-6
    assert np.allclose(rotation_from_quat_wxyz(q2), R, atol=1e-12)


@settings(max_examples=60)
@given(st.floats(-3.0, 3.0), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_euler_round_trip(roll, pitch, yaw):
    R = rotation_from_euler_rpy(roll, pitch, yaw)
    assert np.allclose(rotation_from_euler_rpy(*euler_rpy_from_rotation(R)), R, atol=1e-9)


@settings(max_examples=60)
@given(poses())
def test_exp_log_round_trip(T):
    assert Pose.exp(T.log()).is_close(T, 1e-9, 1e-9)


def test_mavlink_quaternion_is_body_to_ned():
    # yaw 90 deg: body forward points east.
    q = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]
    T = pose_from_mavlink(q, [1.0, 2.0, -3.0])
    assert np.allclose(T.R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    assert np.allclose(euler_rpy_from_rotation(T.R), [0.0, 0.0, np.pi / 2])


def test_camera_mount_axes():
    T_body_cam = CameraMount(offset_frd_m=(0.2, 0.0, 0.1)).T_body_cam
    # optical z = body forward, optical x = body right, optical y = body down
    assert np.allclose(T_body_cam.R @ [0, 0, 1], [1, 0, 0])
    assert np.allclose(T_body_cam.R @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(T_body_cam.R @ [0, 1, 0], [0, 0, 1])
    up = CameraMount(pitch_deg=30.0).T_body_cam
    axis = up.R @ [0, 0, 1]
    assert axis[2] < 0 and np.degrees(np.arcsin(-axis[2])) == pytest.approx(30.0)
    right = CameraMount(yaw_deg=90.0).T_body_cam
    assert np.allclose(right.R @ [0, 0, 1], [0, 1, 0], atol=1e-12)


@settings(max_examples=40)
@given(poses(), st.floats(-60, 60), st.floats(-90, 90))
def test_camera_body_round_trip(T_world_body, pitch, yaw):
    T_body_cam = CameraMount(pitch_deg=pitch, yaw_deg=yaw).T_body_cam
    T_world_cam = camera_pose(T_world_body, T_body_cam)
    assert body_pose_from_camera(T_world_cam, T_body_cam).is_close(T_world_body, 1e-8, 1e-9)


def test_look_at_points_optical_axis_at_target():
    T = look_at([10.0, 0.0, -5.0], [0.0, 0.0, -5.0])
    assert np.allclose(T.R @ [0, 0, 1], [-1, 0, 0])
    assert np.allclose(T.R @ [0, 1, 0], [0, 0, 1])  # image down is world down


@settings(max_examples=40)
@given(
    st.floats(-80, 80),
    st.floats(-179, 179),
    st.floats(-100, 3000),
    st.lists(st.floats(-500, 500), min_size=3, max_size=3),
)
def test_geodetic_round_trip(lat, lon, alt, ned):
    home = GeodeticPoint(lat, lon, alt)
    g = ned_to_geodetic(ned, home)
    assert np.allclose(geodetic_to_ned(g, home), ned, atol=1e-4)


def test_geodetic_north_is_north():
    home = GeodeticPoint(55.0, 10.0, 30.0)
    n, e, d = geodetic_to_ned(GeodeticPoint(55.001, 10.0, 30.0), home)
    assert n == pytest.approx(111.3, abs=0.5) and abs(e) < 1e-6 and abs(d) < 0.01


def test_interpolation_endpoints_and_midpoint():
    A = Pose.identity()
    B = Pose.exp([0.0, 0.0, 1.0, 2.0, 0.0, 0.0])
    assert interpolate_pose(A, B, 0.0).is_close(A, 1e-12, 1e-9)
    assert interpolate_pose(A, B, 1.0).is_close(B, 1e-12, 1e-9)
    M = interpolate_pose(A, B, 0.5)
    assert np.allclose(M.log(), [0.0, 0.0, 0.5, 1.0, 0.0, 0.0])


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 1], [0, 0, 0, 0], [np.inf, 0, 0, 0]])
def test_bad_quaternions_rejected(bad):
    with pytest.raises(ValidationError, match="q_wxyz"):
        rotation_from_quat_wxyz(bad)


def test_non_finite_translation_rejected():
    with pytest.raises(ValidationError, match="translation"):
        Pose(np.eye(3), [0.0, np.nan, 0.0])


# The closed-form conversions against scipy's Rotation (the oracle), including the special rotations.
_SPECIAL = [
    np.eye(3),
    np.diag([1.0, -1.0, -1.0]),
    np.diag([-1.0, 1.0, -1.0]),
    np.diag([-1.0, -1.0, 1.0]),
]


def _oracle_rotations() -> list[np.ndarray]:
    from scipy.spatial.transform import Rotation

    tiny = Rotation.from_rotvec([1e-9, -2e-9, 0.5e-9]).as_matrix()
    near_pi = Rotation.from_rotvec([0.0, np.pi - 1e-9, 0.0]).as_matrix()
    return [*Rotation.random(300, random_state=3).as_matrix(), *_SPECIAL, tiny, near_pi]


def test_conversions_match_scipy():
    from scipy.spatial.transform import Rotation

    from companion.core.frames import rotation_angle_rad, so3_exp, so3_log

    for R in _oracle_rotations():
        ref = Rotation.from_matrix(R)
        x, y, z, w = ref.as_quat()
        q = quat_wxyz_from_rotation(R)
        assert q[0] >= 0.0 and np.isclose(np.linalg.norm(q), 1.0)
        assert min(np.abs(q - [w, x, y, z]).max(), np.abs(q + [w, x, y, z]).max()) < 1e-12  # q and -q
        assert np.allclose(rotation_from_quat_wxyz(q), R, atol=1e-12)
        assert rotation_angle_rad(np.eye(3), R) == pytest.approx(ref.magnitude(), abs=1e-12)
        assert np.allclose(so3_exp(so3_log(R)), R, atol=1e-12)
        assert np.allclose(so3_exp(ref.as_rotvec()), R, atol=1e-12)
        rpy = euler_rpy_from_rotation(R)
        assert np.allclose(rotation_from_euler_rpy(*rpy), R, atol=1e-12)
        if abs(R[2, 0]) < 1.0 - 1e-6:  # away from gimbal lock the angles are unique
            assert np.allclose(rpy, ref.as_euler("ZYX")[::-1], atol=1e-12)


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_euler_at_gimbal_lock_puts_the_turn_in_yaw(pitch):
    R = rotation_from_euler_rpy(0.3, pitch, 0.5)
    roll, p, yaw = euler_rpy_from_rotation(R)
    assert roll == 0.0 and p == pytest.approx(pitch)
    assert np.allclose(rotation_from_euler_rpy(roll, p, yaw), R, atol=1e-9)


def test_pose_rejects_reflections_and_scaled_rotations():
    for R in (np.diag([1.0, 1.0, -1.0]), 1.01 * np.eye(3), np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0, 0, 1]])):
        with pytest.raises(ValidationError, match="orthonormal"):
            Pose(R, np.zeros(3))
