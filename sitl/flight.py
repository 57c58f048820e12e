"""A smooth, timed flight over an inspection plan: the simulated vehicle's ground truth.

Construction (:func:`build_trajectory`):

1. The plan is resampled every ``PATH_STEP_M`` and its corners rounded by a Gaussian filter along the path
   (``corner_smoothing_m``; the ends are extended by point reflection so the start and end stay exact).
2. Speed along the path is limited by ``cruise_speed_m_s``, by the lateral acceleration on curves
   (``max_lateral_accel_m_s2``), by the yaw and pitch rates the camera aim needs (``max_yaw_rate_deg_s``),
   and by ``max_accel_m_s2`` along the path (forward/backward passes), from rest to rest.
3. Arc length over time ``s(t)`` on a 50 Hz grid is smoothed by a Gaussian in time (``time_smoothing_s``),
   so acceleration is continuous and jerk bounded; hold periods on the ground pad the start and end.
   With ``duration_s`` set (it includes the holds), the motion's time axis is scaled uniformly so the flight
   lasts that long (``Trajectory.time_scale``: < 1 compresses): speeds scale by ``1 / time_scale``,
   accelerations by ``1 / time_scale**2``. The limits above hold for the uncompressed flight.
4. Position, velocity and acceleration come from cubic splines of the path over ``s`` and of ``s`` over
   time (C2). Attitude: roll 0, yaw and pitch aim the camera at the plan's look-at target
   (:func:`sitl.inspection_plan.body_yaw_pitch_towards`), smoothed along the path; the angular rate is the
   exact derivative of that attitude. Specific force (what an accelerometer reads) is
   ``R_world_body^T (a_ned - g_ned)`` in FRD, e.g. ``(0, 0, -9.81)`` at rest.

The attitude is the camera-aim attitude, not a multirotor's thrust-tilt: at this flight's accelerations
(<= ~1 m/s^2) a real quadrotor would tilt a further <= 6 deg. The IMU record is consistent with it.

``view_gaps`` (yaw-away windows) add a smooth yaw offset over a time window (raised-cosine ramps).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d, minimum_filter1d

from companion.core.frames import CameraMount, FloatArray, Pose
from companion.errors import ValidationError, require_finite
from sitl.inspection_plan import InspectionPlan, body_yaw_pitch_towards

log = logging.getLogger(__name__)

GRAVITY_M_S2 = 9.80665
G_NED = np.array([0.0, 0.0, GRAVITY_M_S2])
PATH_STEP_M = 0.25
TIME_STEP_S = 0.02
LEVEL_NEAR_GROUND_M = 4.0
_USEC = 1_000_000


_STATE_VECTORS = (("pos_ned_m", 3), ("vel_ned_m_s", 3), ("q_wxyz", 4), ("ang_vel_frd_rad_s", 3), ("accel_frd_m_s2", 3))


@dataclass(frozen=True)
class VehicleState:
    """The vehicle at one instant (ground truth, or telemetry as the autopilot reports it).

    ``pos_ned_m`` (3,) world NED; ``vel_ned_m_s`` (3,); ``q_wxyz`` (4,) of ``R_world_body`` (FRD -> NED);
    ``ang_vel_frd_rad_s`` (3,) body rates; ``accel_frd_m_s2`` (3,) specific force in FRD including gravity
    (an accelerometer at rest reads ``(0, 0, -9.81)``).
    """

    time_usec: int
    pos_ned_m: FloatArray
    vel_ned_m_s: FloatArray
    q_wxyz: FloatArray
    ang_vel_frd_rad_s: FloatArray
    accel_frd_m_s2: FloatArray
    armed: bool
    in_air: bool

    def __post_init__(self) -> None:
        vals = []
        for name, n in _STATE_VECTORS:
            v = np.array(getattr(self, name), dtype=np.float64).reshape(-1)
            if v.shape != (n,):
                raise ValidationError(f"VehicleState.{name} must have {n} values, got {v.shape}")
            v.setflags(write=False)
            object.__setattr__(self, name, v)
            vals.append(v)
        if not np.isfinite(np.concatenate(vals)).all():
            bad = next(name for (name, _), v in zip(_STATE_VECTORS, vals, strict=True) if not np.isfinite(v).all())
            require_finite(f"VehicleState.{bad}", getattr(self, bad))
        object.__setattr__(self, "time_usec", int(self.time_usec))

    @property
    def T_world_body(self) -> Pose:
        return Pose.from_quat_wxyz(self.q_wxyz, self.pos_ned_m)


@dataclass(frozen=True)
class ViewGap:
    """A window (seconds from the flight's start) in which the vehicle yaws ``yaw_offset_deg`` away."""

    start_s: float
    end_s: float
    yaw_offset_deg: float = 180.0
    ramp_s: float = 2.0

    def __post_init__(self) -> None:
        require_finite("view gap", [self.start_s, self.end_s, self.yaw_offset_deg, self.ramp_s])
        if not 0.0 <= self.start_s < self.end_s:
            raise ValidationError(f"view gap needs 0 <= start_s < end_s, got {self.start_s}, {self.end_s}")
        if not 0.1 <= self.ramp_s <= (self.end_s - self.start_s) / 2.0:
            raise ValidationError(f"view gap ramp_s must be within [0.1, (end_s - start_s) / 2], got {self.ramp_s}")

    def offset_rad(self, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Yaw offset (rad) and its rate (rad/s) at times ``t_s`` (N,)."""
        a, b, r = self.start_s, self.end_s, self.ramp_s
        amp = np.radians(self.yaw_offset_deg)
        up = np.clip((t_s - a) / r, 0.0, 1.0)
        down = np.clip((b - t_s) / r, 0.0, 1.0)
        f_up, f_down = 0.5 - 0.5 * np.cos(np.pi * up), 0.5 - 0.5 * np.cos(np.pi * down)
        df_up = np.where((up > 0) & (up < 1), 0.5 * np.pi / r * np.sin(np.pi * up), 0.0)
        df_down = np.where((down > 0) & (down < 1), -0.5 * np.pi / r * np.sin(np.pi * down), 0.0)
        # up and down ramps never overlap (ramp_s <= half the window), so f = f_up * f_down is one of them
        return amp * f_up * f_down, amp * (df_up * f_down + f_up * df_down)


@dataclass(frozen=True)
class FlightOptions:
    """Dynamics limits and timing of the simulated flight (SI units, degrees)."""

    cruise_speed_m_s: float = 3.0
    max_accel_m_s2: float = 0.5
    max_lateral_accel_m_s2: float = 0.5
    max_yaw_rate_deg_s: float = 30.0
    corner_smoothing_m: float = 4.0
    time_smoothing_s: float = 0.4
    hold_start_s: float = 2.0
    hold_end_s: float = 2.0
    duration_s: float | None = None
    view_gaps: tuple[ViewGap, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        vals = [
            self.cruise_speed_m_s,
            self.max_accel_m_s2,
            self.max_lateral_accel_m_s2,
            self.max_yaw_rate_deg_s,
            self.corner_smoothing_m,
            self.time_smoothing_s,
            self.hold_start_s,
            self.hold_end_s,
        ]
        require_finite("flight options", vals)
        checks = [
            ("cruise_speed_m_s", self.cruise_speed_m_s, 0.2, 30.0),
            ("max_accel_m_s2", self.max_accel_m_s2, 0.05, 10.0),
            ("max_lateral_accel_m_s2", self.max_lateral_accel_m_s2, 0.05, 10.0),
            ("max_yaw_rate_deg_s", self.max_yaw_rate_deg_s, 1.0, 360.0),
            ("corner_smoothing_m", self.corner_smoothing_m, 0.0, 20.0),
            ("time_smoothing_s", self.time_smoothing_s, 0.0, 5.0),
            ("hold_start_s", self.hold_start_s, 0.0, 600.0),
            ("hold_end_s", self.hold_end_s, 0.0, 600.0),
        ]
        for name, v, lo, hi in checks:
            if not lo <= v <= hi:
                raise ValidationError(f"flight {name} must be within [{lo}, {hi}], got {v}")
        if self.duration_s is not None:
            require_finite("flight duration_s", self.duration_s)
            if not self.hold_start_s + self.hold_end_s + 1.0 <= self.duration_s <= 86400.0:
                raise ValidationError(
                    f"flight duration_s must be within [holds + 1 s, 86400], got {self.duration_s}"
                )


@dataclass(frozen=True)
class TrajectorySamples:
    """The ground truth at N times (arrays of the :class:`VehicleState` fields, leading dimension N)."""

    time_usec: NDArray[np.int64]
    pos_ned_m: FloatArray
    vel_ned_m_s: FloatArray
    q_wxyz: FloatArray
    ang_vel_frd_rad_s: FloatArray
    accel_frd_m_s2: FloatArray
    armed: NDArray[np.bool_]
    in_air: NDArray[np.bool_]

    def state(self, i: int) -> VehicleState:
        return VehicleState(
            int(self.time_usec[i]),
            self.pos_ned_m[i],
            self.vel_ned_m_s[i],
            self.q_wxyz[i],
            self.ang_vel_frd_rad_s[i],
            self.accel_frd_m_s2[i],
            bool(self.armed[i]),
            bool(self.in_air[i]),
        )


class CubicEval:
    """Value and first two derivatives of a :class:`CubicSpline` in one vectorised pass (clamped to its range)."""

    def __init__(self, sp: CubicSpline) -> None:
        self.x = np.asarray(sp.x, dtype=np.float64)
        c = np.asarray(sp.c, dtype=np.float64)
        self.c = c.reshape(4, c.shape[1], -1)  # (4, intervals, dims)
        self.scalar = c.ndim == 2

    def __call__(self, xq: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        xq = np.clip(xq, self.x[0], self.x[-1])
        i = np.clip(np.searchsorted(self.x, xq, side="right") - 1, 0, len(self.x) - 2)
        dx = (xq - self.x[i])[:, None]
        c0, c1, c2, c3 = self.c[0, i], self.c[1, i], self.c[2, i], self.c[3, i]
        val = ((c0 * dx + c1) * dx + c2) * dx + c3
        d1 = (3.0 * c0 * dx + 2.0 * c1) * dx + c2
        d2 = 6.0 * c0 * dx + 2.0 * c1
        if self.scalar:
            return val[:, 0], d1[:, 0], d2[:, 0]
        return val, d1, d2


def _smooth_fixed_ends(x: FloatArray, sigma: float) -> FloatArray:
    """Gaussian filter along axis 0 with point-reflected ends (keeps the end values and straight lines)."""
    if sigma <= 0.0 or len(x) < 3:
        return x.copy()
    n = min(len(x) - 1, int(np.ceil(4.0 * sigma)))
    head = 2.0 * x[0] - x[1 : n + 1][::-1]
    tail = 2.0 * x[-1] - x[-n - 1 : -1][::-1]
    y = gaussian_filter1d(np.concatenate([head, x, tail]), sigma, axis=0, mode="nearest")
    return y[n : n + len(x)]


def _resample_uniform(pts: FloatArray, step: float) -> tuple[FloatArray, FloatArray]:
    """Resample a polyline by arc length; returns (new points, original fractional index of each)."""
    d = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(d)])
    n = max(2, int(np.ceil(cum[-1] / step)) + 1)
    s = np.linspace(0.0, cum[-1], n)
    out = np.stack([np.interp(s, cum, pts[:, k]) for k in range(pts.shape[1])], axis=1)
    return out, np.interp(s, cum, np.arange(len(pts), dtype=np.float64))


class Trajectory:
    """Ground truth of the simulated flight; a pure function of time. Build with :func:`build_trajectory`.

    Before the start and after the end the vehicle rests on the ground (disarmed) at the start point.
    """

    def __init__(
        self,
        plan: InspectionPlan,
        mount: CameraMount,
        path: CubicSpline,
        yaw: CubicSpline,
        pitch: CubicSpline,
        s_of_t: CubicSpline,
        duration_usec: int,
        segment_of_s: tuple[FloatArray, NDArray[np.int64]],
        view_gaps: tuple[ViewGap, ...],
        ground_z_m: float,
        time_scale: float = 1.0,
    ) -> None:
        self.plan = plan
        self.mount = mount
        self._path, self._yaw, self._pitch = CubicEval(path), CubicEval(yaw), CubicEval(pitch)
        self._s = CubicEval(s_of_t)
        self._s_end = float(path.x[-1])
        self._duration_usec = int(duration_usec)
        self._segment_of_s = segment_of_s
        self._gaps = view_gaps
        self._ground_z = ground_z_m
        #: < 1 when the flight was compressed to the requested duration (speeds scale by 1 / time_scale)
        self.time_scale = float(time_scale)

    @property
    def duration_usec(self) -> int:
        return self._duration_usec

    @property
    def length_m(self) -> float:
        return self._s_end

    def sample(self, time_usec: NDArray[np.int64] | list[int]) -> TrajectorySamples:
        """Vectorised ground truth at the given times (µs from the flight's start)."""
        tu = np.asarray(time_usec, dtype=np.int64).reshape(-1)
        inside = (tu >= 0) & (tu <= self._duration_usec)
        t = np.clip(tu, 0, self._duration_usec).astype(np.float64) / _USEC
        s, sd, sdd = self._s(t)
        s = np.clip(s, 0.0, self._s_end)
        sd = np.where(inside, sd, 0.0)
        sdd = np.where(inside, sdd, 0.0)
        pos, dp, ddp = self._path(s)
        vel = dp * sd[:, None]
        acc = ddp * (sd**2)[:, None] + dp * sdd[:, None]
        yaw, dyaw, _ = self._yaw(s)
        pitch, dpitch, _ = self._pitch(s)
        yaw_rate, pitch_rate = dyaw * sd, dpitch * sd
        for g in self._gaps:
            off, doff = g.offset_rad(t)
            yaw = yaw + off
            yaw_rate = yaw_rate + np.where(inside, doff, 0.0)
        # R_world_body = Rz(yaw) Ry(pitch) (roll 0) and its quaternion qz(yaw) * qy(pitch)
        cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
        ch, sh, cq, sq = np.cos(yaw / 2), np.sin(yaw / 2), np.cos(pitch / 2), np.sin(pitch / 2)
        q = np.stack([ch * cq, -sh * sq, ch * sq, sh * cq], axis=1)
        q *= np.where(q[:, :1] < 0, -1.0, 1.0)
        # ZYX Euler rates with roll = 0: omega_FRD = (-yaw' sin(pitch), pitch', yaw' cos(pitch))
        omega = np.stack([-yaw_rate * sp, pitch_rate, yaw_rate * cp], axis=1)
        f = acc - G_NED[None, :]
        # f_FRD = R^T f_NED with R = [[cy cp, -sy, cy sp], [sy cp, cy, sy sp], [-sp, 0, cp]]
        f_frd = np.stack(
            [
                cy * cp * f[:, 0] + sy * cp * f[:, 1] - sp * f[:, 2],
                -sy * f[:, 0] + cy * f[:, 1],
                cy * sp * f[:, 0] + sy * sp * f[:, 1] + cp * f[:, 2],
            ],
            axis=1,
        )
        in_air = inside & (self._ground_z - pos[:, 2] > 0.1)
        return TrajectorySamples(tu, pos, vel, q, omega, f_frd, inside.copy(), in_air)

    def state_at(self, time_usec: int) -> VehicleState:
        """Ground truth at one time (µs from the flight's start)."""
        return self.sample([int(time_usec)]).state(0)

    def pose_at(self, time_usec: int) -> Pose:
        """``T_world_body`` at ``time_usec``."""
        return self.state_at(time_usec).T_world_body

    def camera_pose_at(self, time_usec: int) -> Pose:
        """``T_world_cam`` at ``time_usec`` (through the trajectory's camera mount)."""
        return self.pose_at(time_usec) @ self.mount.T_body_cam

    def segment_at(self, time_usec: int) -> str:
        """Name of the plan segment being flown at ``time_usec``."""
        t = float(np.clip(time_usec, 0, self._duration_usec)) / _USEC
        s = float(np.clip(self._s(np.array([t]))[0][0], 0.0, self._s_end))
        s_grid, idx = self._segment_of_s
        i = int(np.clip(np.searchsorted(s_grid, s, side="right") - 1, 0, len(idx) - 1))
        return self.plan.segments[int(idx[i])].name

    def max_speed_m_s(self) -> float:
        t = np.arange(0, self._duration_usec, 20_000, dtype=np.int64)
        return float(np.max(np.linalg.norm(self.sample(t).vel_ned_m_s, axis=1)))


def _speed_profile(
    v_lim: FloatArray, ds: float, a_max: float
) -> FloatArray:
    """Max speed along the path under ``v_lim``, from rest to rest, with |dv/dt| <= a_max."""
    v = v_lim.copy()
    v[0] = v[-1] = 0.0
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2.0 * a_max * ds))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2.0 * a_max * ds))
    return v


