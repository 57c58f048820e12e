"""The link's configuration, enums and field checks (:class:`LinkConfig`, :class:`LinkTrust`, ...).

Split verbatim out of :mod:`companion.io.mavsdk_link` (issue 24), which re-exports every name; see its docstring.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from companion.errors import ConfigError, ValidationError, require_finite
from companion.io.mavlink_gate import GateConfig

logger = logging.getLogger(__name__)


#: URL schemes MAVSDK 4 accepts (``udp://`` / ``tcp://`` are its deprecated spellings of udpin/tcpout)
URL_SCHEMES = ("udpin", "udpout", "tcpin", "tcpout", "serial", "serial_flowcontrol", "udp", "tcp")


#: MAV_AUTOPILOT values of the flight controllers the link binds to
AUTOPILOT_TYPES = {12: "PX4", 3: "ARDUPILOTMEGA"}
#: MAV_TYPE values of vehicles (a flight controller's HEARTBEAT ``type``); not GCS (6), onboard controller (18),
#: gimbal (26), ADS-B (27), camera (30) and the other peripheral types
VEHICLE_TYPES = frozenset({1, 2, 3, 4, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 19, 20, 21, 22, 23, 24, 25, 28,
                           29, 35, 43, 45, 46, 47})


def claims_autopilot(fields: dict[str, Any]) -> bool:
    """Whether HEARTBEAT ``fields`` say "I am a vehicle's PX4 or ArduPilot flight controller"."""
    return int(fields.get("autopilot", -1)) in AUTOPILOT_TYPES and int(fields.get("type", -1)) in VEHICLE_TYPES


@dataclass(frozen=True)
class LinkTrust:
    """Who the link hears (a snapshot, :meth:`MavsdkLink.trust`); times on the app's clock (µs).

    - ``autopilot``: the bound (system id, component id);
    - ``last_heard_usec``: arrival of the newest message of any kind from it; ``last_heartbeat_usec``: of its
      newest HEARTBEAT;
    - ``foreign``: messages ignored, by ``"<sysid>/<compid> <MESSAGE>"``;
    - ``rogue_autopilots``: other components whose HEARTBEAT claims to be a vehicle's autopilot;
    - ``stranger_timesync_usec``: arrival of the newest TIMESYNC answer from another component (MAVSDK applies
      it to the outgoing time base); ``timesync_usec``: of the autopilot's own newest answer.
    """

    autopilot: tuple[int, int] | None
    last_heard_usec: int | None = None
    last_heartbeat_usec: int | None = None
    foreign: dict[str, int] = field(default_factory=dict)
    rogue_autopilots: tuple[tuple[int, int], ...] = ()
    stranger_timesync_usec: int | None = None
    stranger_timesync_from: tuple[int, int] | None = None
    timesync_usec: int | None = None

    @property
    def foreign_total(self) -> int:
        return sum(self.foreign.values())

    @property
    def timesync_suspect(self) -> bool:
        """A stranger answered TIMESYNC after the autopilot last did: MAVSDK's time base may be its."""
        s, g = self.stranger_timesync_usec, self.timesync_usec
        return s is not None and (g is None or g <= s)


def validate_url(url: str) -> str:
    """Check a MAVSDK connection URL's shape (``udpin://0.0.0.0:14540``, ``tcpout://host:5760``,
    ``serial:///dev/ttyUSB0:921600``); raise ConfigError naming it otherwise."""
    scheme, sep, rest = url.partition("://")
    if not sep or scheme not in URL_SCHEMES or not rest:
        raise ConfigError(f"connection url {url!r}: expected one of {', '.join(s + '://' for s in URL_SCHEMES)}")
    if scheme.startswith("serial"):
        path, _, baud = rest.rpartition(":")
        if not path or not baud.isdigit():
            raise ConfigError(f"connection url {url!r}: serial needs serial:///dev/<device>:<baud>")
    else:
        host, _, port = rest.rpartition(":")
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(f"connection url {url!r}: needs a port 1..65535 after the host")
    return url


