"""The mock autopilot's state, clock helpers and outgoing streams (HEARTBEAT, ATTITUDE, ODOMETRY, GPS, ...).

The lower layer of :class:`sitl.mock_autopilot.MockAutopilot`, split verbatim out of that module (issue 24).
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from companion.core.frames import (
    GeodeticPoint,
    euler_rpy_from_rotation,
    ned_to_geodetic,
    rotation_from_quat_wxyz,
)
from companion.io.clock import monotonic_usec
from sitl.mavlink_records import (
    ReceivedEstimate,
    ReceivedStatusText,
    VehicleState,
)
from sitl.mock_origin import MockOrigin
from sitl.mock_types import (
    FloatArray,
    MockAutopilotConfig,
    StateFn,
    _Stream,
    _TimesyncEstimator,
)

if TYPE_CHECKING:
    from sitl.ekf_fusion import VisionFusion


class _MockStreams:
    """State and outgoing streams of :class:`~sitl.mock_autopilot.MockAutopilot`."""

    def __init__(
        self,
        state_fn: StateFn,
        config: MockAutopilotConfig | None = None,
        *,
        fusion: VisionFusion | None = None,
        clock: Callable[[], int] = monotonic_usec,
        ekf_resets: Callable[[int], int] | None = None,
        gnss_fn: Callable[[int], tuple[np.ndarray, np.ndarray, bool]] | None = None,
    ) -> None:
        self.config = config or MockAutopilotConfig()
        self._state_fn = state_fn
        #: the receiver's own fix (host time -> local NED position m, NED velocity m/s, fix valid) for
        #: GPS_RAW_INT: a real receiver's epoch noise and outages, none of the EKF's smoothing or dead reckoning.
        #: None: GPS_RAW_INT carries the navigation state (the GPS/IMU solution stands for the fix)
        self._gnss_fn = gnss_fn
        #: the navigation solution's own EKF resets so far (host time -> count): ``state_fn``'s position and yaw
        #: steps (a lane switch, GNSS back after an outage), which PX4 counts in ODOMETRY.reset_counter too
        self._ekf_resets = ekf_resets
        self._clock = clock
        self.fusion = fusion
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._mav: Any = None
        self._boot_usec = 0
        self._estimates: list[ReceivedEstimate] = []
        self._status_texts: list[ReceivedStatusText] = []
        self._chunks: dict[tuple[int, int, int], list[str]] = {}
        self._received: dict[str, int] = {}
        self._companions: set[tuple[int, int]] = set()
        self._companion_status: dict[tuple[int, int], int] = {}  # the latest HEARTBEAT system_status of each
        self._timesync = _TimesyncEstimator()
        self._params = dict(self.config.params)
        self._nav_t: deque[int] = deque()
        self._nav_s: deque[VehicleState] = deque()
        self._last_state: VehicleState | None = None
        self._last_nav: VehicleState | None = None  # before fusion: what the GNSS receiver reports
        self._published: list[tuple[int, VehicleState]] = []  # with fusion: every state sent (mock clock)
        self._ping_seq = 0
        self._origin = MockOrigin(self.config.home, clock, self.config.origin_moves)  # the EKF origin
        self.error: BaseException | None = None
        self._streams = self._make_streams()


    @property
    def origin(self) -> GeodeticPoint | None:
        """The EKF origin now (None: not set yet, or rebooting)."""
        return self._origin.origin

    def _local_ned(self, pos_home_ned_m: FloatArray) -> FloatArray:
        return self._origin.local_ned(pos_home_ned_m)

    # ---- helpers ---------------------------------------------------------------------------------
    def _boot_ms(self, now: int) -> int:
        return (self._boot_us(now) // 1000) & 0xFFFFFFFF

    def _boot_us(self, now: int) -> int:
        """Time since boot on this autopilot's clock: host time elapsed x ``config.clock_rate``."""
        elapsed = now - self._boot_usec
        rate = self.config.clock_rate
        return max(0, elapsed if rate == 1.0 else int(elapsed * rate))

    def _send(self, msg: Any) -> None:
        self._mav.send(msg)


    def _sample_state(self, now: int) -> VehicleState:
        nav = VehicleState.coerce(self._state_fn(now))
        with self._lock:
            self._nav_t.append(now)
            self._nav_s.append(nav)
            horizon = now - int(self.config.nav_history_s * 1e6)
            while self._nav_t and self._nav_t[0] < horizon:
                self._nav_t.popleft()
                self._nav_s.popleft()
            fusion = self.fusion
        out = fusion.correct(now, nav) if fusion is not None else nav
        r = self.config.clock_rate
        if r != 1.0:  # a lockstep simulator: velocities and body rates are per second of *its* clock
            out = VehicleState(out.pos_ned_m, out.vel_ned_m_s / r, out.q_wxyz, out.ang_vel_frd_rad_s / r,
                               out.accel_frd_m_s2, out.armed, out.in_air)
        self._last_state = out
        self._last_nav = nav
        if fusion is not None:
            with self._lock:
                self._published.append((now, out))
        return out

    # ---- streams -----------------------------------------------------------------------------------
    def _make_streams(self) -> dict[int, _Stream]:
        r = self.config.rates
        m = mavlink2
        specs = [
            ("HEARTBEAT", m.MAVLINK_MSG_ID_HEARTBEAT, r.heartbeat_hz, self._send_heartbeat),
            ("ATTITUDE_QUATERNION", m.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, r.attitude_quaternion_hz,
             self._send_attitude_quaternion),
            ("ATTITUDE", m.MAVLINK_MSG_ID_ATTITUDE, r.attitude_hz, self._send_attitude),
            ("LOCAL_POSITION_NED", m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, r.local_position_ned_hz,
             self._send_local_position),
            ("GLOBAL_POSITION_INT", m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, r.global_position_int_hz,
             self._send_global_position),
            ("GPS_RAW_INT", m.MAVLINK_MSG_ID_GPS_RAW_INT, r.gps_raw_int_hz, self._send_gps_raw),
            ("HIGHRES_IMU", m.MAVLINK_MSG_ID_HIGHRES_IMU, r.highres_imu_hz, self._send_imu),
            ("HOME_POSITION", m.MAVLINK_MSG_ID_HOME_POSITION, r.home_position_hz, self._send_home),
            ("EXTENDED_SYS_STATE", m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, r.extended_sys_state_hz,
             self._send_extended_sys_state),
            ("SYS_STATUS", m.MAVLINK_MSG_ID_SYS_STATUS, r.sys_status_hz, self._send_sys_status),
            ("SYSTEM_TIME", m.MAVLINK_MSG_ID_SYSTEM_TIME, r.system_time_hz, self._send_system_time),
            ("TIMESYNC", m.MAVLINK_MSG_ID_TIMESYNC, r.timesync_hz, self._send_timesync_request),
            ("ODOMETRY", m.MAVLINK_MSG_ID_ODOMETRY, r.odometry_hz, self._send_odometry),
            # PX4 onboard mode: 1 Hz, but the stream sends only when the origin was set or changed
            ("GPS_GLOBAL_ORIGIN", m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 1.0, self._stream_gps_origin),
        ]
        return {mid: _Stream(name, mid, hz, fn, hz) for name, mid, hz, fn in specs}

    def _send_heartbeat(self, now: int, s: VehicleState) -> None:
        m = mavlink2
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED
        main = s.flight_mode.value[0]
        if main in (4, 6):
            base |= m.MAV_MODE_FLAG_GUIDED_ENABLED | m.MAV_MODE_FLAG_AUTO_ENABLED
        else:
            base |= m.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if s.armed:
            base |= m.MAV_MODE_FLAG_SAFETY_ARMED
        status = m.MAV_STATE_ACTIVE if s.armed else m.MAV_STATE_STANDBY
        self._send(self._mav.heartbeat_encode(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, base,
                                              s.flight_mode.custom_mode, status, 3))

    def _send_attitude_quaternion(self, now: int, s: VehicleState) -> None:
        q, w = s.q_wxyz, s.ang_vel_frd_rad_s
        self._send(self._mav.attitude_quaternion_encode(self._boot_ms(now), q[0], q[1], q[2], q[3],
                                                        w[0], w[1], w[2], (0.0, 0.0, 0.0, 0.0)))

    def _send_attitude(self, now: int, s: VehicleState) -> None:
        r, p, y = euler_rpy_from_rotation(rotation_from_quat_wxyz(s.q_wxyz))
        w = s.ang_vel_frd_rad_s
        self._send(self._mav.attitude_encode(self._boot_ms(now), r, p, y, w[0], w[1], w[2]))

    def _send_local_position(self, now: int, s: VehicleState) -> None:
        p, v = self._local_ned(s.pos_ned_m), s.vel_ned_m_s
        self._send(self._mav.local_position_ned_encode(self._boot_ms(now), p[0], p[1], p[2], v[0], v[1], v[2]))

    def _send_global_position(self, now: int, s: VehicleState) -> None:
        g = ned_to_geodetic(s.pos_ned_m, self.config.home)
        yaw = euler_rpy_from_rotation(rotation_from_quat_wxyz(s.q_wxyz))[2]
        hdg = int(round(math.degrees(yaw) % 360.0 * 100)) % 36000
        v = s.vel_ned_m_s * 100.0
        self._send(self._mav.global_position_int_encode(
            self._boot_ms(now), int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)),
            int(round(g.alt_m * 1000)), int(round(-s.pos_ned_m[2] * 1000)),
            int(round(v[0])), int(round(v[1])), int(round(v[2])), hdg))

    def _send_gps_raw(self, now: int, s: VehicleState) -> None:
        # GPS_RAW_INT is the receiver's own fix (PX4 streams sensor_gps), not the EKF's output: the raw GNSS
        # solution where the flight gives one (``gnss_fn``), else the navigation state before vision fusion.
        gps = self.config.gps
        fix_type = gps.fix_type
        if self._gnss_fn is not None:
            pos_ned_m, vel_ned_m_s, valid = self._gnss_fn(now)
            if not valid:  # a GNSS outage: the receiver reports no fix (PX4 sensor_gps fix_type 0/1)
                fix_type = mavlink2.GPS_FIX_TYPE_NO_FIX
        else:
            nav = self._last_nav or s
            pos_ned_m, vel_ned_m_s = nav.pos_ned_m, nav.vel_ned_m_s
        g = ned_to_geodetic(np.asarray(pos_ned_m, dtype=float), self.config.home)
        speed = float(np.linalg.norm(vel_ned_m_s[:2]))
        cog = int(round(math.degrees(math.atan2(vel_ned_m_s[1], vel_ned_m_s[0])) % 360.0 * 100)) % 36000
        self._send(self._mav.gps_raw_int_encode(
            self._boot_us(now), fix_type, int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)),
            int(round(g.alt_m * 1000)), int(round(gps.hdop * 100)), int(round(gps.vdop * 100)),
            int(round(speed * 100)), cog if speed > 0.1 else 65535, gps.satellites,
            int(round(g.alt_m * 1000)), int(round(gps.h_acc_m * 1000)), int(round(gps.v_acc_m * 1000)),
            200, 0, 0))
        if self.fusion is not None:
            self.fusion.on_gps(now)

    def _send_odometry(self, now: int, s: VehicleState) -> None:
        """PX4's ODOMETRY stream (``vehicle_odometry``, the EKF's output): local NED pose, body-FRD velocity and
        rates, and ``reset_counter``, which changes at every EKF position or yaw reset (LOCAL_POSITION_NED has
        none). Covariances unknown (NaN), as PX4 sends its variances only on the diagonal."""
        m = mavlink2
        R = rotation_from_quat_wxyz(s.q_wxyz)
        v_body = R.T @ s.vel_ned_m_s
        w = s.ang_vel_frd_rad_s
        p = self._local_ned(s.pos_ned_m)
        nan21 = [math.nan] * 21
        reset = (self.fusion.reset_counter if self.fusion is not None else 0) + self._origin.resets
        if self._ekf_resets is not None:  # PX4: the sum of EKF2's quaternion, velocity and position reset counts
            reset += int(self._ekf_resets(now))
        self._send(self._mav.odometry_encode(
            self._boot_us(now), m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_BODY_FRD, p[0], p[1], p[2],
            [float(x) for x in s.q_wxyz], v_body[0], v_body[1], v_body[2], w[0], w[1], w[2], nan21, nan21,
            reset % 256, m.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100))

    def _send_imu(self, now: int, s: VehicleState) -> None:
        a, w = s.accel_frd_m_s2, s.ang_vel_frd_rad_s
        R = rotation_from_quat_wxyz(s.q_wxyz)
        mag = R.T @ np.array([0.19, 0.0, 0.45])  # a mid-latitude Earth field in NED, gauss
        alt_m = self.config.home.alt_m - float(s.pos_ned_m[2])
        press_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt_m) ** 5.25588
        self._send(self._mav.highres_imu_encode(
            self._boot_us(now), a[0], a[1], a[2], w[0], w[1], w[2], mag[0], mag[1], mag[2],
            press_hpa, 0.0, alt_m, 25.0, 0x1BFF, 0))

    def _send_home(self, now: int, s: VehicleState) -> None:
        h = self.config.home
        x, y, z = self._local_ned(np.zeros(3))  # home in the local frame (PX4 sends it too)
        self._send(self._mav.home_position_encode(
            int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)), int(round(h.alt_m * 1000)),
            float(x), float(y), float(z), (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, self._boot_us(now)))

    def _send_gps_origin(self, now: int, force: bool = True) -> bool:
        """GPS_GLOBAL_ORIGIN of the current origin (``time_usec``: the boot time it was set, PX4's
        ``ref_timestamp``); without ``force`` only if set or changed since last sent. False: nothing sent."""
        o = self._origin.to_announce(force)
        if o is None:
            return False
        self._send(self._mav.gps_global_origin_encode(
            int(round(o.lat_deg * 1e7)), int(round(o.lon_deg * 1e7)), int(round(o.alt_m * 1000)),
            self._origin.set_at_boot_us))
        return True

    def _stream_gps_origin(self, now: int, s: VehicleState) -> None:
        """PX4's GPS_GLOBAL_ORIGIN stream: sends only when the origin was set or changed since it last did."""
        self._send_gps_origin(now, force=False)

    def _send_extended_sys_state(self, now: int, s: VehicleState) -> None:
        m = mavlink2
        landed = m.MAV_LANDED_STATE_IN_AIR if s.in_air else m.MAV_LANDED_STATE_ON_GROUND
        self._send(self._mav.extended_sys_state_encode(m.MAV_VTOL_STATE_MC, landed))

    def _send_sys_status(self, now: int, s: VehicleState) -> None:
        m = mavlink2
        sensors = (m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | m.MAV_SYS_STATUS_SENSOR_3D_MAG | m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | m.MAV_SYS_STATUS_SENSOR_GPS)
        self._send(self._mav.sys_status_encode(sensors, sensors, sensors, 250, 16000, 1500, 80,
                                               0, 0, 0, 0, 0, 0))

    def _send_system_time(self, now: int, s: VehicleState) -> None:
        self._send(self._mav.system_time_encode(time.time_ns() // 1000, self._boot_ms(now)))

    def _send_timesync_request(self, now: int, s: VehicleState) -> None:
        self._send(self._mav.timesync_encode(0, self._boot_us(now) * 1000))

    def _send_autopilot_version(self) -> None:
        m = mavlink2
        caps = (m.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | m.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | m.MAV_PROTOCOL_CAPABILITY_MISSION_INT | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | m.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | m.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | m.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
        # PX4 1.15.0 release (version word: major<<24 | minor<<16 | patch<<8 | FIRMWARE_VERSION_TYPE_OFFICIAL)
        sw = (1 << 24) | (15 << 16) | (0 << 8) | 255
        self._send(self._mav.autopilot_version_encode(
            caps, sw, sw, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011, 0x4D4F434B41503031, [0] * 18))

