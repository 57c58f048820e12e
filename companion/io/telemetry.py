"""Typed autopilot telemetry records, the autopilot-to-companion clock mapping, and the pose buffer.

Pure Python/numpy: nothing here imports MAVSDK, so the records and the buffer are usable (and testable)
without a link. :mod:`companion.io.mavsdk_link` produces the records; the pipeline feeds them into a
:class:`TelemetryBuffer` and asks it for the vehicle pose at each camera frame's capture time.

Time base
---------
Every ``time_usec`` in these records is the **companion's monotonic clock** in integer microseconds
(``time.monotonic_ns() // 1000``), the same clock the frame sources stamp camera frames with.

MAVSDK hands most telemetry over without the autopilot's timestamp (``PositionVelocityNed``,
``HomePosition``'s use, armed/in-air/flight mode carry none), so those records are stamped on
arrival, in MAVSDK's callback thread, minus a configured one-way link latency
(``arrival - latency_usec``). A few MAVSDK structs do carry the autopilot's time
(``Quaternion.timestamp_us`` from ``ATTITUDE_QUATERNION.time_boot_ms``, ``Imu.timestamp_us`` from
``HIGHRES_IMU.time_usec``, ``RawGps.timestamp_us`` from ``GPS_RAW_INT.time_usec``); for those a
:class:`~companion.io.clock.ClockMapper` removes the arrival jitter: it fits the lower envelope of
``arrival - autopilot_time`` (the least-delayed messages) over a sliding window, the autopilot clock's
offset and rate, and maps ``autopilot_time + offset(autopilot_time) - latency_usec``. Both paths therefore
agree on the same latency assumption; the mapped path simply drops the scheduling jitter of the callback thread. The raw
autopilot time is kept in ``autopilot_time_usec`` for diagnostics. An autopilot reboot (its clock
jumping back by more than a second) resets the mapper.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.frames import GeodeticPoint, Pose, rotation_from_quat_wxyz
from companion.errors import ValidationError
from companion.io.clock import ClockMapper as ClockMapper  # re-export: it lived here before

logger = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


# ---- records ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class AttitudeSample:
    """Vehicle attitude ``q_wxyz`` of ``R_world_body`` (FRD -> local NED) at ``time_usec``.

    ``autopilot_time_usec`` is the autopilot's own timestamp (time since its boot) when MAVSDK
    provided one, else None.
    """

    time_usec: int
    q_wxyz: Quat
    autopilot_time_usec: int | None = None


@dataclass(frozen=True)
class PositionSample:
    """Local NED position (m) and velocity (m/s) of the vehicle at ``time_usec``; ``autopilot_time_usec``: the
    autopilot's own stamp (LOCAL_POSITION_NED ``time_boot_ms``) when known."""

    time_usec: int
    pos_ned_m: Vec3
    vel_ned_m_s: Vec3
    autopilot_time_usec: int | None = None


class GpsFixType(enum.IntEnum):
    """GNSS fix type, numbered as MAVSDK's ``FixType`` (and MAVLink's GPS_FIX_TYPE up to RTK fixed)."""

    NO_GPS = 0
    NO_FIX = 1
    FIX_2D = 2
    FIX_3D = 3
    FIX_DGPS = 4
    RTK_FLOAT = 5
    RTK_FIXED = 6


@dataclass(frozen=True)
class GpsSample:
    """Raw GNSS solution (GPS_RAW_INT): WGS-84 lat/lon in degrees, altitude AMSL in metres.

    Accuracies are 1-sigma as the receiver reports them (NaN when unknown); ``hdop``/``vdop`` are
    dimensionless.
    """

    time_usec: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    hdop: float
    vdop: float
    speed_m_s: float
    cog_deg: float
    h_acc_m: float
    v_acc_m: float
    autopilot_time_usec: int | None = None
    #: GPS_RAW_INT ``fix_type`` (GPS_FIX_TYPE: 0/1 no fix, 2 2D, 3 3D, 4 DGPS, 5/6 RTK float/fixed, 7 static,
    #: 8 PPP); a receiver without a fix still reports its last or zero position, which must not be used
    fix_type: int = 3

    @property
    def has_3d_fix(self) -> bool:
        """A 3D fix or better (the fix PX4's EKF2 requires before it fuses GNSS)."""
        return self.fix_type >= 3


@dataclass(frozen=True)
class GpsInfoSample:
    """Fix type and satellite count (from GPS_RAW_INT as well)."""

    time_usec: int
    num_satellites: int
    fix_type: GpsFixType