# ---- configuration ----------------------------------------------------------------------------
@dataclass(frozen=True)
class TelemetryRates:
    """Rates (Hz) to request from the autopilot on connect; 0 leaves PX4's default.

    PX4's onboard link already streams ATTITUDE_QUATERNION 50, LOCAL_POSITION_NED 30, HIGHRES_IMU 50;
    asking explicitly makes a link in another MAV_x_MODE (e.g. Normal: 3 Hz positions) usable too.
    """

    attitude_quaternion_hz: float = 50.0  # ATTITUDE_QUATERNION
    position_velocity_ned_hz: float = 30.0  # LOCAL_POSITION_NED
    imu_hz: float = 50.0  # HIGHRES_IMU
    raw_gps_hz: float = 5.0  # GPS_RAW_INT
    odometry_hz: float = 30.0  # ODOMETRY (its reset_counter: EKF resets, companion.core.gnss_anchor)
    home_hz: float = 1.0  # HOME_POSITION
    in_air_hz: float = 5.0  # EXTENDED_SYS_STATE

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if not (math.isfinite(v) and 0.0 <= v <= 500.0):
                raise ConfigError(f"telemetry rate {k} must be within [0, 500] Hz, got {v}")


@dataclass(frozen=True)
class LinkConfig:
    """How to reach the autopilot.

    - ``url``: MAVSDK connection URL (see :func:`validate_url`).
    - ``connect_timeout_s``: how long to wait for the autopilot's heartbeat.
    - ``latency_usec``: assumed one-way delay from the autopilot's measurement to our callback,
      subtracted from arrival stamps (1-3 ms on UDP/serial at 921600 baud; 0 on loopback).
    - ``rates``: message rates to request (``set_rates_on_connect``).
    - ``timesync``: run MAVLink TIMESYNC with the autopilot: answer its requests, ask once per HEARTBEAT
      (the link's own, on the rate-fitted clock of the module docstring; MAVSDK's is left off).
    - ``queue_size``: records kept per subscription when the consumer lags (oldest dropped).
    - ``route_mavsdk_log``: MAVSDK's log into Python logging (logger ``mavsdk``), see :func:`route_mavsdk_log`.
    - ``autopilot_system_id``: the autopilot's MAVLink system id (PX4 ``MAV_SYS_ID``, ArduPilot
      ``SYSID_THISMAV``); 0: the first autopilot MAVSDK discovers.
    - ``autopilot_component_id``: its component id (1 = ``MAV_COMP_ID_AUTOPILOT1``, PX4's ``MAV_COMP_ID`` and
      ArduPilot's default); 0: the first component of that system whose HEARTBEAT claims a vehicle's PX4 or
      ArduPilot autopilot. Telemetry from any other component is ignored (module docstring).
    """

    url: str = "udpin://127.0.0.1:14540"  # loopback: PX4 SITL's onboard link sends to localhost:14540
    connect_timeout_s: float = 10.0
    latency_usec: int = 2000
    rates: TelemetryRates = field(default_factory=TelemetryRates)
    set_rates_on_connect: bool = True
    timesync: bool = True
    queue_size: int = 256
    route_mavsdk_log: bool = True
    autopilot_system_id: int = 0
    autopilot_component_id: int = 1
    #: udpin/udpout through the app's own socket: one peer, one system, optional signing (companion.io.mavlink_gate)
    gate: GateConfig = field(default_factory=GateConfig)

    def __post_init__(self) -> None:
        validate_url(self.url)
        if not (math.isfinite(self.connect_timeout_s) and self.connect_timeout_s > 0):
            raise ConfigError(f"connect_timeout_s must be > 0, got {self.connect_timeout_s}")
        if self.latency_usec < 0:
            raise ConfigError(f"latency_usec must be >= 0, got {self.latency_usec}")
        if self.queue_size < 1:
            raise ConfigError(f"queue_size must be >= 1, got {self.queue_size}")
        for name in ("autopilot_system_id", "autopilot_component_id"):
            if not 0 <= getattr(self, name) <= 255:
                raise ConfigError(f"{name} must be within 0..255 (0: the first autopilot), got {getattr(self, name)}")


