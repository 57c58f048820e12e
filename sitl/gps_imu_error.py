"""The GPS/IMU error model: what the autopilot reports, given the ground truth.

Telemetry = ground truth + errors, each a pure function of time (every random process is pre-sampled on
a fixed time grid from the seed and interpolated), so a live run and an offline run of the same scenario
and seed see identical telemetry whatever times they query:

- **Position drift** (the paper's progressive error): an integrated random walk in NED (a random velocity
  bias, integrated), starting at 0 and scaled so its magnitude is exactly ``position_drift_m`` at
  ``drift_reach_s`` (direction and shape from the seed); vertical wander weighted by ``vertical_drift_ratio``.
  Cubic interpolation on a ``DRIFT_STEP_S`` grid; the reported velocity includes the drift's rate.
- **Heading drift**: the same kind of process on yaw (a gyro bias, integrated), ``heading_drift_deg`` in
  magnitude at ``drift_reach_s``; roll/pitch drift likewise, ``tilt_drift_deg`` (accelerometer-levelled,
  so small). Applied in the world frame: ``R_tel = R_drift R_true``. Slow: GPS noise never reaches attitude.
- **GPS white noise** on position (``gps_noise_m`` standard deviation per NED axis) and velocity
  (``vel_noise_m_s``), new values at ``gps_rate_hz``, blended between samples with variance-preserving
  weights (continuous, the same standard deviation at every instant).
- **IMU noise**: white noise on the body rates and the specific force, new values at ``imu_rate_hz``
  (held between), and a tiny white attitude noise (``attitude_noise_deg``).

Beyond the grid's horizon (``horizon_s``, default twice ``drift_reach_s`` plus a minute) the drifts hold
their last value and the white noises repeat from the start of the grid.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from companion.core.frames import FloatArray
from companion.errors import ValidationError, require_finite
from sitl.flight import CubicEval, TrajectorySamples, VehicleState

log = logging.getLogger(__name__)

DRIFT_STEP_S = 0.5
_USEC = 1_000_000


@dataclass(frozen=True)
class ErrorConfig:
    """Sizes of the GPS/IMU errors (metres, degrees, seconds; noises are 1-sigma)."""

    position_drift_m: float = 2.5
    heading_drift_deg: float = 2.5
    tilt_drift_deg: float = 0.3
    drift_reach_s: float = 90.0
    vertical_drift_ratio: float = 0.5
    gps_noise_m: float = 0.4
    gps_rate_hz: float = 5.0
    vel_noise_m_s: float = 0.05
    attitude_noise_deg: float = 0.02
    gyro_noise_rad_s: float = 0.002
    accel_noise_m_s2: float = 0.03
    imu_rate_hz: float = 250.0
    horizon_s: float | None = None

    def __post_init__(self) -> None:
        vals = [
            self.position_drift_m,
            self.heading_drift_deg,
            self.tilt_drift_deg,
            self.drift_reach_s,
            self.vertical_drift_ratio,
            self.gps_noise_m,
            self.gps_rate_hz,
            self.vel_noise_m_s,
            self.attitude_noise_deg,
            self.gyro_noise_rad_s,
            self.accel_noise_m_s2,
            self.imu_rate_hz,
        ]
        require_finite("error model", vals)
        checks = [
            ("position_drift_m", self.position_drift_m, 0.0, 1000.0),
            ("heading_drift_deg", self.heading_drift_deg, 0.0, 180.0),
            ("tilt_drift_deg", self.tilt_drift_deg, 0.0, 45.0),
            ("drift_reach_s", self.drift_reach_s, 1.0, 86400.0),
            ("vertical_drift_ratio", self.vertical_drift_ratio, 0.0, 10.0),
            ("gps_noise_m", self.gps_noise_m, 0.0, 100.0),
            ("gps_rate_hz", self.gps_rate_hz, 0.1, 100.0),
            ("vel_noise_m_s", self.vel_noise_m_s, 0.0, 10.0),
            ("attitude_noise_deg", self.attitude_noise_deg, 0.0, 10.0),
            ("gyro_noise_rad_s", self.gyro_noise_rad_s, 0.0, 10.0),
            ("accel_noise_m_s2", self.accel_noise_m_s2, 0.0, 50.0),
            ("imu_rate_hz", self.imu_rate_hz, 1.0, 2000.0),
        ]
        for name, v, lo, hi in checks:
            if not lo <= v <= hi:
                raise ValidationError(f"error model {name} must be within [{lo}, {hi}], got {v}")
        if self.horizon_s is not None:
            require_finite("error model horizon_s", self.horizon_s)
            if not self.drift_reach_s <= self.horizon_s <= 7 * 86400.0:
                raise ValidationError(
                    f"error model horizon_s must be within [drift_reach_s, 604800], got {self.horizon_s}"
                )

    @property
    def horizon(self) -> float:
        return self.horizon_s if self.horizon_s is not None else 2.0 * self.drift_reach_s + 60.0


def _integrated_random_walk(rng: np.random.Generator, n: int, dims: int) -> FloatArray:
    """(n, dims) integrated random walk on a unit grid, 0 with zero rate at index 0."""
    v = np.cumsum(rng.standard_normal((n, dims)), axis=0)
    v -= v[0]
    p = np.cumsum(v, axis=0)
    return p - p[0]


def _scaled_to(p: FloatArray, i_ref: int, magnitude: float, weights: FloatArray | None = None) -> FloatArray:
    """Scale a process so that ``|p[i_ref]|`` (optionally weighted per axis) equals ``magnitude``."""
    if weights is not None:
        p = p * weights[None, :]
    n = float(np.linalg.norm(p[i_ref]))
    if magnitude == 0.0 or n < 1e-12:
        return np.zeros_like(p)
    return p * (magnitude / n)


class _WhiteNoise:
    """Unit-free white noise sampled at ``rate_hz``; ``blend`` = variance-preserving interpolation, else hold."""

    def __init__(self, rng: np.random.Generator, horizon_s: float, rate_hz: float, dims: int, blend: bool) -> None:
        self.rate = rate_hz
        self.n = int(np.ceil(horizon_s * rate_hz)) + 2
        self.values = rng.standard_normal((self.n, dims))
        self.blend = blend

    def __call__(self, t_s: FloatArray) -> FloatArray:
        x = t_s * self.rate
        i = np.floor(x).astype(np.int64)
        if not self.blend:
            return self.values[np.mod(i, self.n)]
        f = (x - i)[:, None]
        w0, w1 = np.cos(0.5 * np.pi * f), np.sin(0.5 * np.pi * f)  # w0^2 + w1^2 = 1
        return w0 * self.values[np.mod(i, self.n)] + w1 * self.values[np.mod(i + 1, self.n)]


def _quat_from_rotvec(rv: FloatArray) -> FloatArray:
    """(N, 4) w, x, y, z of (N, 3) rotation vectors."""
    ang = np.linalg.norm(rv, axis=1)
    half = 0.5 * ang
    # sin(half)/ang with its limit 1/2 at 0
    k = np.where(ang > 1e-12, np.sin(half) / np.maximum(ang, 1e-300), 0.5 - ang**2 / 48.0)
    return np.concatenate([np.cos(half)[:, None], rv * k[:, None]], axis=1)


def _quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product of (N, 4) w, x, y, z quaternions."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=1,
    )


@dataclass(frozen=True)
class TelemetryError:
    """The errors at N times: position drift (N, 3) m, heading drift (N,) rad, total position error (N, 3) m."""

    drift_ned_m: FloatArray
    heading_drift_rad: FloatArray
    position_error_ned_m: FloatArray


class ErrorModel:
    """Corrupts ground truth into telemetry, deterministically for ``seed`` (see the module docstring)."""

    def __init__(self, config: ErrorConfig | None = None, seed: int = 0) -> None:
        self.config = c = config or ErrorConfig()
        self.seed = int(seed)
        horizon = c.horizon
        n = int(np.ceil(horizon / DRIFT_STEP_S)) + 1
        t_grid = np.arange(n) * DRIFT_STEP_S
        i_ref = int(round(c.drift_reach_s / DRIFT_STEP_S))

        def rng(k: int) -> np.random.Generator:  # one independent stream per process
            return np.random.default_rng([self.seed, k])

        weights = np.array([1.0, 1.0, c.vertical_drift_ratio])
        pos = _scaled_to(_integrated_random_walk(rng(1), n, 3), i_ref, c.position_drift_m, weights)
        yaw = _scaled_to(_integrated_random_walk(rng(2), n, 1), i_ref, np.radians(c.heading_drift_deg))
        tilt = _scaled_to(_integrated_random_walk(rng(3), n, 2), i_ref, np.radians(c.tilt_drift_deg))
        self._t_end = float(t_grid[-1])
        self._drift = CubicEval(CubicSpline(t_grid, pos, axis=0, bc_type="clamped"))
        # attitude drift as a rotation vector in the world frame: (about north, about east, about down = yaw)
        self._att = CubicEval(CubicSpline(t_grid, np.concatenate([tilt, yaw], axis=1), axis=0, bc_type="clamped"))
        self._gps = _WhiteNoise(rng(4), horizon, c.gps_rate_hz, 3, blend=True)
        self._vel = _WhiteNoise(rng(5), horizon, c.gps_rate_hz, 3, blend=True)
        self._att_noise = _WhiteNoise(rng(6), horizon, c.imu_rate_hz, 3, blend=False)
        self._gyro = _WhiteNoise(rng(7), horizon, c.imu_rate_hz, 3, blend=False)
        self._accel = _WhiteNoise(rng(8), horizon, c.imu_rate_hz, 3, blend=False)

    # ---- the error processes ---------------------------------------------------------------------
    def errors_at(self, time_usec: np.ndarray | list[int]) -> TelemetryError:
        """Drift and total position error at the given times (for plots and checks)."""
        t = np.asarray(time_usec, dtype=np.float64).reshape(-1) / _USEC
        drift, _ = self._drift_at(t)
        yaw = self._att(t)[0][:, 2]
        return TelemetryError(drift, yaw, drift + self.config.gps_noise_m * self._gps(np.maximum(t, 0.0)))

    def _drift_at(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        drift, rate, _ = self._drift(t)  # clamped to the grid: holds before 0 and after the horizon
        return drift, np.where(((t >= 0.0) & (t <= self._t_end))[:, None], rate, 0.0)

    # ---- corruption ------------------------------------------------------------------------------
    def corrupt_samples(self, truth: TrajectorySamples) -> TrajectorySamples:
        """Telemetry for N ground-truth samples (vectorised :meth:`corrupt`)."""
        c = self.config
        t = np.maximum(truth.time_usec.astype(np.float64) / _USEC, 0.0)
        drift, drift_rate = self._drift_at(t)
        pos = truth.pos_ned_m + drift + c.gps_noise_m * self._gps(t)
        vel = truth.vel_ned_m_s + drift_rate + c.vel_noise_m_s * self._vel(t)
        rv = self._att(t)[0] + np.radians(c.attitude_noise_deg) * self._att_noise(t)
        q_wxyz = _quat_mul(_quat_from_rotvec(rv), truth.q_wxyz)  # world-frame error: R_err R_true
        q_wxyz /= np.linalg.norm(q_wxyz, axis=1, keepdims=True)
        q_wxyz *= np.where(q_wxyz[:, :1] < 0, -1.0, 1.0)
        gyro = truth.ang_vel_frd_rad_s + c.gyro_noise_rad_s * self._gyro(t)
        accel = truth.accel_frd_m_s2 + c.accel_noise_m_s2 * self._accel(t)
        return TrajectorySamples(
            truth.time_usec.copy(), pos, vel, q_wxyz, gyro, accel, truth.armed.copy(), truth.in_air.copy()
        )

    def corrupt(self, state: VehicleState) -> VehicleState:
        """Telemetry as the autopilot would report it for the ground-truth ``state`` (pure in time)."""
        s = TrajectorySamples(
            np.array([state.time_usec], dtype=np.int64),
            state.pos_ned_m[None, :],
            state.vel_ned_m_s[None, :],
            state.q_wxyz[None, :],
            state.ang_vel_frd_rad_s[None, :],
            state.accel_frd_m_s2[None, :],
            np.array([state.armed]),
            np.array([state.in_air]),
        )
        return self.corrupt_samples(s).state(0)