@dataclass(frozen=True)
class ImuSample:
    """HIGHRES_IMU: specific force (m/s^2) and angular rate (rad/s) in body FRD, field in gauss."""

    time_usec: int
    accel_frd_m_s2: Vec3
    gyro_frd_rad_s: Vec3
    mag_frd_gauss: Vec3
    temperature_degc: float
    autopilot_time_usec: int | None = None


@dataclass(frozen=True)
class HomeSample:
    """Home position: the origin the autopilot's local NED frame refers to.

    ``alt_m`` is the altitude as the autopilot reports it (AMSL in MAVLink). ``time_usec`` is the
    arrival time (0 when built by hand).
    """

    lat_deg: float
    lon_deg: float
    alt_m: float
    time_usec: int = 0

    @property
    def geodetic(self) -> GeodeticPoint:
        return GeodeticPoint(self.lat_deg, self.lon_deg, self.alt_m)


@dataclass(frozen=True)
class FlightState:
    """Armed / in-air / flight mode (MAVSDK ``FlightMode`` name, e.g. ``"POSCTL"``, ``"MISSION"``)."""

    armed: bool
    in_air: bool
    flight_mode: str
    time_usec: int = 0


@dataclass(frozen=True)
class ConnectionState:
    """MAVSDK's view of the autopilot link: heartbeats arriving (``connected``) or timed out."""

    time_usec: int
    connected: bool


# ---- clock mapping: moved to companion.io.clock (re-exported here) ---------------------------


# ---- pose buffer ------------------------------------------------------------------------------
class PoseStatus(enum.Enum):
    """Why :meth:`TelemetryBuffer.pose_at` did or did not return a pose."""

    OK = "ok"  # bracketed by samples close enough in time (or extrapolated within the margin)
    GAP = "gap"  # the bracketing samples of a stream are further apart than max_gap_usec
    STALE = "stale"  # the query is newer than the newest sample by more than the margin
    NO_DATA = "no_data"  # a stream has no (finite) sample yet
    OUT_OF_RANGE = "out_of_range"  # the query is older than the oldest buffered sample


@dataclass(frozen=True)
class PoseLookup:
    """Result of a pose query. ``T_world_body`` is None unless ``status`` is OK.

    ``extrapolated_usec`` > 0 when the query lay beyond the newest sample (by that much, at most
    ``max_extrapolation_usec``) and the pose was extrapolated (position with the last velocity,
    attitude with the last angular rate). ``detail`` says which stream caused a non-OK status.
    """

    time_usec: int
    status: PoseStatus
    T_world_body: Pose | None = None
    vel_ned_m_s: Vec3 | None = None
    extrapolated_usec: int = 0
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status is PoseStatus.OK


@dataclass(frozen=True)
class TelemetryBufferConfig:
    """Limits of :class:`TelemetryBuffer` (all times µs).

    Defaults suit PX4's onboard-link rates (attitude 50 Hz, local position 30 Hz): 4000 samples keep
    80 s of attitude; a gap over 100 ms means several lost messages; 50 ms of extrapolation covers one
    position period plus link latency for a frame captured "now".
    """

    capacity: int = 4000
    max_gap_usec: int = 100_000
    max_extrapolation_usec: int = 50_000

    def __post_init__(self) -> None:
        if self.capacity < 2:
            raise ValidationError(f"telemetry buffer capacity must be >= 2, got {self.capacity}")
        if self.max_gap_usec <= 0 or self.max_extrapolation_usec < 0:
            raise ValidationError("telemetry buffer max_gap_usec must be > 0 and max_extrapolation_usec >= 0")


class _Ring:
    """Chronological sample store: times (N,) int64 and values (N, D) float64, bounded to ``capacity``.

    Backed by arrays of twice the capacity; when the end is reached the newest ``capacity`` rows are
    moved to the front (amortised O(1) append), so the live window is always one contiguous,
    sorted slice that ``np.searchsorted`` can bisect.
    """

    def __init__(self, capacity: int, dim: int) -> None:
        self.capacity = capacity
        self._t = np.zeros(2 * capacity, dtype=np.int64)
        self._v = np.zeros((2 * capacity, dim), dtype=np.float64)
        self._start = 0
        self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    def append(self, t: int, v: NDArray[np.float64]) -> bool:
        """Append a sample newer than the last; an equal time replaces it; an older one is refused."""
        if self._end > self._start:
            last = int(self._t[self._end - 1])
            if t < last:
                return False
            if t == last:
                self._v[self._end - 1] = v
                return True
        if self._end == self._t.shape[0]:
            keep = self.capacity - 1
            self._t[:keep] = self._t[self._end - keep : self._end]
            self._v[:keep] = self._v[self._end - keep : self._end]
            self._start, self._end = 0, keep
        self._t[self._end] = t
        self._v[self._end] = v
        self._end += 1
        if self._end - self._start > self.capacity:
            self._start += 1
        return True

    @property
    def times(self) -> NDArray[np.int64]:
        return self._t[self._start : self._end]

    @property
    def values(self) -> NDArray[np.float64]:
        return self._v[self._start : self._end]


