"""Emulated EKF2 external-vision fusion for the mock autopilot (closed-loop SITL).

The mock autopilot's ``state_fn`` gives the GPS/IMU navigation solution, drift included. PX4's EKF2, given
VISION_POSITION_ESTIMATE / ODOMETRY with EKF2_EV_CTRL set, fuses the vision position and yaw into its state, so
what it then publishes (LOCAL_POSITION_NED, ATTITUDE_QUATERNION, ODOMETRY ...) holds what the companion sent.
:class:`VisionFusion` reproduces that at the level a companion can observe. What it models, and the PX4 v1.14+
behaviour each part stands for (``src/modules/ekf2/EKF/aid_sources/external_vision/ev_*_control.cpp``; the
parameters are read by :meth:`FusionConfig.from_px4_params`):

- **An error state** ``[dN, dE, dD, dyaw]`` on top of a *base* navigation solution: the correction EKF2's
  vision fusion has added. Its process noise lets it wander as the GPS/IMU error drifts.
- **GNSS** (EKF2_GPS_CTRL): with bit 0 (lon/lat) each GPS_RAW_INT fix pulls the horizontal correction to 0 with
  EKF2_GPS_P_NOISE, bit 1 the vertical one (EKF2_HGT_REF = 1, GNSS height). Without bit 0 (**profile C** of
  deploy/PX4.md, EKF2_GPS_CTRL = 6) the horizontal base is the navigation *velocity* integrated (EKF2 then has
  GNSS velocity, bit 2, but no absolute horizontal position): vision is the only horizontal position source.
- **The EV position bias estimator** PX4 runs while GNSS is the reference for an axis (``ev_pos_control.cpp``:
  ``_ev_pos_b_est``; horizontal with GNSS lon/lat, vertical unless EKF2_HGT_REF = 3): at the start of fusion and
  at every ``reset_counter`` change the bias is set to EV - EKF, then it follows the EV - EKF difference with a
  process noise of 0.13 m/s/sqrt(Hz) (internal, not a parameter); EKF2 fuses EV - bias, its noise floored at
  EKF2_GPS_P_NOISE. So in profile B PX4's position stays GNSS-anchored: the bias absorbs the app's corrections.
- **EV yaw** (bit 3) has no bias estimator: fused as an absolute heading; at the start and at every
  ``reset_counter`` change the yaw is *reset* to the estimate's (a step, counted in :attr:`yaw_reset_count`).
- **Horizontal reset** without GNSS lon/lat (profile C): the start of fusion and every ``reset_counter`` change
  reset the horizontal position to the estimate (a step, counted in :attr:`position_reset_count`).
- **A delayed fusion horizon**: EKF2 fuses each sensor at its own time on a horizon behind the IMU (its length
  the largest sensor delay: EKF2_GPS_DELAY, 110 ms by default, or EKF2_EV_DELAY), with the sample's time less
  EKF2_EV_DELAY, against the state of that time; an output predictor carries it to the present and lets the
  output follow the corrections with the time constant EKF2_TAU_POS (0.25 s). Here: measurements wait in a
  queue until the horizon reaches them, are fused against the base at their time, and the published correction
  follows the state's through a first-order lag of EKF2_TAU_POS (resets are applied to the output at once, as
  EKF2's reset deltas are).
- **Heading corrections move the position** where nothing holds the velocity: EKF2 integrates the IMU's
  velocity increments in the corrected heading; with GNSS velocity fused (EKF2_GPS_CTRL bit 2, profiles B and
  C) the velocity stays GNSS's and the position does not turn. Without it the correction's position part grows
  as ``(Rz(dyaw) - I) v`` (rotating the motion about the vehicle, not about the origin).
- Innovation gating (EKF2_EVP_GATE, EKF2_EVA_GATE: a test ratio ``y^2 / (gate^2 S)`` above 1 rejects), noise
  from the message covariance (EKF2_EV_NOISE_MD = 0) floored at EKF2_EVP_NOISE / EKF2_EVA_NOISE, or the
  parameters (= 1); MAV_FRAME_MOCAP_NED odometry ignored, as PX4 ignores it.

Simplifications left (they do not change what the loop sees): no velocity, tilt, IMU-bias or wind states (the
correction's cross-covariances with them are what EKF2 also spreads an EV innovation through); MAV_FRAME_LOCAL_FRD
is treated as NED (PX4 would estimate the frame's rotation); no vision velocity; no EKF2_EV_POS_X/Y/Z lever arm.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from companion.core.frames import (
    euler_rpy_from_rotation,
    quat_wxyz_from_rotation,
    rotation_from_euler_rpy,
    rotation_from_quat_wxyz,
    wrap_angle_rad,
)
from companion.errors import ValidationError
from sitl.mavlink_records import ReceivedEstimate, VehicleState

logger = logging.getLogger(__name__)

#: frames fused. PX4's ODOMETRY handler takes LOCAL_NED/ENU/FRD/FLU only: MAVSDK's MOCAP_NED (14, deprecated)
#: is dropped there, so it is dropped here too (counted in FusionStats.unsupported_frame).
_FUSED_FRAMES = {"MAV_FRAME_LOCAL_NED", "MAV_FRAME_LOCAL_FRD"}
#: indices of the diagonal (x, y, z, roll, pitch, yaw) in a row-major 6x6 upper triangle
_DIAG21 = (0, 6, 11, 15, 18, 20)
#: deploy/PX4.md's profiles: A monitor (nothing fused), B GNSS-anchored, C turbine-anchored (no GNSS lon/lat)
PX4_PROFILES: dict[str, dict[str, tuple[float, bool]]] = {
    "A": {"EKF2_EV_CTRL": (0, True), "EKF2_GPS_CTRL": (7, True), "EKF2_HGT_REF": (1, True)},
    "B": {"EKF2_EV_CTRL": (11, True), "EKF2_GPS_CTRL": (7, True), "EKF2_HGT_REF": (1, True)},
    "C": {"EKF2_EV_CTRL": (11, True), "EKF2_GPS_CTRL": (6, True), "EKF2_HGT_REF": (1, True)},
}


def _yaw(q_wxyz: np.ndarray) -> float:
    return float(euler_rpy_from_rotation(rotation_from_quat_wxyz(q_wxyz))[2])


@dataclass(frozen=True)
class FusionConfig:
    """Noise, gates, delays and switches, named after the PX4 parameters they stand for."""

    fuse_horizontal: bool = True  # EKF2_EV_CTRL bit 0
    fuse_vertical: bool = True  # EKF2_EV_CTRL bit 1
    fuse_yaw: bool = True  # EKF2_EV_CTRL bit 3
    use_message_covariance: bool = True  # EKF2_EV_NOISE_MD == 0
    ev_pos_noise_m: float = 0.1  # EKF2_EVP_NOISE
    ev_yaw_noise_rad: float = 0.05  # EKF2_EVA_NOISE
    ev_pos_gate_sigma: float = 5.0  # EKF2_EVP_GATE
    ev_yaw_gate_sigma: float = 3.0  # EKF2_EVA_GATE
    fuse_gps: bool = True  # EKF2_GPS_CTRL bit 0 (lon/lat)
    fuse_gps_height: bool = True  # EKF2_GPS_CTRL bit 1 with EKF2_HGT_REF = 1
    fuse_gps_velocity: bool = True  # EKF2_GPS_CTRL bit 2
    vision_height_reference: bool = False  # EKF2_HGT_REF == 3
    gps_pos_noise_m: float = 0.5  # EKF2_GPS_P_NOISE
    ev_delay_s: float = 0.0  # EKF2_EV_DELAY
    gps_delay_s: float = 0.11  # EKF2_GPS_DELAY
    tau_pos_s: float = 0.25  # EKF2_TAU_POS (output predictor)
    ev_bias_nsd_m_s_sqrt_hz: float = 0.13  # ev_pos_control.cpp bias estimator process noise (internal)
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

    @property
    def horizon_s(self) -> float:
        """Length of the delayed fusion horizon: the largest sensor delay."""
        return max(self.ev_delay_s, self.gps_delay_s)

    @staticmethod
    def from_px4_params(params: Mapping[str, tuple[float, bool]] | Mapping[str, float]) -> FusionConfig:
        """Build from PX4 parameter values (``{name: value}`` or the mock's ``{name: (value, is_int)}``)."""

        def get(name: str, default: float) -> float:
            v = params.get(name, default)  # type: ignore[arg-type]
            return float(v[0] if isinstance(v, tuple) else v)

        ev_ctrl = int(get("EKF2_EV_CTRL", 15))
        gps_ctrl = int(get("EKF2_GPS_CTRL", 7))
        hgt_ref = int(get("EKF2_HGT_REF", 1))
        return FusionConfig(
            fuse_horizontal=bool(ev_ctrl & 1), fuse_vertical=bool(ev_ctrl & 2), fuse_yaw=bool(ev_ctrl & 8),
            use_message_covariance=int(get("EKF2_EV_NOISE_MD", 0)) == 0,
            ev_pos_noise_m=get("EKF2_EVP_NOISE", 0.1), ev_yaw_noise_rad=get("EKF2_EVA_NOISE", 0.05),
            ev_pos_gate_sigma=get("EKF2_EVP_GATE", 5.0), ev_yaw_gate_sigma=get("EKF2_EVA_GATE", 3.0),
            fuse_gps=bool(gps_ctrl & 1), fuse_gps_height=bool(gps_ctrl & 2) and hgt_ref == 1,
            fuse_gps_velocity=bool(gps_ctrl & 4), vision_height_reference=hgt_ref == 3,
            gps_pos_noise_m=get("EKF2_GPS_P_NOISE", 0.5), ev_delay_s=get("EKF2_EV_DELAY", 0.0) / 1000.0,
            gps_delay_s=get("EKF2_GPS_DELAY", 110.0) / 1000.0)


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


@dataclass(frozen=True)
class _NavSample:
    t_usec: int
    base_ned_m: np.ndarray  # the base position (navigation solution, or its velocity integrated)
    yaw_rad: float
    vel_ned_m_s: np.ndarray | None = None  # the navigation velocity (to re-integrate the base, profile C)


class VisionFusion:
    """EKF2's vision fusion as the companion sees it (module docstring). Thread-safe.

    The mock calls :meth:`correct` on every state it samples (which also runs the delayed horizon),
    :meth:`on_gps` on every GPS_RAW_INT it sends and :meth:`on_estimate` on every estimate it receives.
    """

    def __init__(self, config: FusionConfig | None = None) -> None:
        self.config = config or FusionConfig()
        c = self.config
        self._x = np.zeros(4)  # the filter's correction at the fusion horizon
        self._P = np.diag([c.initial_pos_sigma_m**2] * 3 + [c.initial_yaw_sigma_rad**2])
        self._out = np.zeros(4)  # the correction the output predictor publishes
        self._bias = np.zeros(3)  # EV position bias (GNSS-referenced axes)
        self._bias_var = np.full(3, math.inf)
        self._t_usec: int | None = None  # time of the filter state (the horizon)
        self._t_out_usec: int | None = None
        self._reset_counter: int | None = None
        self._queue: list[tuple[int, int, ReceivedEstimate | None]] = []  # (time, order, estimate | None = GNSS)
        self._order = 0
        self._hist: deque[_NavSample] = deque(maxlen=2000)
        self._base_h: np.ndarray | None = None  # integrated horizontal position (no GNSS lon/lat)
        self._last_nav: VehicleState | None = None
        self._stats = FusionStats()
        self.position_reset_count = 0
        self.yaw_reset_count = 0
        self._lock = threading.Lock()

    # ---- read-out -------------------------------------------------------------------------------
    @property
    def correction_ned_m(self) -> np.ndarray:
        """The published position correction (the output predictor's)."""
        with self._lock:
            return self._out[:3].copy()

    @property
    def correction_yaw_rad(self) -> float:
        with self._lock:
            return float(self._out[3])

    @property
    def ev_position_bias_m(self) -> np.ndarray:
        with self._lock:
            return self._bias.copy()

    @property
    def covariance(self) -> np.ndarray:
        with self._lock:
            return self._P.copy()

    @property
    def stats(self) -> FusionStats:
        with self._lock:
            return self._stats

    @property
    def reset_counter(self) -> int:
        """What PX4 puts in ODOMETRY.reset_counter: its position and attitude resets, modulo 256."""
        with self._lock:
            return (self.position_reset_count + self.yaw_reset_count) % 256

    # ---- inputs ---------------------------------------------------------------------------------
    def on_gps(self, t_usec: int) -> None:
        """A GNSS fix of the navigation state at ``t_usec`` was published: queue it for the horizon."""
        with self._lock:
            self._push(t_usec, None)

    def on_estimate(self, est: ReceivedEstimate, nav: VehicleState | None = None) -> None:
        """Queue one received estimate for the horizon, at its synced time less EKF2_EV_DELAY (``nav`` unused:
        the navigation state at that time comes from :meth:`correct`'s history)."""
        del nav
        with self._lock:
            if est.frame not in _FUSED_FRAMES:
                if not self._stats.unsupported_frame:
                    logger.warning("emulated fusion: ignoring estimates in frame %s (PX4 does too)", est.frame)
                self._stats = replace(self._stats, unsupported_frame=self._stats.unsupported_frame + 1)
                return
            if not (all(math.isfinite(v) for v in est.pos_m) and all(math.isfinite(v) for v in est.rpy_rad)):
                return
            self._push(est.synced_time_usec - int(self.config.ev_delay_s * 1e6), est)

    def inject_reset(self, d_pos_ned_m: np.ndarray | tuple[float, float, float], d_yaw_rad: float = 0.0) -> None:
        """An EKF state reset of its own (e.g. onto GNSS after a glitch): a step in the output, counted as PX4
        counts it (``reset_counter`` in ODOMETRY changes)."""
        d = np.asarray(d_pos_ned_m, dtype=np.float64)
        with self._lock:
            self._x[:3] += d
            self._out[:3] += d
            self._x[3] = wrap_angle_rad(self._x[3] + d_yaw_rad)
            self._out[3] = wrap_angle_rad(self._out[3] + d_yaw_rad)
            if np.any(d):
                self.position_reset_count += 1
            if d_yaw_rad:
                self.yaw_reset_count += 1

    def correct(self, t_usec: int, nav: VehicleState) -> VehicleState:
        """The fused state published at ``t_usec`` for the navigation state ``nav``: records ``nav``, runs the
        horizon up to ``t_usec`` - horizon, and applies the output correction."""
        c = self.config
        with self._lock:
            base = self._record(t_usec, nav)
            horizon = t_usec - int(c.horizon_s * 1e6)
            self._queue.sort(key=lambda e: (e[0], e[1]))
            while self._queue and self._queue[0][0] <= horizon:
                t_m, _, est = self._queue.pop(0)
                self._fuse(t_m, est)
            if not c.fuse_gps and self._base_h is not None:  # (re-based when fusion started)
                base[:2] = self._base_h
            self._predict(horizon)
            self._advance_output(t_usec)
            d = self._out.copy()
        pos = base + d[:3]
        if not d[3]:
            return replace(nav, pos_ned_m=pos)
        R = rotation_from_euler_rpy(0.0, 0.0, float(d[3])) @ rotation_from_quat_wxyz(nav.q_wxyz)
        return replace(nav, pos_ned_m=pos, q_wxyz=quat_wxyz_from_rotation(R))

    # ---- internals (lock held) ------------------------------------------------------------------
    def _push(self, t_usec: int, est: ReceivedEstimate | None) -> None:
        self._order += 1
        self._queue.append((t_usec, self._order, est))

    def _record(self, t_usec: int, nav: VehicleState) -> np.ndarray:
        base = np.array(nav.pos_ned_m, dtype=np.float64)
        if not self.config.fuse_gps:  # the horizontal base: GNSS velocity integrated
            last = self._last_nav
            # Before the first estimate PX4 dead-reckons on GNSS velocity, but the start of fusion resets the
            # position onto the estimate anyway: the base starts at the navigation position then (here, a state_fn
            # frozen before take-off would otherwise integrate one velocity noise sample for a minute).
            if self._base_h is None or last is None or not self._hist or self._reset_counter is None:
                self._base_h = base[:2].copy()
            else:
                dt = max(0.0, (t_usec - self._hist[-1].t_usec) * 1e-6)
                self._base_h = self._base_h + 0.5 * (last.vel_ned_m_s[:2] + nav.vel_ned_m_s[:2]) * dt
            base[:2] = self._base_h
        if not self._hist or t_usec > self._hist[-1].t_usec:
            self._hist.append(_NavSample(t_usec, base.copy(), _yaw(nav.q_wxyz),
                                         np.asarray(nav.vel_ned_m_s, dtype=np.float64)))
            self._last_nav = nav
        return base

    def _rebase_horizontal(self, t_usec: int) -> None:
        """Profile C at the start of fusion: from the sample at ``t_usec`` (the estimate's, on the horizon) on, the
        horizontal base is that sample's carried with the navigation velocity, as :meth:`_record` carries it
        from now on; until then it was the navigation position of each sample, whose epoch-to-epoch noise
        (GNSS-like, 0.3 m in 0.1 s in the default scenario) between the horizon and now would otherwise stay in
        the published position as a step past the estimate (0.54 m seen; PX4's position before EV in this
        profile is dead-reckoned on GNSS velocity and has no such noise to carry into the reset)."""
        h = list(self._hist)
        k = next((i for i, s in enumerate(h) if s.t_usec >= t_usec), None)
        if k is None:
            return
        base = h[k].base_ned_m.copy()
        for i in range(k + 1, len(h)):
            a, b = h[i - 1], h[i]
            va = a.vel_ned_m_s if a.vel_ned_m_s is not None else np.zeros(3)
            vb = b.vel_ned_m_s if b.vel_ned_m_s is not None else va
            base = base.copy()
            base[:2] += 0.5 * (va[:2] + vb[:2]) * (b.t_usec - a.t_usec) * 1e-6
            nb = b.base_ned_m.copy()
            nb[:2] = base[:2]
            h[i] = replace(b, base_ned_m=nb)
        self._hist = deque(h, maxlen=self._hist.maxlen)
        self._base_h = h[-1].base_ned_m[:2].copy()

    def _nav_at(self, t_usec: int) -> _NavSample | None:
        best: _NavSample | None = None
        for s in reversed(self._hist):  # the horizon is recent: search from the newest
            if best is None or abs(s.t_usec - t_usec) < abs(best.t_usec - t_usec):
                best = s
            if s.t_usec < t_usec - 50_000:
                break
        if best is None or abs(best.t_usec - t_usec) > 50_000:
            return None
        return best

    def _predict(self, t_usec: int) -> None:
        c = self.config
        if self._t_usec is not None and t_usec > self._t_usec:
            dt = (t_usec - self._t_usec) * 1e-6
            self._P += np.diag([c.pos_drift_m_per_sqrt_s**2 * dt] * 3 + [c.yaw_drift_rad_per_sqrt_s**2 * dt])
            self._bias_var = self._bias_var + c.ev_bias_nsd_m_s_sqrt_hz**2 * dt
            if not c.fuse_gps_velocity and self._x[3] and self._last_nav is not None:
                v = np.asarray(self._last_nav.vel_ned_m_s[:2])
                cy, sy = math.cos(self._x[3]), math.sin(self._x[3])
                self._x[:2] += (np.array([[cy - 1.0, -sy], [sy, cy - 1.0]]) @ v) * dt
        if self._t_usec is None or t_usec > self._t_usec:
            self._t_usec = t_usec

    def _advance_output(self, t_usec: int) -> None:
        tau = self.config.tau_pos_s
        if self._t_out_usec is not None and t_usec > self._t_out_usec:
            dt = (t_usec - self._t_out_usec) * 1e-6
            a = 1.0 - math.exp(-dt / tau) if tau > 0 else 1.0
            d = self._x - self._out
            d[3] = wrap_angle_rad(d[3])
            self._out = self._out + a * d
            self._out[3] = wrap_angle_rad(self._out[3])
        if self._t_out_usec is None or t_usec > self._t_out_usec:
            self._t_out_usec = t_usec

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

    def _gps_axes(self) -> list[int]:
        c = self.config
        return ([0, 1] if c.fuse_gps else []) + ([2] if c.fuse_gps_height else [])

    def _biased_axes(self) -> list[int]:
        """Axes whose EV position goes through the bias estimator (GNSS is their reference)."""
        c = self.config
        return ([0, 1] if c.fuse_gps else []) + ([2] if not c.vision_height_reference else [])

    def _fuse(self, t_usec: int, est: ReceivedEstimate | None) -> None:
        self._predict(t_usec)
        c = self.config
        if est is None:  # GNSS: the correction of the GNSS-referenced axes is pulled to 0
            axes = self._gps_axes()
            if axes:
                g = c.gps_pos_noise_m
                var = np.array([g**2 if a < 2 else (1.5 * g) ** 2 for a in axes])
                self._update(axes, -self._x[axes], var, None)
            return
        nav = self._nav_at(t_usec)
        if nav is None:
            self._stats = replace(self._stats, no_nav_state=self._stats.no_nav_state + 1)
            return
        stats = self._stats
        reset = self._reset_counter is None or est.reset_counter != self._reset_counter
        if self._reset_counter is not None and reset:
            stats = replace(stats, resets=stats.resets + 1)
        if self._reset_counter is None and not c.fuse_gps:  # the start of fusion: integrate the base from here
            self._rebase_horizontal(nav.t_usec)
        self._reset_counter = est.reset_counter
        pos = np.asarray(est.pos_m, dtype=np.float64)
        cov = np.asarray(est.covariance_21, dtype=np.float64)
        known = c.use_message_covariance and cov.shape == (21,) and bool(np.all(np.isfinite(cov[list(_DIAG21)])))
        biased = set(self._biased_axes())
        axes = ([0, 1] if c.fuse_horizontal else []) + ([2] if c.fuse_vertical else [])
        if axes:
            var = (np.maximum(cov[[_DIAG21[i] for i in axes]], c.ev_pos_noise_m**2) if known
                   else np.full(len(axes), c.ev_pos_noise_m**2))
            var = np.maximum(var, c.min_pos_sigma_m**2)
            ekf = nav.base_ned_m + self._x[:3]
            if reset:
                for i, a in enumerate(axes):
                    if a in biased:  # bias := EV - EKF: no jump in PX4's position
                        self._bias[a], self._bias_var[a] = pos[a] - ekf[a], var[i]
                    else:  # reset onto the estimate (profile C horizontal, EKF2_HGT_REF = vision height)
                        step = pos[a] - ekf[a]
                        self._x[a] += step
                        self._out[a] += step
                        self._P[a, :] = 0.0
                        self._P[:, a] = 0.0
                        self._P[a, a] = var[i]
                if any(a not in biased for a in axes):
                    self.position_reset_count += 1
            else:
                z = pos[axes].copy()
                R = var.copy()
                for i, a in enumerate(axes):
                    if a in biased:  # bias estimator, then EKF2 fuses EV - bias, noise floored at GPS_P_NOISE
                        s_b = self._bias_var[a] + var[i] + self._P[a, a]
                        k = self._bias_var[a] / s_b
                        self._bias[a] += k * (pos[a] - ekf[a] - self._bias[a])
                        self._bias_var[a] *= 1.0 - k
                        z[i] -= self._bias[a]
                        R[i] = max(R[i], c.gps_pos_noise_m**2)
                ok, ratio = self._update(axes, z - ekf[axes], R, c.ev_pos_gate_sigma)
                stats = replace(stats, last_position_test_ratio=ratio, position_accepted=stats.position_accepted + ok,
                                position_rejected=stats.position_rejected + (not ok))
        if c.fuse_yaw:
            var_yaw = max(float(cov[20]), c.ev_yaw_noise_rad**2) if known else c.ev_yaw_noise_rad**2
            var_yaw = max(var_yaw, c.min_yaw_sigma_rad**2)
            y = wrap_angle_rad(est.rpy_rad[2] - nav.yaw_rad - self._x[3])
            if reset:  # PX4 resets its yaw onto the estimate's
                self._x[3] = wrap_angle_rad(self._x[3] + y)
                self._out[3] = wrap_angle_rad(self._out[3] + y)
                self._P[3, :] = 0.0
                self._P[:, 3] = 0.0
                self._P[3, 3] = var_yaw
                self.yaw_reset_count += 1
            else:
                ok, ratio = self._update([3], np.array([y]), np.array([var_yaw]), c.ev_yaw_gate_sigma)
                self._x[3] = wrap_angle_rad(self._x[3])
                stats = replace(stats, last_yaw_test_ratio=ratio, yaw_accepted=stats.yaw_accepted + ok,
                                yaw_rejected=stats.yaw_rejected + (not ok))
        self._stats = stats
