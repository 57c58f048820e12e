"""The mock autopilot's configuration, stream rates, parameters, helpers and example state functions.

Split verbatim out of :mod:`sitl.mock_autopilot` (issue 24), which re-exports every public name.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pymavlink.dialects.v20 import common as mavlink2

from companion.core.frames import (
    GeodeticPoint,
    quat_wxyz_from_rotation,
    rotation_from_euler_rpy,
)
from companion.errors import ValidationError
from sitl.mavlink_records import (
    Px4FlightMode,
    VehicleState,
)
from sitl.mock_origin import OriginMove

FloatArray: TypeAlias = NDArray[np.float64]


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port nothing is bound to right now (bind to port 0, read it back, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


#: ``state_fn(time_usec)``: the autopilot's belief at that time on the mock's clock. It may return
#: :class:`~sitl.mavlink_records.VehicleState` or any object with the same attributes
#: (see :meth:`VehicleState.coerce`).
StateFn = Callable[[int], Any]


# ---- configuration ----------------------------------------------------------------------------
@dataclass(frozen=True)
class StreamRates:
    """Telemetry rates in Hz (0 disables a stream). Defaults: PX4 onboard mode, trimmed where PX4
    streams faster than a companion needs (ATTITUDE 100 -> 50, GLOBAL_POSITION_INT 50 -> 10) to spare
    CPU on small SITL machines; :meth:`px4_onboard` gives PX4's own numbers."""

    heartbeat_hz: float = 1.0
    attitude_quaternion_hz: float = 50.0
    attitude_hz: float = 50.0
    local_position_ned_hz: float = 30.0
    global_position_int_hz: float = 10.0
    gps_raw_int_hz: float = 5.0
    highres_imu_hz: float = 50.0
    home_position_hz: float = 1.0
    extended_sys_state_hz: float = 5.0
    sys_status_hz: float = 1.0
    system_time_hz: float = 1.0
    timesync_hz: float = 10.0
    odometry_hz: float = 30.0

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if not (math.isfinite(v) and 0.0 <= v <= 1000.0):
                raise ValidationError(f"StreamRates.{k} must be within [0, 1000] Hz, got {v}")

    @staticmethod
    def px4_onboard() -> StreamRates:
        """PX4's ``MAVLINK_MODE_ONBOARD`` defaults (GPS_RAW_INT there is "on update": 10 Hz here)."""
        return StreamRates(attitude_hz=100.0, global_position_int_hz=50.0, gps_raw_int_hz=10.0,
                           home_position_hz=0.5, sys_status_hz=5.0)


#: PX4 parameters the mock serves (name -> value, is_int). The EKF2_EV_* set is what external vision
#: fusion reads (see deploy/ for what to set on a real vehicle); the emulated fusion reads them too.
DEFAULT_PARAMS: dict[str, tuple[float, bool]] = {
    "MAV_SYS_ID": (1, True),
    "SYS_AUTOSTART": (4001, True),
    "SYS_HITL": (0, True),
    "EKF2_EV_CTRL": (15, True),  # bit 0 hpos, 1 vpos, 2 vel, 3 yaw
    "EKF2_EV_DELAY": (0.0, False),  # ms
    "EKF2_EV_NOISE_MD": (0, True),  # 0: message covariance, 1: parameters
    "EKF2_EVP_NOISE": (0.1, False),  # m
    "EKF2_EVA_NOISE": (0.05, False),  # rad
    "EKF2_EVP_GATE": (5.0, False),  # sigma
    "EKF2_EVA_GATE": (3.0, False),  # sigma
    "EKF2_GPS_CTRL": (7, True),
    "EKF2_GPS_P_NOISE": (0.5, False),  # m
    "EKF2_HGT_REF": (1, True),  # 0 baro, 1 GNSS, 2 range, 3 vision
    "EKF2_EV_POS_X": (0.0, False),  # m, EV sensor position in body frame: 0, the app refers its pose to the body
    "EKF2_EV_POS_Y": (0.0, False),
    "EKF2_EV_POS_Z": (0.0, False),
    "EKF2_EV_QMIN": (0, True),
    "EKF2_DELAY_MAX": (200.0, False),  # ms, PX4's default
    "MAV_ODOM_LP": (0, True),
}

#: What a mis-configured vehicle has (``companion check`` must fail on it): the camera's offset entered in
#: EKF2_EV_POS_X although the app already refers its pose to the body, and an EV delay beyond EKF2_DELAY_MAX.
WRONG_PARAMS: dict[str, tuple[float, bool]] = {
    **DEFAULT_PARAMS,
    "EKF2_EV_POS_X": (0.12, False),
    "EKF2_EV_DELAY": (250.0, False),
}


@dataclass(frozen=True)
class GpsReport:
    """What GPS_RAW_INT reports besides the position (fix quality, 1-sigma accuracies)."""

    fix_type: int = mavlink2.GPS_FIX_TYPE_3D_FIX
    satellites: int = 14
    hdop: float = 0.7
    vdop: float = 1.0
    h_acc_m: float = 0.5
    v_acc_m: float = 0.8


