"""Plausibility of the autopilot's telemetry against the vehicle's own motion, and how much to doubt it.

Every attitude and local-position sample passes a :class:`TelemetryGate` before it can reach the position
smoother, the telemetry buffer and so any estimate. A sample is rejected when it is not finite, when its
quaternion is not a unit quaternion, when its speed exceeds what the airframe can fly, or when it does not
follow from the last accepted sample by a motion the airframe can make in the time between them:

- position: ``|p1 - p0 - (v0 + v1)/2 dt| <= max_position_step_m + max_accel dt^2 / 2``;
- velocity: ``|v1 - v0| <= max_velocity_step_m_s + max_accel dt``, and ``|v1| <= max_speed``;
- attitude: the body-frame rotation from the last accepted attitude, per axis (roll, pitch, yaw),
  ``<= max_attitude_step_deg + max_rate dt``;
- time: the interval on the app's clock agrees with the autopilot's own (``max_stamp_step_s``), once the
  stream's clock mapping has settled (``STAMP_SETTLE_S`` after its first sample; before that a stamp that moved
  back re-bases the reference instead of being rejected, see :data:`STAMP_SETTLE_S`).

The limits are a multirotor inspection drone's, from PX4's multicopter defaults (cite your own airframe's
values if they differ): ``MPC_XY_VEL_MAX`` may be set up to 20 m/s (its documented maximum), so no
horizontal or vertical speed beyond 20 m/s; ``MPC_ACC_HOR_MAX`` (5 m/s^2 default, 15 max) and the thrust
headroom of an inspection multirotor stay well below 2 g = 19.6 m/s^2; ``MC_ROLLRATE_MAX`` and
``MC_PITCHRATE_MAX`` 220 deg/s, ``MC_YAWRATE_MAX`` 200 deg/s (the rate controller's saturation). The steps
are what PX4's EKF2 can put into its output between two samples without a reset: it refuses a GNSS position
innovation beyond ``EKF2_GPS_P_GATE`` (5 sigma) x ``EKF2_GPS_P_NOISE`` (0.5 m) = 2.5 m, and a velocity
innovation beyond ``EKF2_GPS_V_GATE`` (5) x ``EKF2_GPS_V_NOISE`` (0.3 m/s) = 1.5 m/s; its attitude output is
continuous between resets (5 degrees leaves room for a tilt correction after a hard manoeuvre).

A real step of the autopilot's own estimate (an EKF2 reset after a GNSS glitch, a yaw realignment) is
rejected too, and then *re-anchors* the gate: once the rejected samples have followed one another
plausibly for ``reanchor_after_s`` the newest becomes the reference again (``GateVerdict.reanchored``).
Nothing of the stream reached the buffer meanwhile, so the app's health sees stale telemetry and restarts
the estimator from the new frame, as it must after the autopilot's frame moved.

:class:`TelemetryDoubt` keeps the recent rejections: while any lies within ``doubt_window_s`` the estimate's
covariance grows by the gate's steps (the largest error a sample can carry and still pass); when
``stop_after_rejections`` lie within it, sending stops until none has come for ``resume_after_s``.

Pure: time comes in with the samples (integer microseconds of the app's clock).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.core.frames import FloatArray, quat_wxyz_normalized, rotation_from_quat_wxyz, so3_log
from companion.errors import ValidationError

_USEC = 1e-6


#: how far the autopilot's clock rate may be off the app's: the mapping (companion.io.clock) follows +-5 %, with margin
MAX_CLOCK_RATE_ERROR = 0.1

#: Autopilot seconds from a stream's first sample (or a reference the autopilot announced a step for) during which
#: the stamp-step rule re-bases instead of rejecting a stamp that moved *back* against the autopilot's clock. The
#: clock mapping (:class:`companion.io.clock.ClockMapper`) starts from the first sample's own delay and lowers it
#: as less delayed samples arrive, and a sample is never stamped after its arrival: on a loaded companion the
#: first sample comes 60-300 ms late, the next one on time, so the second stamp moves back by that delay. That
#: step is the mapping *correcting* a late first stamp; rejecting it kept the late first sample as the reference,
#: and every later (right) stamp differed from it by the same step until the 1 s re-anchor: 51 of the autopilot's
#: own samples rejected in 2 s, the buffer starved, sending stopped (issue 20). 1 s: the mapping has ~50 samples'
#: minimum delay by then and fits its rate from 0.3 s; after it a step is a re-learning after a stall or a forged
#: stamp, and is rejected as before (and a stamp that moved on, later, always is).
STAMP_SETTLE_S = 1.0


@dataclass(frozen=True)
class TelemetryGateConfig:
    """Airframe limits and tolerances of the telemetry gate (``[telemetry]``; see the module docstring).

    - ``max_speed_m_s``: 20 (the top of PX4's ``MPC_XY_VEL_MAX`` range);
    - ``max_accel_m_s2``: 19.6 (2 g);
    - ``max_roll_pitch_rate_deg_s``: 220 (``MC_ROLLRATE_MAX``/``MC_PITCHRATE_MAX``);
    - ``max_yaw_rate_deg_s``: 200 (``MC_YAWRATE_MAX``);
    - ``max_position_step_m``: 2.5 (``EKF2_GPS_P_GATE`` x ``EKF2_GPS_P_NOISE``);
    - ``max_velocity_step_m_s``: 1.5 (``EKF2_GPS_V_GATE`` x ``EKF2_GPS_V_NOISE``);
    - ``max_attitude_step_deg``: 5;
    - ``max_quat_norm_error``: 0.01 (MAVLink sends unit quaternions as float32);
    - ``max_stamp_step_s``: 0.05, how far a sample's app-clock stamp may move against its autopilot stamp
      (``time_boot_ms``) from one sample to the next: the clock mapping removes the link's jitter, so a larger
      step is the mapping re-learning after a stall (every pose stamped with it would be placed wrongly) or a
      forged stamp;
    - ``reanchor_after_s``: 1.0, how long rejected samples must agree with each other to become the new
      reference;
    - ``doubt_window_s``: 5.0, how long a rejection keeps the covariance inflated (the position smoother's
      ``tau_s``: its output still carries what came in around the rejected sample);
    - ``stop_after_rejections``: 5 rejections within ``doubt_window_s`` stop the sending;
    - ``resume_after_s``: 1.0 without a rejection resumes it (inflated until ``doubt_window_s`` passes).
    """

    max_speed_m_s: float = 20.0
    max_accel_m_s2: float = 19.6
    max_roll_pitch_rate_deg_s: float = 220.0
    max_yaw_rate_deg_s: float = 200.0
    max_position_step_m: float = 2.5
    max_velocity_step_m_s: float = 1.5
    max_attitude_step_deg: float = 5.0
    max_quat_norm_error: float = 0.01
    max_stamp_step_s: float = 0.05
    reanchor_after_s: float = 1.0
    doubt_window_s: float = 5.0
    stop_after_rejections: int = 5
    resume_after_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_speed_m_s", "max_accel_m_s2", "max_roll_pitch_rate_deg_s", "max_yaw_rate_deg_s",
                     "max_position_step_m", "max_velocity_step_m_s", "max_attitude_step_deg",
                     "max_quat_norm_error", "max_stamp_step_s", "reanchor_after_s", "doubt_window_s",
                     "resume_after_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValidationError(f"telemetry {name} must be finite and positive, got {v}")
        if self.stop_after_rejections < 1:
            raise ValidationError(f"telemetry stop_after_rejections must be >= 1, got {self.stop_after_rejections}")
        if self.resume_after_s > self.doubt_window_s:
            raise ValidationError(
                f"telemetry resume_after_s ({self.resume_after_s}) must be <= doubt_window_s ({self.doubt_window_s})")


@dataclass(frozen=True)
class GateVerdict:
    """What the gate said about one sample. ``field`` names the message field at fault (empty if accepted)."""

    accepted: bool
    reanchored: bool = False
    field: str = ""
    reason: str = ""


_OK = GateVerdict(True)


class _Kind(enum.Enum):
    POSITION = "LOCAL_POSITION_NED"
    ATTITUDE = "ATTITUDE_QUATERNION"


@dataclass(frozen=True)
class _PosRef:
    time_usec: int
    p: FloatArray
    v: FloatArray
    autopilot_usec: int | None = None


@dataclass(frozen=True)
class _AttRef:
    time_usec: int
    R: FloatArray
    autopilot_usec: int | None = None


def _dt_s(a: _PosRef | _AttRef, b: _PosRef | _AttRef) -> float:
    """Seconds from ``a`` to ``b``: the smaller of the app-clock interval and the autopilot's own (its message
    stamps), so neither a stall that shifted the app's stamps nor a forged autopilot stamp widens the limits."""
    dt = (b.time_usec - a.time_usec) * _USEC
    if a.autopilot_usec is not None and b.autopilot_usec is not None:
        dt = min(dt, (b.autopilot_usec - a.autopilot_usec) * _USEC)
    return max(0.0, dt)


