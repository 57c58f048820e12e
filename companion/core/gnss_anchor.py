"""The vehicle's pose without what the autopilot fused from the app: position on raw GNSS, heading on the gyro.

When the autopilot fuses the app's estimates (PX4 ``EKF2_EV_CTRL`` != 0: profiles B and C of deploy/PX4.md),
the pose it reports already holds the app's earlier corrections. The app models its output as a correction
``C`` of the telemetry pose (:mod:`companion.app.publisher`) and takes its per-keyframe priors and relative
motion from the same telemetry, so fed back, every correction would be counted again (the loop of issue 25:
heading estimates 17-20 deg off, the filter's gate refusing, re-initialising, LOST). This module gives the app
a pose that does not contain what it sent:

- **Position**: at every GNSS fix (GPS_RAW_INT, the receiver's own solution; PX4 streams it whatever
  ``EKF2_GPS_CTRL`` fuses), the autopilot's offset from it, ``o_pos = p_autopilot(t_fix) - p_gnss(t_fix)``.
  From the first estimate sent on, each telemetry position is ``p - (o_pos - o_ref)``: GNSS-anchored, with the
  autopilot's own short-term motion between fixes. ``o_ref`` is 0 by default: the fix is converted to local NED
  about HOME_POSITION, which PX4 sets where it arms, at its EKF origin (the first GNSS fix) unless the vehicle
  was carried away after power-on. With ``reference_s`` > 0 it is the mean offset over the fixes of the last
  ``reference_s`` before the first estimate (for an autopilot whose origin differs from its home); not in
  profile C, whose position before the first estimate is dead-reckoned on GNSS velocity and drifts. The app's
  position smoother (``[smoother]``) filters the receiver's noise.
- **Heading**: the autopilot's heading less its change that the gyro (HIGHRES_IMU body rates, turned into a
  heading rate with the autopilot's roll and pitch, which EV yaw fusion leaves alone) does not show:
  ``o_yaw += dyaw_autopilot - dyaw_gyro`` per attitude sample from the first estimate sent on. What remains
  is the heading the autopilot had before it fused anything, carried on by the gyro. While PX4 fuses EV yaw it
  stops magnetometer fusion (``mag_control.cpp``), so the images are then the only absolute heading: this
  heading's error is the one at the start plus the gyro's residual bias integrated (PX4 calibrates the
  gyro's offsets; a MEMS gyro's in-run bias of ~0.003 deg/s, ICM-42688-P class, is ~1 deg in 5 minutes). The
  graph's heading prior must allow for that (``[graph] telemetry_sigma_*``), and the images correct it.
- **Resets**: an EKF reset (position or yaw, e.g. a lane switch or the reset onto the estimate at the start
  of EV fusion without GNSS lon/lat) is a step in the autopilot's pose with a new ODOMETRY ``reset_counter``.
  PX4 puts the sum of EKF2's quaternion, NE/D velocity and NE/D position reset counts there
  (``EKF2::PublishOdometry``); it is the only reset counter on MAVLink: LOCAL_POSITION_NED has none, and
  ESTIMATOR_STATUS (230) carries flags, innovation test ratios and accuracies but no counter (uORB's
  ``vehicle_local_position.xy_reset_counter`` / ``heading_reset_counter`` do not reach MAVLink). The heading
  step needs nothing (the gyro does not see it); the position step, between the last sample before it and
  the first after it less the velocity's motion, is added to ``o_pos`` at once, so that it is never taken
  for motion (the next GNSS fix measures ``o_pos`` afresh anyway). ODOMETRY and LOCAL_POSITION_NED are
  separate streams, so the step may arrive before the counter does: when the counter changes, the last
  half second of positions is searched for a step first (a jump beyond ``reset_min_step_m`` and 10x the
  samples' other residuals), and only if none is there the next position is taken as the step.
- **GNSS jumps** (a multipath step or a satellite gained or lost near the tower shifts the receiver's
  solution by 0.5-3 m within one epoch; its Doppler velocity does not step): each fix is checked against the
  last accepted fix carried on with the autopilot's *velocity* integrated (LOCAL_POSITION_NED ``vx, vy, vz``:
  GNSS velocity and IMU in EKF2, and what EV position fusion hardly touches), not against its fused position,
  which moves whenever it fuses the app's corrections. A fix beyond ``gnss_gate_m`` or 3x the median of the
  last 50 innovations (of the fixes taken and of scattered held ones; from the 11th fix on), whichever is
  larger, is held out and replaced by that prediction (so the position dead-reckons on the velocity from
  the last good fix, and what the autopilot fuses meanwhile is still removed), unless the autopilot's
  position moved with it: a fix whose offset ``p_autopilot - p_gnss`` changed by no more than
  ``gnss_gate_m`` or 3x the median of the last 50 such changes is taken whatever the velocity says, as
  the autopilot's EKF fused that fix itself (EKF2 with GNSS lon/lat, profile B, within its own
  ``EKF2_GPS_P_GATE``), and the app's telemetry then follows the autopilot as it would without the anchor
  (held, it dead-reckoned from a fix that GNSS and the autopilot had both left: 2.6 m off the truth for
  0.2 s in the default scenario, seed 12, where the benign GNSS error moves 2.4 m within 0.2 s and the
  autopilot with it; our corrections move the offset by centimetres a fix); if the held fixes stay at one
  new level for ``gnss_confirm_s`` the level is taken, as one step (counted in ``resets``, like an
  autopilot reset: a discontinuity of the anchored pose), and until then :attr:`AnchorState.held_m` says
  how far GNSS disagrees (for a consumer to inflate a prior by).

Without GNSS fixes the position offset stays where it was (dead reckoning on the autopilot's motion); without
gyro samples the heading offset does. Pure: time comes in with every call (``time_usec``), and every input must
be on *one* clock: the autopilot's own (its messages' ``time_boot_ms`` / ``time_usec``), not times mapped onto
the companion's clock per stream, whose mappings may step independently (a step of 0.2 s between the attitude
and the gyro streams turns a 6 deg/s turn into a 1.2 deg heading error; between position and GNSS at 2 m/s into
0.4 m).
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.core.frames import (
    FloatArray,
    euler_rpy_from_rotation,
    quat_wxyz_from_rotation,
    rotation_from_euler_rpy,
    rotation_from_quat_wxyz,
    wrap_angle_rad,
)
from companion.errors import ValidationError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AnchorConfig:
    """``[anchor]``: where the app's navigation pose comes from.

    ``position``: ``"gnss"`` (default) anchors it on GPS_RAW_INT; ``"autopilot"`` takes the autopilot's
    position as it is (only right while the autopilot fuses none of the app's positions, profile A).
    ``heading``: ``"gyro"`` (default) removes the heading changes the gyro does not show; ``"autopilot"``
    takes the autopilot's heading as it is (only right while it does not fuse the app's yaw).
    ``max_fix_gap_s``: a telemetry position this much later than the last GNSS fix keeps the offset of
    that fix (logged once per gap). The defaults are right whatever the autopilot fuses.
    """

    position: str = "gnss"
    heading: str = "gyro"
    max_fix_gap_s: float = 2.0
    reference_s: float = 0.0
    #: a fix whose offset moves more than this against the prediction is held (module docstring); 0 disables
    #: the gate. 0.3 m: well above a GNSS receiver's epoch-to-epoch noise (carrier-smoothed single-point
    #: solutions move centimetres per epoch; the robust scale takes over for noisier ones), below 0.5 m.
    gnss_gate_m: float = 0.3
    #: a held level persisting this long is taken as a step of the GNSS solution
    gnss_confirm_s: float = 5.0
    #: the smallest sample-to-sample jump taken as an autopilot reset's step already received
    reset_min_step_m: float = 0.05

    def __post_init__(self) -> None:
        if self.position not in ("gnss", "autopilot"):
            raise ValidationError(f'anchor.position must be "gnss" or "autopilot", got {self.position!r}')
        if self.heading not in ("gyro", "autopilot"):
            raise ValidationError(f'anchor.heading must be "gyro" or "autopilot", got {self.heading!r}')
        if not (math.isfinite(self.max_fix_gap_s) and self.max_fix_gap_s > 0):
            raise ValidationError(f"anchor.max_fix_gap_s must be > 0, got {self.max_fix_gap_s}")
        if not (math.isfinite(self.reference_s) and self.reference_s >= 0):
            raise ValidationError(f"anchor.reference_s must be >= 0, got {self.reference_s}")
        for name in ("gnss_gate_m", "gnss_confirm_s", "reset_min_step_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValidationError(f"anchor.{name} must be >= 0, got {v}")


@dataclass(frozen=True)
class AnchorState:
    """What the anchor removes now: the autopilot's position offset from GNSS (m, NED) and heading offset
    (rad), and how many GNSS fixes, gyro samples and resets it has taken; ``held_m``: how far the fixes held
    out by the GNSS jump gate disagree with the offset kept (0 when none is held), ``gnss_held`` how many
    fixes were held in all, ``gnss_steps`` how many held levels were taken as steps (also in ``resets``)."""

    offset_ned_m: tuple[float, float, float]
    heading_offset_rad: float
    fixes: int
    gyro_samples: int
    resets: int
    held_m: float = 0.0
    gnss_held: int = 0
    gnss_steps: int = 0


class GnssAnchor:
    """Removes the autopilot's fused corrections from its telemetry (module docstring)."""

    def __init__(self, config: AnchorConfig | None = None, history_s: float = 2.0) -> None:
        self.config = config or AnchorConfig()
        self._pos_hist: deque[tuple[int, FloatArray, FloatArray]] = deque()  # raw autopilot (t, p, v)
        self._history_usec = int(history_s * 1e6)
        self._offset = np.zeros(3)
        self._ref: FloatArray | None = None  # o_ref, set when the app starts sending
        self._pre: deque[tuple[int, FloatArray]] = deque()  # (t, o_pos) of the fixes before that
        self._last_fix_usec: int | None = None
        self._gap_logged = False
        self._heading_offset = 0.0
        self._att_prev: tuple[int, float] | None = None  # (t, autopilot yaw)
        self._rp = (0.0, 0.0)  # the autopilot's latest roll, pitch
        self._gyro_prev: tuple[int, float] | None = None  # (t, heading rate)
        self._gyro_int = 0.0  # heading rate integrated up to _gyro_prev's time
        self._gyro_int_at_att: float | None = None
        self._counter: int | None = None
        self._reset_pending = False
        self._step_since_fix = False  # a reset step was added after the last fix (cleared by the next fix)
        # GNSS jump gate: the velocity integrated (t, sum of v dt), the last accepted fix as (t, g - that sum),
        # |innovation| history, the held fixes as (t, g - sum, g - prediction)
        self._vint: deque[tuple[int, FloatArray, FloatArray]] = deque()  # (t, integral, v)
        self._good: tuple[int, FloatArray] | None = None
        self._last_seen_fix: int | None = None  # the last fix of any kind, held or accepted
        self._innov: deque[float] = deque(maxlen=50)
        self._steps: deque[float] = deque(maxlen=50)  # |change of the autopilot's offset from GNSS| per fix
        self._held: list[tuple[int, FloatArray, FloatArray]] = []
        self.fixes = 0
        self.gyro_samples = 0
        self.resets = 0
        self.gnss_held = 0
        self.gnss_steps = 0

    @property
    def started(self) -> bool:
        return self._ref is not None

    def start(self) -> None:
        """The app sends its first estimate now: fix the reference offset (0, or with ``reference_s`` the mean over
        the fixes of the last ``reference_s``), start carrying the heading. Idempotent."""
        if self._ref is not None:
            return
        last = self._pre[-1][0] if self._pre else 0
        offs = [o for t, o in self._pre if t >= last - int(self.config.reference_s * 1e6)]
        if self.config.reference_s <= 0:
            offs = []
            self._ref = np.zeros(3)
        else:
            self._ref = np.mean(offs, axis=0) if offs else self._offset.copy()
        self._pre.clear()
        log.info("anchor started: reference offset from GNSS (%.2f, %.2f, %.2f) m over %d fixes", *self._ref, len(offs))

    @property
    def state(self) -> AnchorState:
        o = self._offset - (self._ref if self._ref is not None else self._offset)
        held = float(np.linalg.norm(self._held[-1][2])) if self._held else 0.0
        return AnchorState((float(o[0]), float(o[1]), float(o[2])), self._heading_offset, self.fixes,
                           self.gyro_samples, self.resets, held, self.gnss_held, self.gnss_steps)

    # ---- inputs -----------------------------------------------------------------------------------
    def position(self, time_usec: int, pos_ned_m: FloatArray, vel_ned_m_s: FloatArray) -> FloatArray:
        """One autopilot position (LOCAL_POSITION_NED): the position without the autopilot's fused offset."""
        p = np.asarray(pos_ned_m, dtype=np.float64)
        v = np.asarray(vel_ned_m_s, dtype=np.float64)
        if self._reset_pending and self._pos_hist:
            t0, p0, v0 = self._pos_hist[-1]
            self._add_step(p - (p0 + 0.5 * (v0 + v) * max(0.0, (time_usec - t0) * 1e-6)))
        self._reset_pending = False
        self._pos_hist.append((time_usec, p, v))
        if self._vint and time_usec > self._vint[-1][0]:
            t0, d0, v0 = self._vint[-1]
            self._vint.append((time_usec, d0 + 0.5 * (v0 + v) * (time_usec - t0) * 1e-6, v))
        elif not self._vint:
            self._vint.append((time_usec, np.zeros(3), v))
        while len(self._vint) > 2 and self._vint[0][0] < time_usec - 15_000_000:
            self._vint.popleft()
        while self._pos_hist and self._pos_hist[0][0] < time_usec - self._history_usec:
            self._pos_hist.popleft()
        if self.config.position != "gnss" or self._ref is None:
            return p
        last = self._last_seen_fix
        if last is not None and not self._gap_logged and time_usec - last > self.config.max_fix_gap_s * 1e6:
            log.warning("no GNSS fix for %.1f s: position offset held", (time_usec - last) / 1e6)
            self._gap_logged = True
        return p - (self._offset - self._ref)

    def without_offset(self, pos_ned_m: FloatArray) -> FloatArray:
        """``pos_ned_m`` less the current position offset (the latest :meth:`position`, after a fix)."""
        p = np.asarray(pos_ned_m, dtype=np.float64)
        return p - (self._offset - self._ref) if self.config.position == "gnss" and self._ref is not None else p

    def gnss(self, time_usec: int, pos_ned_m: FloatArray) -> None:
        """One GNSS fix (GPS_RAW_INT with a 3D fix, converted to local NED about the autopilot's origin)."""
        g = np.asarray(pos_ned_m, dtype=np.float64)
        if not np.all(np.isfinite(g)):
            return
        p = self._autopilot_position_at(time_usec)
        if p is None:
            return
        self._offset = p - self._gate(time_usec, g, p)
        self._step_since_fix = False
        if self._ref is None:
            self._pre.append((time_usec, self._offset.copy()))
            while self._pre and self._pre[0][0] < time_usec - int(self.config.reference_s * 1e6):
                self._pre.popleft()
        self._last_fix_usec = time_usec
        self._gap_logged = False
        self.fixes += 1

    def gyro(self, time_usec: int, gyro_frd_rad_s: FloatArray) -> None:
        """One gyro sample (HIGHRES_IMU body rates)."""
        w = np.asarray(gyro_frd_rad_s, dtype=np.float64)
        if not np.all(np.isfinite(w)):
            return
        roll, pitch = self._rp
        c = math.cos(pitch)
        rate = (w[1] * math.sin(roll) + w[2] * math.cos(roll)) / c if abs(c) > 1e-3 else 0.0
        if self._gyro_prev is not None and time_usec > self._gyro_prev[0]:
            t0, r0 = self._gyro_prev
            self._gyro_int += 0.5 * (r0 + rate) * (time_usec - t0) * 1e-6
        if self._gyro_prev is None or time_usec > self._gyro_prev[0]:
            self._gyro_prev = (time_usec, rate)
        self.gyro_samples += 1

    def attitude(self, time_usec: int, q_wxyz: FloatArray) -> FloatArray:
        """One autopilot attitude (ATTITUDE_QUATERNION): the attitude without the autopilot's fused heading."""
        R = rotation_from_quat_wxyz(np.asarray(q_wxyz, dtype=np.float64))
        roll, pitch, yaw = (float(a) for a in euler_rpy_from_rotation(R))
        self._rp = (roll, pitch)
        if self.config.heading != "gyro" or self._ref is None:
            self._att_prev = None
            return np.asarray(q_wxyz, dtype=np.float64)
        g = self._gyro_integral_at(time_usec)
        if self._att_prev is not None and g is not None and self._gyro_int_at_att is not None:
            t0, yaw0 = self._att_prev
            if time_usec > t0:
                self._heading_offset = wrap_angle_rad(
                    self._heading_offset + wrap_angle_rad(yaw - yaw0) - (g - self._gyro_int_at_att))
        if self._att_prev is None or time_usec > self._att_prev[0]:
            self._att_prev = (time_usec, yaw)
            self._gyro_int_at_att = g
        if not self._heading_offset:
            return np.asarray(q_wxyz, dtype=np.float64)
        return quat_wxyz_from_rotation(rotation_from_euler_rpy(0.0, 0.0, -self._heading_offset) @ R)

    def reset_counter(self, time_usec: int, counter: int) -> None:
        """The autopilot's ODOMETRY ``reset_counter``: a change means its position may step, now or already."""
        if self._counter is not None and counter != self._counter:
            self.resets += 1
            log.info("autopilot EKF reset (reset_counter %d -> %d) at %d us", self._counter, counter, time_usec)
            step = self._received_step()
            if step is None:
                self._reset_pending = True
            else:
                self._add_step(step)
        self._counter = counter

    # ---- resets and GNSS jumps ----------------------------------------------------------------------
    def _add_step(self, step: FloatArray) -> None:
        if self.config.position == "gnss":
            self._offset = self._offset + step
            self._pre.clear()
            self._step_since_fix = True
        log.info("autopilot reset: position step (%.2f, %.2f, %.2f) m not taken as motion", *step)

    def _received_step(self) -> FloatArray | None:
        """The step of a reset already among the positions (the counter came later): the largest residual of
        the last 0.5 s beyond ``reset_min_step_m`` and 10x the others' median, else None."""
        h = list(self._pos_hist)
        if len(h) < 3:
            return None
        t_end = h[-1][0]
        res: list[tuple[float, FloatArray, int]] = []
        for (t0, p0, v0), (t1, p1, v1) in zip(h, h[1:], strict=False):
            if t1 < t_end - 500_000:
                continue
            r = p1 - (p0 + 0.5 * (v0 + v1) * max(0.0, (t1 - t0) * 1e-6))
            res.append((float(np.linalg.norm(r)), r, t1))
        if not res:
            return None
        k = max(range(len(res)), key=lambda i: res[i][0])
        others = [n for i, (n, _, _) in enumerate(res) if i != k]
        floor = 10.0 * float(np.median(others)) if others else 0.0
        if res[k][0] < max(self.config.reset_min_step_m, floor):
            return None
        # a fix measured on the stepped positions already holds the step in the offset
        if self._last_fix_usec is not None and self._last_fix_usec >= res[k][2] and not self._step_since_fix:
            return np.zeros(3)
        return res[k][1]

    def _gate(self, time_usec: int, g: FloatArray, p: FloatArray) -> FloatArray:
        """The GNSS jump gate (module docstring): the fix to use, ``g`` or its prediction when ``g`` is held;
        ``p``: the autopilot's position at the fix's time."""
        cfg = self.config
        # how far the anchored position would move with this fix: the change of the autopilot's offset from GNSS
        step = float(np.linalg.norm((p - g) - self._offset)) if self._last_seen_fix is not None else 0.0
        seen, self._last_seen_fix = self._last_seen_fix, time_usec  # held fixes count: a hold is not a gap
        self._gap_logged = False
        dv = self._velocity_integral_at(time_usec)
        if dv is None:
            return g
        d = g - dv  # constant while GNSS moves as the velocity says
        good = self._good
        if cfg.gnss_gate_m <= 0 or good is None or seen is None or time_usec <= good[0] \
                or time_usec - seen > cfg.max_fix_gap_s * 1e6 or self._velocity_integral_at(good[0]) is None:
            self._good, self._held = (time_usec, d), []  # first fix, after a gap, or beyond the velocity history
            return g
        miss = d - good[1]
        innov = float(np.linalg.norm(miss))
        gate = max(cfg.gnss_gate_m, 3.0 * float(np.median(self._innov))) if len(self._innov) >= 10 else math.inf
        step_gate = (max(cfg.gnss_gate_m, 3.0 * float(np.median(self._steps))) if len(self._steps) >= 10
                     else math.inf)
        if not self._held:
            self._steps.append(step)
        if innov <= gate or step <= step_gate:  # (the first 10 fixes teach the scales)
            # within the velocity's prediction, or the autopilot moved with GNSS (its EKF fused the fix, as
            # EKF2 does with GNSS lon/lat): the anchored position follows the autopilot, as without the anchor
            self._innov.append(min(innov, gate))
            self._good = (time_usec, d)
            if self._held:
                log.info("GNSS back within %.2f m of the velocity's prediction after %d held fixes", gate,
                         len(self._held))
                self._held = []
            return g
        if self._held and float(np.linalg.norm(d - np.mean([h[1] for h in self._held], axis=0))) > gate:
            self._held = []  # not one level but scatter: start over, and let the scale learn it
            self._innov.append(innov)
        self._held.append((time_usec, d.copy(), miss))
        self.gnss_held += 1
        if len(self._held) == 1:
            log.warning("GNSS fix %.2f m off the autopilot's velocity (gate %.2f m), %.2f m off its position: "
                        "held, the position dead-reckons on the velocity", innov, gate, step)
        if (time_usec - self._held[0][0]) * 1e-6 >= cfg.gnss_confirm_s:
            log.warning("GNSS stayed %.2f m off for %.1f s: taken as a step of its solution",
                        float(np.linalg.norm(np.mean([h[2] for h in self._held], axis=0))),
                        (time_usec - self._held[0][0]) * 1e-6)
            self._held = []
            self.gnss_steps += 1
            self.resets += 1
            self._good = (time_usec, d)
            return g
        return g - miss  # the last good fix carried on with the velocity

    def _velocity_integral_at(self, t: int) -> FloatArray | None:
        h = self._vint
        if not h or t < h[0][0]:
            return None
        if t >= h[-1][0]:  # a fix newer than the last position: carry on with its velocity (< 1 period)
            t1, d1, v1 = h[-1]
            return d1 + v1 * (t - t1) * 1e-6 if t - t1 <= 200_000 else None
        i = bisect.bisect_right(h, t, key=lambda e: e[0])  # h[i-1][0] <= t < h[i][0]
        t0, d0, _ = h[i - 1]
        t1, d1, _ = h[i]
        return d0 + (t - t0) / (t1 - t0) * (d1 - d0)

    # ---- internals --------------------------------------------------------------------------------
    def _autopilot_position_at(self, t: int) -> FloatArray | None:
        h = self._pos_hist
        if not h:
            return None
        if t >= h[-1][0]:  # the fix is newer than the last position: carry it with its velocity (< 1 period)
            t1, p1, v1 = h[-1]
            return p1 + v1 * (t - t1) * 1e-6 if t - t1 <= 200_000 else None
        if t < h[0][0]:
            return None
        for i in range(len(h) - 1, 0, -1):
            t0, p0, _ = h[i - 1]
            t1, p1, _ = h[i]
            if t0 <= t <= t1:
                a = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
                return p0 + a * (p1 - p0)
        return None

    def _gyro_integral_at(self, t: int) -> float | None:
        g = self._gyro_prev
        if g is None:
            return None
        dt = (t - g[0]) * 1e-6
        if abs(dt) > 0.2:  # no gyro sample near this attitude: hold the heading offset
            return None
        return self._gyro_int + g[1] * dt