@dataclass(frozen=True)
class MockAutopilotConfig:
    """Where to send (the companion's ``udpin`` address), who we are, the home position and rates."""

    host: str = "127.0.0.1"
    port: int = 14540
    system_id: int = 1
    component_id: int = 1
    home: GeodeticPoint = field(default_factory=lambda: GeodeticPoint(53.5506, 8.5867, 5.0))
    rates: StreamRates = field(default_factory=StreamRates)
    gps: GpsReport = field(default_factory=GpsReport)
    params: dict[str, tuple[float, bool]] = field(default_factory=lambda: dict(DEFAULT_PARAMS))
    nav_history_s: float = 10.0
    #: the boot-time clock (every MAVLink time field) runs at ``clock_rate`` x the host clock, as a lockstep
    #: simulator's does at its real-time factor (Gazebo's is rarely exactly 1; 0.973-0.98 has been measured)
    #: and its velocities and body rates are per second of that clock (the flight itself runs on host time)
    clock_rate: float = 1.0
    #: the EKF origin (LOCAL_POSITION_NED's 0, 0, 0): None is ``home``; set ``origin_delay_s`` after boot
    origin: GeodeticPoint | None = None
    origin_delay_s: float = 0.0
    origin_moves: tuple[OriginMove, ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.clock_rate) and 0.5 <= self.clock_rate <= 2.0):
            raise ValidationError(f"mock autopilot clock_rate must be within [0.5, 2], got {self.clock_rate}")
        if not 0 < self.port < 65536:
            raise ValidationError(f"mock autopilot port must be within 1..65535, got {self.port}")
        if not (1 <= self.system_id <= 255 and 1 <= self.component_id <= 255):
            raise ValidationError("mock autopilot system_id/component_id must be within 1..255")


# ---- what it records --------------------------------------------------------------------------
def _frame_name(frame_id: int) -> str:
    if frame_id == 14:  # deprecated MAV_FRAME_MOCAP_NED, "RESERVED_14" in pymavlink, still sent by MAVSDK
        return "MAV_FRAME_MOCAP_NED"
    entry = mavlink2.enums["MAV_FRAME"].get(frame_id)
    return entry.name if entry is not None else f"MAV_FRAME_{frame_id}"


# ---- the autopilot ----------------------------------------------------------------------------
class _UdpWriter:
    """File-like sink for pymavlink's ``MAVLink.send``: one datagram per message."""

    def __init__(self, sock: socket.socket, dest: tuple[str, int]) -> None:
        self.sock = sock
        self.dest = dest
        self.errors = 0

    def write(self, buf: bytes) -> None:
        try:
            self.sock.sendto(buf, self.dest)
        except OSError:
            self.errors += 1  # nobody listening yet (ICMP port unreachable): PX4 keeps sending too


@dataclass
class _Stream:
    name: str
    msg_id: int
    default_hz: float
    send: Callable[[int, VehicleState], None]
    hz: float = 0.0
    next_due_usec: int = 0
    sent: int = 0


class _TimesyncEstimator:
    """Offset between the companion's clock and ours from our TIMESYNC requests (PX4's scheme).

    Like PX4's ``Timesync::add_sample`` it smooths with a double exponential filter (the offset and its
    drift per sample, the skew), so an offset that drifts, as it does when the clocks run at different rates,
    is tracked without a steady lag.
    """

    def __init__(self) -> None:
        self.offset_ns: float | None = None
        self.skew_ns: float = 0.0
        self.samples = 0

    def update(self, ts1_ns: int, tc1_ns: int, now_ns: int) -> None:
        rtt = now_ns - ts1_ns
        if rtt < 0 or rtt > 10_000_000:  # > 10 ms round trip: not a useful sample
            return
        offset = (ts1_ns + now_ns) / 2.0 - tc1_ns  # ours = theirs + offset
        if self.offset_ns is None or abs(offset - self.offset_ns) > 100_000_000:
            self.offset_ns, self.skew_ns, self.samples = offset, 0.0, 1
        else:
            alpha = 0.5 if self.samples < 5 else 0.05
            prev = self.offset_ns
            self.offset_ns = alpha * offset + (1.0 - alpha) * (prev + self.skew_ns)
            self.skew_ns = 0.05 * (self.offset_ns - prev) + 0.95 * self.skew_ns
            self.samples += 1

    @property
    def converged(self) -> bool:
        return self.offset_ns is not None and self.samples >= 5


def constant_state(state: VehicleState) -> StateFn:
    """A ``state_fn`` that always returns ``state`` (for tests and ``sitl autopilot --pattern hover``)."""

    def fn(_time_usec: int) -> VehicleState:
        return state

    return fn


def circle_state(center_ned_m: ArrayLike = (0.0, 0.0, -20.0), radius_m: float = 10.0,
                 period_s: float = 60.0, t0_usec: int | None = None) -> StateFn:
    """A ``state_fn`` flying a horizontal circle at constant speed, nose along the track.

    A test pattern, not a flight model: the attitude stays level while the IMU reports the centripetal
    specific force."""
    c = np.asarray(center_ned_m, dtype=np.float64)
    omega = 2.0 * math.pi / period_s
    start: list[int] = [] if t0_usec is None else [t0_usec]

    def fn(time_usec: int) -> VehicleState:
        if not start:
            start.append(time_usec)
        th = omega * (time_usec - start[0]) * 1e-6
        pos = c + radius_m * np.array([math.cos(th), math.sin(th), 0.0])
        vel = radius_m * omega * np.array([-math.sin(th), math.cos(th), 0.0])
        yaw = th + math.pi / 2.0
        # centripetal acceleration towards the centre, seen by the accelerometer as specific force
        acc_ned = -radius_m * omega**2 * np.array([math.cos(th), math.sin(th), 0.0]) - np.array([0, 0, 9.80665])
        R = rotation_from_euler_rpy(0.0, 0.0, yaw)
        return VehicleState(pos, vel, quat_wxyz_from_rotation(R), np.array([0.0, 0.0, omega]), R.T @ acc_ned,
                            armed=True, in_air=True, flight_mode=Px4FlightMode.MISSION)

    return fn