def build_trajectory(
    plan: InspectionPlan, options: FlightOptions | None = None, mount: CameraMount | None = None
) -> Trajectory:
    """Time the plan into a smooth flight (see the module docstring)."""
    o = options or FlightOptions()
    m = mount or CameraMount()
    smp = plan.sample(PATH_STEP_M)
    pts = _smooth_fixed_ends(smp.pos_ned_m, o.corner_smoothing_m / PATH_STEP_M)
    pts, src = _resample_uniform(pts, PATH_STEP_M)
    src_i = np.clip(np.round(src).astype(int), 0, len(smp.s_m) - 1)
    tgt = np.stack([np.interp(src, np.arange(len(smp.s_m)), smp.look_at_ned_m[:, k]) for k in range(3)], axis=1)
    tgt = _smooth_fixed_ends(tgt, 2.0 * o.corner_smoothing_m / PATH_STEP_M)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    keep = np.concatenate([[True], np.diff(s) > 1e-6])
    pts, tgt, s, src_i = pts[keep], tgt[keep], s[keep], src_i[keep]
    path = CubicSpline(s, pts, axis=0)

    yaw, pitch = body_yaw_pitch_towards(pts, tgt, m, plan.options.max_body_pitch_deg)
    yaw = np.unwrap(yaw)
    # level on the ground: the aim pitch fades in over the first and out over the last LEVEL_NEAR_GROUND_M
    fade = np.clip(np.minimum(s, s[-1] - s) / LEVEL_NEAR_GROUND_M, 0.0, 1.0)
    pitch = pitch * (0.5 - 0.5 * np.cos(np.pi * fade))
    sig = o.corner_smoothing_m / PATH_STEP_M
    yaw_s, pitch_s = _smooth_fixed_ends(yaw, sig), _smooth_fixed_ends(pitch, sig)
    yaw_sp, pitch_sp = CubicSpline(s, yaw_s), CubicSpline(s, pitch_s)

    # speed limits along the path (widened by a minimum filter so time smoothing cannot cut into them)
    ds = float(np.median(np.diff(s)))
    curv = np.linalg.norm(path(s, 2), axis=1)
    ang_rate = np.maximum(np.abs(yaw_sp(s, 1)), np.abs(pitch_sp(s, 1)))
    win = 2 * int(np.ceil(1.5 / ds)) + 1

    v_lim = np.full(len(s), o.cruise_speed_m_s)
    v_lim = np.minimum(v_lim, np.sqrt(o.max_lateral_accel_m_s2 / np.maximum(curv, 1e-9)))
    v_lim = np.minimum(v_lim, np.radians(o.max_yaw_rate_deg_s) / np.maximum(ang_rate, 1e-9))
    v_lim = minimum_filter1d(np.maximum(v_lim, 0.02), win, mode="nearest")
    v = _speed_profile(v_lim, ds, o.max_accel_m_s2)
    dt = 2.0 * np.diff(s) / np.maximum(v[1:] + v[:-1], 1e-6)
    t_motion = np.concatenate([[0.0], np.cumsum(dt)])
    holds = o.hold_start_s + o.hold_end_s
    T_nominal = float(t_motion[-1])
    time_scale = 1.0 if o.duration_s is None else (o.duration_s - holds) / T_nominal
    t_motion = t_motion * time_scale  # speeds scale by 1/time_scale, accelerations by 1/time_scale^2
    T_motion = float(t_motion[-1])

    # s(t) on a time grid: holds, motion (rescaled), holds; then smoothed in time
    n_motion = max(2, int(np.ceil(T_motion / TIME_STEP_S)) + 1)
    tg = np.linspace(0.0, T_motion, n_motion)
    s_t = np.interp(tg, t_motion, s)
    pad0 = int(np.ceil(o.hold_start_s / TIME_STEP_S))
    pad1 = int(np.ceil(o.hold_end_s / TIME_STEP_S))
    dt_grid = T_motion / (n_motion - 1)
    t_all = np.concatenate(
        [
            np.arange(pad0) * dt_grid,
            pad0 * dt_grid + tg,
            pad0 * dt_grid + T_motion + (np.arange(pad1) + 1) * dt_grid,
        ]
    )
    s_all = np.concatenate([np.zeros(pad0), s_t, np.full(pad1, s[-1])])
    if o.time_smoothing_s > 0:
        s_all = gaussian_filter1d(s_all, o.time_smoothing_s / dt_grid, mode="nearest")
    s_all = np.clip(s_all, 0.0, s[-1])
    # rescale time so the total matches the requested duration exactly (holds rounded to the grid)
    total = float(t_all[-1])
    if o.duration_s is not None:
        t_all = t_all * (o.duration_s / total)
        total = o.duration_s
    s_of_t = CubicSpline(t_all, s_all, bc_type="clamped")
    seg_idx = plan.sample(PATH_STEP_M).segment_index[src_i]
    traj = Trajectory(
        plan,
        m,
        path,
        yaw_sp,
        pitch_sp,
        s_of_t,
        int(round(total * _USEC)),
        (s, seg_idx.astype(np.int64)),
        o.view_gaps,
        float(plan.start_ned_m[2]),
        time_scale,
    )
    log.debug(
        "trajectory: %.0f m in %.1f s (nominal %.1f s at %.1f m/s; time scale %.3f)",
        s[-1],
        total,
        T_nominal + holds,
        o.cruise_speed_m_s,
        time_scale,
    )
    return traj
