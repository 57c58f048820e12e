"""Frames, poses and quaternions: the one place that knows NED, FRD and camera axes.

Conventions (used by every other module):

- **World** is the autopilot's local NED frame (x north, y east, z down), metres.
- **Body** is FRD (x forward, y right, z down).
- **Camera** is OpenCV's optical frame (x right, y down, z forward along the optical axis).
- A pose named ``T_a_b`` maps points expressed in frame ``b`` into frame ``a``:
  ``p_a = T_a_b.apply(p_b) = R_a_b @ p_b + t_a_b``.  ``T_a_b @ T_b_c == T_a_c``.
- Quaternions are Hamilton, scalar first: ``q_wxyz``. ``q`` and ``-q`` are the same rotation.
  MAVLink's ``ATTITUDE_QUATERNION.q1..q4`` is ``q_wxyz`` of ``R_world_body`` (FRD -> NED).
- Times are integer microseconds (``time_usec``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from companion.errors import ValidationError, require_finite

FloatArray: TypeAlias = NDArray[np.float64]

#: Rotation taking camera-optical vectors to FRD body vectors for a camera looking straight ahead
#: (optical z = body forward, optical x = body right, optical y = body down).
R_FRD_OPTICAL: FloatArray = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _as_rotation_matrix(R: ArrayLike) -> FloatArray:
    Rm = np.asarray(R, dtype=np.float64)
    if Rm.shape != (3, 3):
        raise ValidationError(f"rotation matrix must be 3x3, got shape {Rm.shape}")
    return Rm


def _is_rotation(r: list[float], atol: float = 1e-6) -> bool:
    """``R^T R == I`` within ``atol`` (entrywise) and ``det R > 0`` for the row-major entries ``r`` of R."""
    a, b, c, d, e, f, g, h, i = r
    gram = (
        (a * a + d * d + g * g - 1.0, a * b + d * e + g * h, a * c + d * f + g * i),
        (b * b + e * e + h * h - 1.0, b * c + e * f + h * i, c * c + f * f + i * i - 1.0),
    )
    if not all(abs(x) <= atol for row in gram for x in row):
        return False
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) > 0.0


def quat_wxyz_normalized(q_wxyz: ArrayLike) -> FloatArray:
    """Unit quaternion (w, x, y, z) with ``w >= 0`` (canonical sign); rejects zero or non-finite input."""
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(4)
    require_finite("q_wxyz", q)
    n = float(np.linalg.norm(q))
    if n < 1e-9:
        raise ValidationError(f"q_wxyz has zero norm: {q.tolist()!r}")
    q = q / n
    return -q if q[0] < 0 else q


# The conversions below are closed forms on plain floats: they run on every telemetry message, published
# estimate and pose-graph step, where scipy's Rotation costs 50-200 us a call. Their tests check them
# against scipy.


def _matrix_from_unit_quat(w: float, x: float, y: float, z: float) -> FloatArray:
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def _unit_quat_from_matrix(R: FloatArray) -> tuple[float, float, float, float]:
    """(w, x, y, z), unit, ``w >= 0`` (Shepperd's method: the largest of w, x, y, z is found first)."""
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    tr = a + e + i
    if tr > 0.0:
        k = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * k, (h - f) / k, (c - g) / k, (d - b) / k
    elif a > e and a > i:
        k = 2.0 * math.sqrt(max(1.0 + a - e - i, 1e-300))
        w, x, y, z = (h - f) / k, 0.25 * k, (b + d) / k, (c + g) / k
    elif e > i:
        k = 2.0 * math.sqrt(max(1.0 + e - a - i, 1e-300))
        w, x, y, z = (c - g) / k, (b + d) / k, 0.25 * k, (f + h) / k
    else:
        k = 2.0 * math.sqrt(max(1.0 + i - a - e, 1e-300))
        w, x, y, z = (d - b) / k, (c + g) / k, (f + h) / k, 0.25 * k
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return w / n, x / n, y / n, z / n


def rotation_from_quat_wxyz(q_wxyz: ArrayLike) -> FloatArray:
    """3x3 rotation matrix of a (not necessarily unit) quaternion in w, x, y, z order."""
    w, x, y, z = quat_wxyz_normalized(q_wxyz).tolist()
    return _matrix_from_unit_quat(w, x, y, z)


def quat_wxyz_from_rotation(R: ArrayLike) -> FloatArray:
    """Unit quaternion (w, x, y, z), ``w >= 0``, of a rotation matrix."""
    Rm = _as_rotation_matrix(R)
    require_finite("rotation matrix", Rm)
    return np.array(_unit_quat_from_matrix(Rm))


def wrap_angle_rad(a):  # type: ignore[no-untyped-def]
    """Angle(s) in radians wrapped into [-pi, pi): a float, or a numpy array element-wise."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def quat_angle_rad(q1_wxyz: ArrayLike, q2_wxyz: ArrayLike) -> float:
    """Angle of the rotation between two quaternions, in radians, in [0, pi]; sign-invariant."""
    a = quat_wxyz_normalized(q1_wxyz)
    b = quat_wxyz_normalized(q2_wxyz)
    return rotation_angle_rad(rotation_from_quat_wxyz(a), rotation_from_quat_wxyz(b))


def rotation_angle_rad(R_a: ArrayLike, R_b: ArrayLike) -> float:
    """Angle of ``R_a^T R_b`` in radians, in [0, pi]."""
    Rd = _as_rotation_matrix(R_a).T @ _as_rotation_matrix(R_b)
    # via the quaternion: accurate near 0, unlike arccos((trace - 1) / 2)
    w, x, y, z = _unit_quat_from_matrix(Rd)
    return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), w)


def euler_rpy_from_rotation(R: ArrayLike) -> FloatArray:
    """Roll, pitch, yaw in radians (aerospace Z-Y-X convention, as MAVLink uses) of ``R_world_body``."""
    (a, b, _), (d, e, _), (g, h, i) = _as_rotation_matrix(R).tolist()
    if abs(g) < 1.0 - 1e-9:
        return np.array([math.atan2(h, i), math.asin(-g), math.atan2(d, a)])
    # gimbal lock (pitch +-90 deg): roll and yaw turn about the same axis; roll 0, as scipy does
    return np.array([0.0, -math.copysign(math.pi / 2, g), math.atan2(-b, e)])


def rotation_from_euler_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """``R_world_body`` from roll, pitch, yaw in radians (Z-Y-X, MAVLink convention)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def so3_exp(rotvec_rad: ArrayLike) -> FloatArray:
    """Rotation matrix of an axis-angle vector (radians)."""
    vx, vy, vz = np.asarray(rotvec_rad, dtype=np.float64).reshape(3).tolist()
    theta = math.sqrt(vx * vx + vy * vy + vz * vz)
    # sin(theta / 2) / theta, by its series where the division would lose digits
    k = math.sin(0.5 * theta) / theta if theta > 1e-4 else 0.5 - theta * theta / 48.0
    return _matrix_from_unit_quat(math.cos(0.5 * theta), k * vx, k * vy, k * vz)


def so3_log(R: ArrayLike) -> FloatArray:
    """Axis-angle vector (radians) of a rotation matrix."""
    w, x, y, z = _unit_quat_from_matrix(_as_rotation_matrix(R))
    s = math.sqrt(x * x + y * y + z * z)
    # theta / sin(theta / 2), by its series near 0 (w >= 0, so theta is in [0, pi])
    k = 2.0 * math.atan2(s, w) / s if s > 1e-8 else 2.0 / w
    return np.array([k * x, k * y, k * z])


@dataclass(frozen=True)
class Pose:
    """A rigid transform ``T_a_b`` (rotation ``R`` 3x3 and translation ``t`` in metres).

    Name instances after the frames they map: ``T_world_body``, ``T_body_cam``, ``T_world_cam``.
    """

    R: FloatArray = field(default_factory=lambda: np.eye(3))
    t: FloatArray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        R = _as_rotation_matrix(self.R)
        t = np.asarray(self.t, dtype=np.float64).reshape(3)
        # Poses are made tens of thousands of times a flight: the checks use plain float arithmetic on the
        # 9 entries (np.allclose and np.linalg.det cost ~80 us a pose).
        r = R.ravel().tolist()
        if not all(map(math.isfinite, r)):
            require_finite("pose rotation", R)
        if not all(map(math.isfinite, t.tolist())):
            require_finite("pose translation", t)
        if not _is_rotation(r):
            raise ValidationError("pose rotation is not orthonormal with det +1")
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    # ---- construction -------------------------------------------------------------------------
    @staticmethod
    def identity() -> Pose:
        return Pose()

    @staticmethod
    def from_quat_wxyz(q_wxyz: ArrayLike, t: ArrayLike) -> Pose:
        return Pose(rotation_from_quat_wxyz(q_wxyz), np.asarray(t, dtype=np.float64))

    @staticmethod
    def from_matrix(M: ArrayLike) -> Pose:
        Mm = np.asarray(M, dtype=np.float64)
        if Mm.shape != (4, 4):
            raise ValidationError(f"homogeneous transform must be 4x4, got shape {Mm.shape}")
        return Pose(Mm[:3, :3], Mm[:3, 3])

    @staticmethod
    def exp(xi: ArrayLike) -> Pose:
        """Pose from a 6-vector ``[rotvec_rad(3), translation_m(3)]`` (rotation and translation decoupled)."""
        v = np.asarray(xi, dtype=np.float64).reshape(6)
        return Pose(so3_exp(v[:3]), v[3:])

    # ---- accessors ----------------------------------------------------------------------------
    @property
    def q_wxyz(self) -> FloatArray:
        return quat_wxyz_from_rotation(self.R)

    def as_matrix(self) -> FloatArray:
        M = np.eye(4)
        M[:3, :3] = self.R
        M[:3, 3] = self.t
        return M

    # ---- group operations ---------------------------------------------------------------------
    def __matmul__(self, other: Pose) -> Pose:
        if not isinstance(other, Pose):
            return NotImplemented
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def inverse(self) -> Pose:
        Rt = self.R.T
        return Pose(Rt, -Rt @ self.t)

    def apply(self, points: ArrayLike) -> FloatArray:
        """Map points (shape (3,) or (N, 3)) from the source frame into the target frame."""
        p = np.asarray(points, dtype=np.float64)
        return p @ self.R.T + self.t

    def log(self) -> FloatArray:
        """Inverse of :meth:`exp`: ``[rotvec_rad, translation_m]``."""
        return np.concatenate([so3_log(self.R), self.t])

    def distance_to(self, other: Pose) -> tuple[float, float]:
        """(translation distance in metres, rotation angle in radians) between two poses."""
        return float(np.linalg.norm(self.t - other.t)), rotation_angle_rad(self.R, other.R)

    def is_close(self, other: Pose, atol_m: float = 1e-9, atol_rad: float = 1e-9) -> bool:
        dt, dr = self.distance_to(other)
        return dt <= atol_m and dr <= atol_rad


def pose_from_mavlink(q_wxyz: ArrayLike, pos_ned_m: ArrayLike) -> Pose:
    """``T_world_body`` from a MAVLink attitude quaternion (FRD->NED, w first) and a local NED position."""
    return Pose.from_quat_wxyz(q_wxyz, pos_ned_m)


def interpolate_pose(T0: Pose, T1: Pose, alpha: float) -> Pose:
    """Slerp the rotation and lerp the translation between two poses; ``alpha`` in [0, 1]."""
    from scipy.spatial.transform import Slerp

    rots = Rotation.from_matrix(np.stack([T0.R, T1.R]))
    R = Slerp([0.0, 1.0], rots)([float(alpha)]).as_matrix()[0]
    return Pose(R, (1.0 - alpha) * T0.t + alpha * T1.t)


@dataclass(frozen=True)
class CameraMount:
    """Where the camera sits on the body and where it looks.

    ``offset_frd_m`` is the optical centre in body FRD coordinates. ``pitch_deg`` tilts the optical axis
    up (positive) or down (negative) from body forward; ``yaw_deg`` turns it right (positive); ``roll_deg``
    rolls the image clockwise as seen from behind the camera.
    """

    offset_frd_m: tuple[float, float, float] = (0.1, 0.0, 0.05)
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    roll_deg: float = 0.0

    def __post_init__(self) -> None:
        require_finite("camera mount offset_frd_m", self.offset_frd_m)
        require_finite("camera mount angles", [self.pitch_deg, self.yaw_deg, self.roll_deg])
        if not -90.0 <= self.pitch_deg <= 90.0:
            raise ValidationError(f"camera mount pitch_deg must be within [-90, 90], got {self.pitch_deg}")

    @property
    def T_body_cam(self) -> Pose:
        """Maps camera-optical points to body FRD."""
        R_mount = Rotation.from_euler(
            "ZYX", [np.radians(self.yaw_deg), np.radians(self.pitch_deg), np.radians(self.roll_deg)]
        ).as_matrix()
        return Pose(R_mount @ R_FRD_OPTICAL, np.asarray(self.offset_frd_m, dtype=np.float64))


def camera_pose(T_world_body: Pose, T_body_cam: Pose) -> Pose:
    """``T_world_cam = T_world_body @ T_body_cam``."""
    return T_world_body @ T_body_cam


def body_pose_from_camera(T_world_cam: Pose, T_body_cam: Pose) -> Pose:
    """Inverse of :func:`camera_pose`: ``T_world_body = T_world_cam @ T_body_cam^-1``."""
    return T_world_cam @ T_body_cam.inverse()


def look_at(eye_ned_m: ArrayLike, target_ned_m: ArrayLike, up_ned: ArrayLike = (0.0, 0.0, -1.0)) -> Pose:
    """``T_world_cam`` of a camera at ``eye`` looking at ``target`` with image-up towards ``up_ned``."""
    eye = np.asarray(eye_ned_m, dtype=np.float64)
    z = np.asarray(target_ned_m, dtype=np.float64) - eye
    nz = np.linalg.norm(z)
    if nz < 1e-9:
        raise ValidationError("look_at: eye and target coincide")
    z = z / nz
    up = np.asarray(up_ned, dtype=np.float64)
    x = np.cross(-up, z)  # image right = (down) x forward ... y(down) cross z = x
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(np.array([1.0, 0.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return Pose(np.stack([x, y, z], axis=1), eye)


# ---- geodetic -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GeodeticPoint:
    """WGS-84 latitude/longitude in degrees and altitude in metres (ellipsoid, as pymap3d expects)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        require_finite("geodetic point", [self.lat_deg, self.lon_deg, self.alt_m])
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValidationError(f"lat_deg must be within [-90, 90], got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValidationError(f"lon_deg must be within [-180, 180], got {self.lon_deg}")


def geodetic_to_ned(point: GeodeticPoint, home: GeodeticPoint) -> FloatArray:
    """Local NED coordinates in metres of ``point`` about ``home`` (pymap3d, WGS-84)."""
    import pymap3d

    n, e, d = pymap3d.geodetic2ned(point.lat_deg, point.lon_deg, point.alt_m, home.lat_deg, home.lon_deg, home.alt_m)
    return np.array([n, e, d], dtype=np.float64)


def ned_to_geodetic(pos_ned_m: ArrayLike, home: GeodeticPoint) -> GeodeticPoint:
    """Inverse of :func:`geodetic_to_ned`."""
    import pymap3d

    n, e, d = np.asarray(pos_ned_m, dtype=np.float64).reshape(3)
    lat, lon, alt = pymap3d.ned2geodetic(n, e, d, home.lat_deg, home.lon_deg, home.alt_m)
    return GeodeticPoint(float(lat), float(lon), float(alt))