def _slerp(q0: NDArray[np.float64], q1: NDArray[np.float64], a: float) -> NDArray[np.float64]:
    """Shortest-path slerp between unit quaternions (w, x, y, z); ``a`` may slightly exceed [0, 1]."""
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
    else:
        th = math.acos(min(1.0, d))
        s = math.sin(th)
        q = (math.sin((1.0 - a) * th) / s) * q0 + (math.sin(a * th) / s) * q1
    return q / np.linalg.norm(q)


class TelemetryBuffer:
    """Bounded history of attitude, position, IMU and GPS samples with pose look-up by time.

    Thread-safe (one lock): the asyncio telemetry tasks add, the keyframe worker queries.
    Non-finite samples are dropped and counted in :attr:`rejected`; so are samples older than the
    newest one already stored (times must increase per stream).
    """

    def __init__(self, config: TelemetryBufferConfig | None = None) -> None:
        self.config = config or TelemetryBufferConfig()
        cap = self.config.capacity
        self._att = _Ring(cap, 4)
        self._pos = _Ring(cap, 6)
        self._imu: deque[ImuSample] = deque(maxlen=cap)
        self._gps: deque[GpsSample] = deque(maxlen=cap)
        self._lock = threading.Lock()
        self.rejected = 0
        self.latest_home: HomeSample | None = None
        self.latest_flight_state: FlightState | None = None
        self.latest_gps_info: GpsInfoSample | None = None

    # ---- input -----------------------------------------------------------------------------
    def _reject(self, what: str, sample: object) -> bool:
        self.rejected += 1
        if self.rejected <= 5 or self.rejected % 1000 == 0:
            logger.warning("telemetry buffer: dropped %s sample %r (%d dropped so far)", what, sample,
                           self.rejected)
        return False

    def add_attitude(self, s: AttitudeSample) -> bool:
        q = np.asarray(s.q_wxyz, dtype=np.float64)
        n = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
        if not np.all(np.isfinite(q)) or n < 0.5 or n > 2.0:
            return self._reject("attitude", s)
        q = q / n
        with self._lock:
            prev = self._att.values[-1] if len(self._att) else None
            if prev is not None and float(np.dot(prev, q)) < 0.0:
                q = -q  # keep consecutive quaternions in one hemisphere
            return self._att.append(int(s.time_usec), q) or self._reject("out-of-order attitude", s)

    def add_position(self, s: PositionSample) -> bool:
        v = np.concatenate([np.asarray(s.pos_ned_m, dtype=np.float64), np.asarray(s.vel_ned_m_s, dtype=np.float64)])
        if v.shape != (6,) or not np.all(np.isfinite(v[:3])):
            return self._reject("position", s)
        if not np.all(np.isfinite(v[3:])):
            v[3:] = np.nan  # velocity unknown: interpolation still works, extrapolation will refuse
        with self._lock:
            return self._pos.append(int(s.time_usec), v) or self._reject("out-of-order position", s)

    def add_imu(self, s: ImuSample) -> None:
        with self._lock:
            self._imu.append(s)

    def add_gps(self, s: GpsSample) -> None:
        with self._lock:
            self._gps.append(s)

    def add(self, record: object) -> None:
        """Route any telemetry record to its store (unknown record types are ignored)."""
        if isinstance(record, AttitudeSample):
            self.add_attitude(record)
        elif isinstance(record, PositionSample):
            self.add_position(record)
        elif isinstance(record, ImuSample):
            self.add_imu(record)
        elif isinstance(record, GpsSample):
            self.add_gps(record)
        elif isinstance(record, GpsInfoSample):
            self.latest_gps_info = record
        elif isinstance(record, HomeSample):
            self.latest_home = record
        elif isinstance(record, FlightState):
            self.latest_flight_state = record

    # ---- queries ---------------------------------------------------------------------------
    def latest_time_usec(self) -> int | None:
        """Time of the newest sample for which a pose exists (the older of the two streams' newest)."""
        with self._lock:
            if not len(self._att) or not len(self._pos):
                return None
            return int(min(self._att.times[-1], self._pos.times[-1]))

    def imu_between(self, t0_usec: int, t1_usec: int) -> list[ImuSample]:
        """IMU samples with ``t0 < time_usec <= t1`` (oldest first)."""
        with self._lock:
            return [s for s in self._imu if t0_usec < s.time_usec <= t1_usec]

    def latest_gps(self) -> GpsSample | None:
        with self._lock:
            return self._gps[-1] if self._gps else None

    def _locate(self, ring: _Ring, t: int, name: str) -> tuple[PoseStatus, int, float, int, str]:
        """(status, index i, alpha, extrapolated_usec, detail): value = lerp(v[i], v[i+1], alpha)."""
        times = ring.times
        n = times.shape[0]
        if n == 0:
            return PoseStatus.NO_DATA, 0, 0.0, 0, f"no {name} sample yet"
        if t < times[0]:
            return PoseStatus.OUT_OF_RANGE, 0, 0.0, 0, (
                f"{name}: query {t} us is {int(times[0]) - t} us older than the oldest buffered sample")
        if t >= times[-1]:
            ahead = t - int(times[-1])
            if ahead > self.config.max_extrapolation_usec:
                return PoseStatus.STALE, 0, 0.0, 0, (
                    f"{name}: newest sample is {ahead} us older than the query "
                    f"(margin {self.config.max_extrapolation_usec} us)")
            if n == 1 or ahead == 0:
                return PoseStatus.OK, n - 1, 0.0, ahead, ""
            # extrapolate along the last segment (only used for attitude; position uses velocity)
            dt = int(times[-1] - times[-2])
            if dt > self.config.max_gap_usec:
                return PoseStatus.OK, n - 1, 0.0, ahead, ""
            return PoseStatus.OK, n - 2, 1.0 + ahead / dt, ahead, ""
        i = int(np.searchsorted(times, t, side="right")) - 1
        dt = int(times[i + 1] - times[i])
        if dt > self.config.max_gap_usec:
            return PoseStatus.GAP, i, 0.0, 0, (
                f"{name}: {dt} us between the samples around {t} us (limit {self.config.max_gap_usec} us)")
        return PoseStatus.OK, i, (t - int(times[i])) / dt, 0, ""

    def pose_at(self, time_usec: int) -> PoseLookup:
        """``T_world_body`` at ``time_usec``: slerp of attitude, lerp of position between the samples
        bracketing the time; extrapolates at most ``max_extrapolation_usec`` past the newest sample.
        """
        t = int(time_usec)
        with self._lock:
            sa, ia, aa, ea, da = self._locate(self._att, t, "attitude")
            sp, ip, ap, ep, dp = self._locate(self._pos, t, "position")
            if sa is not PoseStatus.OK or sp is not PoseStatus.OK:
                # report the attitude problem first unless only position is at fault
                status, detail = (sa, da) if sa is not PoseStatus.OK else (sp, dp)
                return PoseLookup(t, status, detail=detail)
            qv = self._att.values
            q = qv[ia] if aa == 0.0 else _slerp(qv[ia], qv[ia + 1], aa)
            pv = self._pos.values
            if ep > 0:
                last = pv[-1]
                if not np.all(np.isfinite(last[3:])):
                    return PoseLookup(t, PoseStatus.STALE, detail="position: cannot extrapolate without velocity")
                pos = last[:3] + last[3:] * (ep * 1e-6)
                vel = last[3:]
            else:
                pos = pv[ip, :3] + ap * (pv[ip + 1, :3] - pv[ip, :3]) if ap > 0.0 else pv[ip, :3]
                vel = pv[ip, 3:] + ap * (pv[ip + 1, 3:] - pv[ip, 3:]) if ap > 0.0 else pv[ip, 3:]
        T = Pose(rotation_from_quat_wxyz(q), pos)
        v = tuple(float(x) for x in vel) if np.all(np.isfinite(vel)) else None
        return PoseLookup(t, PoseStatus.OK, T, v, max(ea, ep))  # type: ignore[arg-type]


def as_vec3(x: ArrayLike, name: str) -> Vec3:
    """Tuple of three floats (for building records from arrays); shape checked."""
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValidationError(f"{name} must have 3 elements, got shape {a.shape}")
    return (float(a[0]), float(a[1]), float(a[2]))
