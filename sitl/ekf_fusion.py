"""Emulated EKF2 external-vision fusion for the mock autopilot (closed-loop SITL).

The mock autopilot's ``state_fn`` gives the GPS/IMU navigation solution, drift included. PX4's EKF2,
given VISION_POSITION_ESTIMATE / ODOMETRY with EKF2_EV_CTRL set, fuses the vision position and yaw into
its state, so what it then publishes (LOCAL_POSITION_NED, ATTITUDE_QUATERNION ...) is corrected.
:class:`VisionFusion` reproduces that behaviour at the level a companion can observe:

- an error-state Kalman filter over a 4-vector ``[dN, dE, dD, dyaw]``: the correction to add to the
  navigation solution (position in metres, heading in radians about NED down);
- process noise lets the correction wander (the GPS/IMU error drifts);
- each GPS_RAW_INT the mock sends is a pseudo-measurement "correction = 0" with EKF2_GPS_P_NOISE, so GNSS
  and vision are weighted by their noise, as when EKF2 fuses both;
- each received estimate is a measurement of ``p_vision - p_nav(t)`` and ``yaw_vision - yaw_nav(t)``,
  with ``p_nav(t)`` the navigation state at the estimate's (TIMESYNC-mapped) timestamp, so the delay is
  compensated like EKF2's delayed fusion horizon;
- measurement noise from the message covariance (EKF2_EV_NOISE_MD = 0) or from EKF2_EVP_NOISE /
  EKF2_EVA_NOISE (= 1); unknown covariance (NaN) falls back to the parameters;
- innovation gating as EKF2: an estimate whose innovation test ratio ``y^2 / (gate^2 * S)`` exceeds 1 on
  any axis is rejected (gates EKF2_EVP_GATE, EKF2_EVA_GATE);
- a change of ``reset_counter`` resets the correction's uncertainty, so the next estimate is accepted
  without gating (EKF2 resets onto the vision estimate after an external reset).

Simplifications (deliberate; this is a test double for the autopilot's observable behaviour, not EKF2):
no velocity, attitude-tilt, IMU-bias or wind states; a heading correction rotates the attitude only
(positions are corrected additively, not re-rotated); MAV_FRAME_LOCAL_FRD odometry is treated as NED
(PX4 would estimate the frame rotation); MAV_FRAME_MOCAP_NED odometry is ignored, as PX4 ignores it;
fusion happens when the message arrives, using the navigation state at its timestamp, rather than on
a delayed time horizon; no vision velocity fusion; no EKF2_EV_POS_X/Y/Z sensor-offset lever arm.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from companion.core.frames import (
    euler_rpy_from_rotation,
    quat_wxyz_from_rotation,
    rotation_from_euler_rpy,
    rotation_from_quat_wxyz,
)
from companion.errors import ValidationError
from sitl.mock_autopilot import ReceivedEstimate, VehicleState

logger = logging.getLogger(__name__)

#: frames fused. PX4's ODOMETRY handler takes LOCAL_NED/ENU/FRD/FLU only: MAVSDK's MOCAP_NED (14, deprecated)
#: is dropped there, so it is dropped here too (counted in FusionStats.unsupported_frame).
_FUSED_FRAMES = {"MAV_FRAME_LOCAL_NED", "MAV_FRAME_LOCAL_FRD"}
#: indices of the diagonal (x, y, z, roll, pitch, yaw) in a row-major 6x6 upper triangle
_DIAG21 = (0, 6, 11, 15, 18, 20)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class FusionConfig:
    """Noise, gates and switches, named after the PX4 parameters they stand for."""

    fuse_horizontal: bool = True  # EKF2_EV_CTRL bit 0
    fuse_vertical: bool = True  # EKF2_EV_CTRL bit 1
    fuse_yaw: bool = True  # EKF2_EV_CTRL bit 3
    use_message_covariance: bool = True  # EKF2_EV_NOISE_MD == 0
    ev_pos_noise_m: float = 0.1  # EKF2_EVP_NOISE
    ev_yaw_noise_rad: float = 0.05  # EKF2_EVA_NOISE
    ev_pos_gate_sigma: float = 5.0  # EKF2_EVP_GATE
    ev_yaw_gate_sigma: float = 3.0  # EKF2_EVA_GATE
    fuse_gps: bool = True  # EKF2_GPS_CTRL bit 0
    gps_pos_noise_m: float = 0.5  # EKF2_GPS_P_NOISE
    min_pos_sigma_m: float = 0.01  # floor on the message's position sigma
    min_yaw_sigma_rad: float = 0.002
    pos_drift_m_per_sqrt_s: float = 0.05  # random walk of the correction (GPS/IMU drift)
    yaw_drift_rad_per_sqrt_s: float = 0.002
    initial_pos_sigma_m: float = 5.0
    initial_yaw_sigma_rad: float = 0.3

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if isinstance(v, float) and not (math.isfinite(v) and v >= 0.0):
                raise ValidationError(f"FusionConfig.{k} must be finite and >= 0, got {v}")

    @staticmethod
    def from_px4_params(params: Mapping[str, tuple[float, bool]] | Mapping[str, float]) -> FusionConfig:
        """Build from PX4 parameter values (``{name: value}`` or the mock's ``{name: (value, is_int)}``)."""

        def get(name: str, default: float) -> float:
            v = params.get(name, default)  # type: ignore[arg-type]
            return float(v[0] if isinstance(v, tuple) else v)

        ev_ctrl = int(get("EKF2_EV_CTRL", 15))
        return FusionConfig(
            fuse_horizontal=bool(ev_ctrl & 1), fuse_vertical=bool(ev_ctrl & 2), fuse_yaw=bool(ev_ctrl & 8),
            use_message_covariance=int(get("EKF2_EV_NOISE_MD", 0)) == 0,
            ev_pos_noise_m=get("EKF2_EVP_NOISE", 0.1), ev_yaw_noise_rad=get("EKF2_EVA_NOISE", 0.05),
            ev_pos_gate_sigma=get("EKF2_EVP_GATE", 5.0), ev_yaw_gate_sigma=get("EKF2_EVA_GATE", 3.0),
            fuse_gps=bool(int(get("EKF2_GPS_CTRL", 7)) & 1), gps_pos_noise_m=get("EKF2_GPS_P_NOISE", 0.5))


@dataclass(frozen=True)
class FusionStats:
    position_accepted: int = 0
    position_rejected: int = 0
    yaw_accepted: int = 0
    yaw_rejected: int = 0
    resets: int = 0
    no_nav_state: int = 0
    unsupported_frame: int = 0
    last_position_test_ratio: float = math.nan
    last_yaw_test_ratio: float = math.nan


class VisionFusion:
    """Error-state filter fusing vision estimates into the navigation solution. Thread-safe."""

    def __init__(self, config: FusionConfig | None = None) -> None:
        self.config = config or FusionConfig()
        c = self.config
        self._x = np.zeros(4)
        self._P = np.diag([c.initial_pos_sigma_m**2] * 3 + [c.initial_yaw_sigma_rad**2])
        self._t_usec: int | None = None
        self._reset_counter: int | None = None
        self._stats = FusionStats()
        self._lock = threading.Lock()

    # ---- read-out -------------------------------------------------------------------------------
    @property
    def correction_ned_m(self) -> np.ndarray:
        with self._lock:
            return self._x[:3].copy()

    @property
    def correction_yaw_rad(self) -> float:
        with self._lock:
            return float(self._x[3])

    @property
    def covariance(self) -> np.ndarray:
        with self._lock:
            return self._P.copy()

    @property
    def stats(self) -> FusionStats:
        with self._lock:
            return self._stats

    # ---- filter ---------------------------------------------------------------------------------
    def _predict(self, t_usec: int) -> None:
        if self._t_usec is not None and t_usec > self._t_usec:
            dt = (t_usec - self._t_usec) * 1e-6
            c = self.config
            self._P += np.diag([c.pos_drift_m_per_sqrt_s**2 * dt] * 3 + [c.yaw_drift_rad_per_sqrt_s**2 * dt])
        if self._t_usec is None or t_usec > self._t_usec:
            self._t_usec = t_usec

    def _update(self, idx: list[int], y: np.ndarray, R: np.ndarray, gate: float | None) -> tuple[bool, float]:
        """KF update on the state components ``idx`` with innovation ``y`` and noise ``R`` (diagonal)."""
        H = np.zeros((len(idx), 4))
        H[np.arange(len(idx)), idx] = 1.0
        S = H @ self._P @ H.T + np.diag(R)
        ratio = float(np.max(y**2 / (max(gate or 1.0, 1e-9) ** 2 * np.diag(S))))
        if gate is not None and ratio > 1.0:
            return False, ratio
        K = self._P @ H.T @ np.linalg.inv(S)
        self._x = self._x + K @ y
        I_KH = np.eye(4) - K @ H
        self._P = I_KH @ self._P @ I_KH.T + K @ np.diag(R) @ K.T  # Joseph form
        return True, ratio

    def on_gps(self, t_usec: int) -> None:
        """A GNSS fix was published: pull the correction towards zero with the GNSS noise."""
        with self._lock:
            self._predict(t_usec)
            if self.config.fuse_gps:
                g = self.config.gps_pos_noise_m
                self._update([0, 1, 2], -self._x[:3], np.array([g**2, g**2, (1.5 * g) ** 2]), None)

    def on_estimate(self, est: ReceivedEstimate, nav: VehicleState | None) -> None:
        """Fuse one received estimate; ``nav`` is the navigation state at ``est.synced_time_usec``."""
        c = self.config
        with self._lock:
            if nav is None:
                self._stats = replace(self._stats, no_nav_state=self._stats.no_nav_state + 1)
                return
            if est.frame not in _FUSED_FRAMES:
                if not self._stats.unsupported_frame:
                    logger.warning("emulated fusion: ignoring estimates in frame %s (PX4 does too)", est.frame)
                self._stats = replace(self._stats, unsupported_frame=self._stats.unsupported_frame + 1)
                return
            pos = np.asarray(est.pos_m, dtype=np.float64)
            if not np.all(np.isfinite(pos)) or not all(math.isfinite(v) for v in est.rpy_rad):
                return
            self._predict(est.arrival_time_usec)
            stats = self._stats
            if self._reset_counter is not None and est.reset_counter != self._reset_counter:
                self._P = np.diag([c.initial_pos_sigma_m**2] * 3 + [c.initial_yaw_sigma_rad**2])
                stats = replace(stats, resets=stats.resets + 1)
                gate_pos: float | None = None
                gate_yaw: float | None = None
            else:
                gate_pos, gate_yaw = c.ev_pos_gate_sigma, c.ev_yaw_gate_sigma
            first = self._reset_counter is None
            self._reset_counter = est.reset_counter
            if first:
                gate_pos = gate_yaw = None  # first estimate: nothing to gate against yet

            cov = np.asarray(est.covariance_21, dtype=np.float64)
            known = c.use_message_covariance and cov.shape == (21,) and bool(np.all(np.isfinite(cov[list(_DIAG21)])))
            # position
            axes = ([0, 1] if c.fuse_horizontal else []) + ([2] if c.fuse_vertical else [])
            if axes:
                if known:
                    var = np.maximum(cov[[_DIAG21[i] for i in axes]], c.min_pos_sigma_m**2)
                else:
                    var = np.full(len(axes), c.ev_pos_noise_m**2)
                z = pos[axes] - nav.pos_ned_m[axes]
                ok, ratio = self._update(axes, z - self._x[axes], var, gate_pos)
                stats = replace(stats, last_position_test_ratio=ratio,
                                position_accepted=stats.position_accepted + ok,
                                position_rejected=stats.position_rejected + (not ok))
            # yaw
            if c.fuse_yaw:
                yaw_nav = float(euler_rpy_from_rotation(rotation_from_quat_wxyz(nav.q_wxyz))[2])
                z_yaw = _wrap(est.rpy_rad[2] - yaw_nav)
                var_yaw = max(float(cov[20]), c.min_yaw_sigma_rad**2) if known else c.ev_yaw_noise_rad**2
                ok, ratio = self._update([3], np.array([_wrap(z_yaw - self._x[3])]), np.array([var_yaw]), gate_yaw)
                if ok:
                    self._x[3] = _wrap(self._x[3])
                stats = replace(stats, last_yaw_test_ratio=ratio, yaw_accepted=stats.yaw_accepted + ok,
                                yaw_rejected=stats.yaw_rejected + (not ok))
            self._stats = stats

    def correct(self, t_usec: int, nav: VehicleState) -> VehicleState:
        """The fused estimate: ``nav`` with the position and heading corrections applied."""
        with self._lock:
            self._predict(t_usec)
            d = self._x.copy()
        if not np.any(d):
            return nav
        R = rotation_from_euler_rpy(0.0, 0.0, float(d[3])) @ rotation_from_quat_wxyz(nav.q_wxyz)
        return replace(nav, pos_ned_m=nav.pos_ned_m + d[:3], q_wxyz=quat_wxyz_from_rotation(R))