class TelemetryGate:
    """Checks each sample of one vehicle's attitude and local position (see the module docstring)."""

    def __init__(self, config: TelemetryGateConfig | None = None) -> None:
        self.config = config or TelemetryGateConfig()
        self._pos: _PosRef | None = None
        self._att: _AttRef | None = None
        # the first sample of each stream (or after expect_step): its stamps settle within STAMP_SETTLE_S of it
        self._pos_first: _PosRef | None = None
        self._att_first: _AttRef | None = None
        #: stamp steps taken as the settling mapping's (STAMP_SETTLE_S), not rejected
        self.rebased = 0
        # candidate references built from rejected samples that follow each other plausibly: (first time, ref)
        self._pos_cand: tuple[int, int, _PosRef] | None = None
        self._att_cand: tuple[int, int, _AttRef] | None = None
        self.rejected: dict[str, int] = {}
        self.reanchored = 0

    def expect_step(self) -> None:
        """The autopilot announced a step of its own estimate (ODOMETRY ``reset_counter`` changed): the next
        position and attitude samples start new references (after the per-sample checks) instead of being
        rejected for the jump."""
        self._pos = self._att = None
        self._pos_cand = self._att_cand = None
        self._pos_first = self._att_first = None

    # ---- position ---------------------------------------------------------------------------------
    def check_position(
        self, time_usec: int, pos_ned_m: object, vel_ned_m_s: object, autopilot_usec: int | None = None
    ) -> GateVerdict:
        """Gate one LOCAL_POSITION_NED sample (position m, velocity m/s, NED) at ``time_usec`` (app clock);
        ``autopilot_usec``: its stamp on the autopilot's clock, when known (see :func:`_dt_s`)."""
        name = _Kind.POSITION.value
        p = np.asarray(pos_ned_m, dtype=np.float64).reshape(-1)
        v = np.asarray(vel_ned_m_s, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or v.shape != (3,):
            return self._reject(name, "shape", "position and velocity need 3 values each")
        for arr, fields in ((p, ("x", "y", "z")), (v, ("vx", "vy", "vz"))):
            bad = [f for f, x in zip(fields, arr, strict=True) if not math.isfinite(float(x))]
            if bad:
                return self._reject(name, bad[0], f"{bad[0]} is not finite")
        speed = float(np.linalg.norm(v))
        if speed > self.config.max_speed_m_s:
            return self._reject(name, "vx/vy/vz", f"speed {speed:.1f} m/s beyond {self.config.max_speed_m_s:g} m/s")
        ref = _PosRef(int(time_usec), p, v, None if autopilot_usec is None else int(autopilot_usec))
        if self._pos is None:
            self._pos = self._pos_first = ref
            return _OK
        settling = self._settling(self._pos_first, self._pos, ref)
        cand, why = self._pos_cand, self._position_step(self._pos, ref, stamps=not settling)
        if settling and why is None and self._stamp_step(self._pos, ref) is not None:
            self.rebased += 1
        # A sample that fits both the last accepted one and a run of rejected ones that fit each other belongs to
        # that run (the autopilot's estimate stepped and the old reference has grown stale, which widens its
        # limits); a single rejected sample never captures the stream.
        if why is None and not (cand is not None and cand[1] >= 2 and self._position_step(cand[2], ref) is None):
            self._pos, self._pos_cand = ref, None
            return _OK
        if why is None:
            why = ("x/y/z", "follows the samples rejected before it")
        return self._candidate_position(ref, *why)

    @staticmethod
    def _settling(first: _PosRef | _AttRef | None, a: _PosRef | _AttRef, b: _PosRef | _AttRef) -> bool:
        """Whether a stamp step from ``a`` to ``b`` is the settling mapping's (:data:`STAMP_SETTLE_S`): ``b`` within
        that long of its stream's first sample (autopilot time when both have it: that clock does not step), and
        its app stamp moved *back* against the autopilot's (a stamp that moved on by more than the autopilot's
        clock is a later, more delayed mapping: refused as ever)."""
        if first is None or a.autopilot_usec is None or b.autopilot_usec is None:
            return False
        if (b.time_usec - a.time_usec) - (b.autopilot_usec - a.autopilot_usec) >= 0:
            return False
        age_usec = b.autopilot_usec - (first.autopilot_usec if first.autopilot_usec is not None else b.autopilot_usec)
        return 0 <= age_usec * _USEC < STAMP_SETTLE_S

    def _stamp_step(self, a: _PosRef | _AttRef, b: _PosRef | _AttRef) -> tuple[str, str] | None:
        if a.autopilot_usec is None or b.autopilot_usec is None:
            return None
        d = (b.time_usec - a.time_usec) - (b.autopilot_usec - a.autopilot_usec)
        # the autopilot's clock may run off the app's (a lockstep simulator's real-time factor, up to +-5 %, which
        # the clock mapping learns): over a gap of seconds between two samples that alone moves the stamp by 5 %
        # of the gap (a live flight at 0.95x stopped on +53 ms after a 1 s stall), so that much more is allowed
        allowed = self.config.max_stamp_step_s + MAX_CLOCK_RATE_ERROR * abs(b.autopilot_usec - a.autopilot_usec) * _USEC
        if abs(d) * _USEC > allowed:
            return "time_boot_ms", f"stamp moved {d / 1e3:+.0f} ms against the autopilot's clock"
        return None

    def _position_step(self, a: _PosRef, b: _PosRef, stamps: bool = True) -> tuple[str, str] | None:
        stamp = self._stamp_step(a, b) if stamps else None
        if stamp is not None:
            return stamp
        c = self.config
        dt = _dt_s(a, b)
        dv = float(np.linalg.norm(b.v - a.v))
        dv_max = c.max_velocity_step_m_s + c.max_accel_m_s2 * dt
        if dv > dv_max:
            return "vx/vy/vz", f"velocity changed {dv:.1f} m/s in {dt * 1e3:.0f} ms (limit {dv_max:.1f})"
        dp = float(np.linalg.norm(b.p - a.p - 0.5 * (a.v + b.v) * dt))
        dp_max = c.max_position_step_m + 0.5 * c.max_accel_m_s2 * dt * dt
        if dp > dp_max:
            return "x/y/z", f"position moved {dp:.1f} m off its velocity in {dt * 1e3:.0f} ms (limit {dp_max:.1f})"
        return None

    def _candidate_position(self, ref: _PosRef, field: str, reason: str) -> GateVerdict:
        name = _Kind.POSITION.value
        cand = self._pos_cand
        if cand is not None and self._position_step(cand[2], ref) is None:
            first, n = cand[0], cand[1] + 1
            if (ref.time_usec - first) * _USEC >= self.config.reanchor_after_s and n >= 3:
                self._pos, self._pos_cand = ref, None
                self.reanchored += 1
                return GateVerdict(True, True, f"{name}.{field}", f"{name}: re-anchored after {n} consistent samples")
            self._pos_cand = (first, n, ref)
        else:
            self._pos_cand = (ref.time_usec, 1, ref)
        return self._reject(name, field, reason)

    # ---- attitude ---------------------------------------------------------------------------------
    def check_attitude(self, time_usec: int, q_wxyz: object, autopilot_usec: int | None = None) -> GateVerdict:
        """Gate one ATTITUDE_QUATERNION sample (``q_wxyz`` of body FRD in local NED); times as
        :meth:`check_position`."""
        name = _Kind.ATTITUDE.value
        q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1)
        if q.shape != (4,):
            return self._reject(name, "q", "a quaternion needs 4 values")
        bad = [f"q{i + 1}" for i, x in enumerate(q) if not math.isfinite(float(x))]
        if bad:
            return self._reject(name, bad[0], f"{bad[0]} is not finite")
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > self.config.max_quat_norm_error:
            return self._reject(name, "q", f"quaternion norm {n:.3f} is not 1")
        ref = _AttRef(int(time_usec), rotation_from_quat_wxyz(quat_wxyz_normalized(q)),
                      None if autopilot_usec is None else int(autopilot_usec))
        if self._att is None:
            self._att = self._att_first = ref
            return _OK
        settling = self._settling(self._att_first, self._att, ref)
        cand, why = self._att_cand, self._attitude_step(self._att, ref, stamps=not settling)
        if settling and why is None and self._stamp_step(self._att, ref) is not None:
            self.rebased += 1
        if why is None and not (cand is not None and cand[1] >= 2 and self._attitude_step(cand[2], ref) is None):
            self._att, self._att_cand = ref, None
            return _OK
        if why is None:
            why = ("q", "follows the samples rejected before it")
        if cand is not None and self._attitude_step(cand[2], ref) is None:
            first, k = cand[0], cand[1] + 1
            if (ref.time_usec - first) * _USEC >= self.config.reanchor_after_s and k >= 3:
                self._att, self._att_cand = ref, None
                self.reanchored += 1
                return GateVerdict(True, True, f"{name}.{why[0]}", f"{name}: re-anchored after {k} consistent samples")
            self._att_cand = (first, k, ref)
        else:
            self._att_cand = (ref.time_usec, 1, ref)
        return self._reject(name, *why)

    def _attitude_step(self, a: _AttRef, b: _AttRef, stamps: bool = True) -> tuple[str, str] | None:
        stamp = self._stamp_step(a, b) if stamps else None
        if stamp is not None:
            return stamp
        c = self.config
        dt = _dt_s(a, b)
        w = np.degrees(so3_log(a.R.T @ b.R))  # body-frame rotation (roll, pitch, yaw axes), degrees
        step = c.max_attitude_step_deg
        rp_max = step + c.max_roll_pitch_rate_deg_s * dt
        yaw_max = step + c.max_yaw_rate_deg_s * dt
        rp = float(max(abs(w[0]), abs(w[1])))  # per axis, as PX4 limits them
        if rp > rp_max:
            return "q", f"roll/pitch turned {rp:.1f} deg in {dt * 1e3:.0f} ms (limit {rp_max:.1f})"
        if abs(float(w[2])) > yaw_max:
            return "q", f"yaw turned {abs(float(w[2])):.1f} deg in {dt * 1e3:.0f} ms (limit {yaw_max:.1f})"
        return None

    # ---- common -----------------------------------------------------------------------------------
    def _reject(self, message: str, field: str, reason: str) -> GateVerdict:
        key = f"{message}.{field}"
        self.rejected[key] = self.rejected.get(key, 0) + 1
        return GateVerdict(False, False, key, reason)