class OdometryFrame(enum.Enum):
    """ODOMETRY pose frames: MAV_FRAME_LOCAL_NED (1; MAVSDK's mocap plugin cannot write it, so it writes
    MOCAP_NED and the gate relabels it, :mod:`companion.io.mavlink_gate`), MAV_FRAME_LOCAL_FRD (20) and the
    deprecated MAV_FRAME_MOCAP_NED (14), whose position PX4 >= 1.14 drops."""

    LOCAL_NED = "LOCAL_NED"
    MOCAP_NED = "MOCAP_NED"
    LOCAL_FRD = "LOCAL_FRD"


class StatusSeverity(enum.IntEnum):
    """MAVLink MAV_SEVERITY (0 = most severe)."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


_CLOSED = object()

#: longest STATUSTEXT we send (MAVLink 2 chunking allows more; ground stations show a line)
STATUS_TEXT_MAX_CHARS = 200


# ---- validation helpers -----------------------------------------------------------------------
def _vec3(name: str, v: ArrayLike) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValidationError(f"{name} must have 3 elements, got shape {a.shape}")
    require_finite(name, a)
    return float(a[0]), float(a[1]), float(a[2])


def covariance_21(name: str, cov: ArrayLike | None) -> list[float]:
    """MAVLink covariance field from an upper triangle (21,) or a full symmetric 6x6; ``None`` ->
    ``[NaN]`` (MAVLink's "unknown"). Checks finiteness and non-negative variances."""
    if cov is None:
        return [math.nan]
    c = np.asarray(cov, dtype=np.float64)
    if c.shape == (6, 6):
        require_finite(name, c)
        if not np.allclose(c, c.T, atol=1e-9 * max(1.0, float(np.abs(c).max()))):
            raise ValidationError(f"{name}: 6x6 covariance is not symmetric")
        c = c[np.triu_indices(6)]
    c = c.reshape(-1)
    if c.shape != (21,):
        raise ValidationError(f"{name} must be 21 upper-triangle values or a 6x6 matrix, got {c.size} values")
    require_finite(name, c)
    diag = c[[0, 6, 11, 15, 18, 20]]
    if np.any(diag < 0):
        raise ValidationError(f"{name} has negative variances on its diagonal: {diag.tolist()}")
    return [float(x) for x in c]


def _time(name: str, time_usec: int) -> int:
    t = int(time_usec)
    if t != time_usec or t <= 0:
        raise ValidationError(f"{name} must be a positive integer of microseconds, got {time_usec!r}")
    return t


def _f(fields: dict[str, Any], key: str) -> float:
    """A float field of a raw message (libmav writes a non-finite float as null): NaN when absent or null."""
    v = fields.get(key)
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


def _u16(fields: dict[str, Any], key: str, scale: float) -> float:
    """A scaled uint16 field whose UINT16_MAX means "unknown" (NaN)."""
    v = _f(fields, key)
    return math.nan if v == 65535 else v * scale


_mavsdk_log_routed = False


def route_mavsdk_log() -> None:
    """Send MAVSDK's own log lines (normally printed to stderr in colour) to the ``mavsdk`` logger.

    Process-wide and idempotent (MAVSDK has one log callback per process); the entry point's logging
    configuration then decides what is shown.
    """
    global _mavsdk_log_routed
    if _mavsdk_log_routed:
        return
    from mavsdk import LogLevel, log_subscribe

    mlog = logging.getLogger("mavsdk")
    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO, LogLevel.WARN: logging.WARNING,
              LogLevel.ERROR: logging.ERROR}

    def handler(level: Any, message: str, file: str | None, line: int) -> bool:
        mlog.log(levels.get(level, logging.INFO), "%s (%s:%d)", message, file or "?", line)
        return True  # suppress MAVSDK's own printing

    log_subscribe(handler)
    _mavsdk_log_routed = True



def pose_covariance_from_sigmas(pos_sigma_m: Sequence[float], rpy_sigma_rad: Sequence[float]) -> list[float]:
    """Diagonal MAVLink covariance (21 values) from 1-sigma position (m) and roll/pitch/yaw (rad)."""
    s = np.concatenate([np.asarray(pos_sigma_m, float).reshape(3), np.asarray(rpy_sigma_rad, float).reshape(3)])
    return covariance_21("pose sigmas", np.diag(s**2))