class DoubtLevel(enum.Enum):
    """How far the recent telemetry is trusted (:class:`TelemetryDoubt`)."""

    TRUSTED = "trusted"
    DOUBTFUL = "doubtful"  # send, with the covariance inflated
    STOPPED = "stopped"  # do not send


@dataclass(frozen=True)
class DoubtState:
    """The doubt now. ``field``/``reason``: the latest rejection (empty when none)."""

    level: DoubtLevel
    recent_rejections: int
    field: str = ""
    reason: str = ""

    @property
    def send_allowed(self) -> bool:
        return self.level is not DoubtLevel.STOPPED


class TelemetryDoubt:
    """Rejections over time -> :class:`DoubtState`; and the covariance to add while doubtful."""

    def __init__(self, config: TelemetryGateConfig | None = None) -> None:
        self.config = config or TelemetryGateConfig()
        self._times: deque[int] = deque()
        self._last_field = ""
        self._last_reason = ""
        self._stopped = False

    def reject(self, time_usec: int, verdict: GateVerdict) -> None:
        """Record a rejected sample (``verdict.accepted`` False) seen at ``time_usec``."""
        if self._times and time_usec < self._times[-1]:
            time_usec = self._times[-1]  # streams stamp independently; keep the window ordered
        self._times.append(int(time_usec))
        self._last_field, self._last_reason = verdict.field, verdict.reason

    def state(self, time_usec: int) -> DoubtState:
        c = self.config
        horizon = int(time_usec) - int(c.doubt_window_s * 1e6)
        while self._times and self._times[0] < horizon:
            self._times.popleft()
        n = len(self._times)
        if n == 0:
            self._stopped = False
            return DoubtState(DoubtLevel.TRUSTED, 0)
        quiet_s = (int(time_usec) - self._times[-1]) * _USEC
        if n >= c.stop_after_rejections:
            self._stopped = True
        if self._stopped and quiet_s >= c.resume_after_s:
            self._stopped = False
        level = DoubtLevel.STOPPED if self._stopped else DoubtLevel.DOUBTFUL
        return DoubtState(level, n, self._last_field, self._last_reason)

    def inflation_6x6(self) -> FloatArray:
        """Covariance to add while doubtful: the gate's steps as 1-sigma on x, y, z (m) and roll, pitch, yaw (rad)."""
        c = self.config
        s = np.array([c.max_position_step_m] * 3 + [math.radians(c.max_attitude_step_deg)] * 3)
        return np.diag(s**2)
