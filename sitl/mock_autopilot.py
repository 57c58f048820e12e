"""A PX4-like autopilot for SITL: real MAVLink 2 (pymavlink) over loopback UDP towards a companion.

What it does, the way PX4's ``mavlink`` module on an onboard link (``MAV_x_MODE = Onboard``) does:

- **Streams** HEARTBEAT (``MAV_AUTOPILOT_PX4``, ``MAV_TYPE_QUADROTOR``, PX4 custom mode encoding),
  ATTITUDE_QUATERNION, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_RAW_INT, HIGHRES_IMU,
  HOME_POSITION, EXTENDED_SYS_STATE, SYS_STATUS, SYSTEM_TIME, ODOMETRY (with the EKF's ``reset_counter``)
  and TIMESYNC requests, each at its own
  rate (:class:`StreamRates`; ``SET_MESSAGE_INTERVAL`` changes them at run time, as on PX4).
- **Answers** what MAVSDK sends on connect and later: ``MAV_CMD_REQUEST_MESSAGE`` (AUTOPILOT_VERSION,
  HOME_POSITION, GPS_GLOBAL_ORIGIN and any streamed message), ``MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES``,
  ``MAV_CMD_SET_MESSAGE_INTERVAL`` / ``GET_MESSAGE_INTERVAL`` (COMMAND_ACK accepted), unknown commands
  with ``MAV_RESULT_UNSUPPORTED``; TIMESYNC requests; PING; PARAM_REQUEST_LIST / _READ / PARAM_SET on a
  small table of PX4 parameters (the external-vision ones: ``EKF2_EV_CTRL`` ...; INT32 values are sent
  byte-wise, as PX4 does); MISSION_REQUEST_LIST with an empty mission.
- Has an **EKF origin** (:attr:`MockAutopilotConfig.origin`, the home point by default) and sends
  GPS_GLOBAL_ORIGIN the way PX4's ``GPS_GLOBAL_ORIGIN`` stream does: once when the origin is set (which may be
  ``origin_delay_s`` after boot, PX4's first GNSS fix), again whenever it changes, and on
  ``MAV_CMD_REQUEST_MESSAGE`` (refused with ``MAV_RESULT_FAILED`` while no origin is set, as PX4's
  ``request_message`` fails then). LOCAL_POSITION_NED, ODOMETRY and HOME_POSITION's x/y/z are about that origin.
  :meth:`MockAutopilot.set_origin` moves it in flight (an EKF origin reset: the local frame jumps and ODOMETRY's
  ``reset_counter`` steps, as PX4's does), :meth:`MockAutopilot.reboot` goes silent, restarts its boot clock and
  sets a new origin later; :attr:`MockAutopilotConfig.origin_moves` schedules such moves.
- **Records** every VISION_POSITION_ESTIMATE and ODOMETRY it receives (:class:`ReceivedEstimate`, with
  the arrival time and the estimate's time mapped onto this autopilot's clock through TIMESYNC, as
  PX4's ``MavlinkTimesync::sync_stamp`` does) and every STATUSTEXT (chunks reassembled). These records and
  :class:`VehicleState` live in :mod:`sitl.mavlink_records` (shared with :mod:`sitl.ekf_fusion`, so neither
  module imports the other for them); they are re-exported here.
- Optionally **fuses** the received estimates (:mod:`sitl.ekf_fusion`) so that the telemetry it sends
  is the corrected estimate, like EKF2 output, for closed-loop tests. GPS_RAW_INT stays the receiver's fix
  (the state before fusion), as on PX4; :meth:`MockAutopilot.inject_reset` steps the EKF's output and its
  ``reset_counter`` as an EKF reset does.

The vehicle state comes from ``state_fn(time_usec) -> VehicleState``, called with this mock's clock
(``clock()``, by default the host's monotonic clock in µs, the same clock the companion stamps with
when both run on one machine). MAVLink time fields carry "time since boot" (``clock() - boot``), as
PX4 does. Pass the GPS/IMU-erroneous state, not ground truth: this is what the autopilot believes.

It runs in one background thread (``start()``/``stop()`` or ``with MockAutopilot(...)``); every
accessor is thread-safe. ``sitl autopilot`` runs one in its own process.
"""

from __future__ import annotations

import bisect
import logging
import math
import select
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pymavlink.dialects.v20 import common as mavlink2

from companion.core.frames import (
    GeodeticPoint,
    euler_rpy_from_rotation,
    ned_to_geodetic,
    quat_wxyz_from_rotation,
    rotation_from_euler_rpy,
    rotation_from_quat_wxyz,
)
from companion.errors import LinkError, ValidationError
from companion.io.clock import monotonic_usec
from sitl.mavlink_records import (
    EstimateMessage,
    Px4FlightMode,
    ReceivedEstimate,
    ReceivedStatusText,
    VehicleState,
)
from sitl.mock_origin import MockOrigin, OriginMove

if TYPE_CHECKING:
    from sitl.ekf_fusion import VisionFusion

logger = logging.getLogger(__name__)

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


class MockAutopilot:
    """PX4-like MAVLink endpoint; see the module docstring. Use as a context manager."""

    def __init__(
        self,
        state_fn: StateFn,
        config: MockAutopilotConfig | None = None,
        *,
        fusion: VisionFusion | None = None,
        clock: Callable[[], int] = monotonic_usec,
        ekf_resets: Callable[[int], int] | None = None,
    ) -> None:
        self.config = config or MockAutopilotConfig()
        self._state_fn = state_fn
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

    # ---- lifecycle -----------------------------------------------------------------------------
    def start(self) -> MockAutopilot:
        if self._thread is not None:
            return self
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.config.host, 0))
        except OSError as exc:
            sock.close()
            raise LinkError(f"mock autopilot: cannot bind a UDP socket on {self.config.host}: {exc}") from exc
        sock.setblocking(False)
        self._sock = sock
        self._writer = _UdpWriter(sock, (self.config.host, self.config.port))
        mav = mavlink2.MAVLink(self._writer, srcSystem=self.config.system_id,
                               srcComponent=self.config.component_id)
        mav.robust_parsing = True
        self._mav = mav
        self._boot_usec = self._clock()
        self._origin.start(self.config.origin, self.config.origin_delay_s)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"mock-autopilot:{self.config.port}", daemon=True)
        self._thread.start()
        logger.info("mock autopilot sending to udp %s:%d from port %d", self.config.host, self.config.port,
                    sock.getsockname()[1])
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> MockAutopilot:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def local_port(self) -> int | None:
        """The UDP port this mock sends from (and receives the companion's replies on)."""
        return int(self._sock.getsockname()[1]) if self._sock is not None else None

    # ---- accessors (thread-safe) ---------------------------------------------------------------
    def estimates(self) -> list[ReceivedEstimate]:
        with self._lock:
            return list(self._estimates)

    def published_states(self) -> list[tuple[int, VehicleState]]:
        """With fusion: every (fused) state the streams sent, with its time on this mock's clock."""
        with self._lock:
            return list(self._published)

    def status_texts(self) -> list[ReceivedStatusText]:
        with self._lock:
            return list(self._status_texts)

    def received_counts(self) -> dict[str, int]:
        """Messages received so far, by MAVLink message name."""
        with self._lock:
            return dict(self._received)

    def sent_counts(self) -> dict[str, int]:
        with self._lock:
            return {s.name: s.sent for s in self._streams.values()}

    def stream_rates_hz(self) -> dict[str, float]:
        """Current rate of each stream (after any SET_MESSAGE_INTERVAL)."""
        with self._lock:
            return {s.name: s.hz for s in self._streams.values()}

    def companions(self) -> set[tuple[int, int]]:
        """(system id, component id) of every peer that sent us a HEARTBEAT."""
        with self._lock:
            return set(self._companions)

    def companion_status(self) -> dict[tuple[int, int], int]:
        """(system id, component id) -> MAV_STATE of that peer's latest HEARTBEAT."""
        with self._lock:
            return dict(self._companion_status)

    def param(self, name: str) -> float:
        with self._lock:
            return self._params[name][0]

    @property
    def timesync_offset_usec(self) -> float | None:
        """``our boot clock - companion clock`` in µs once TIMESYNC has converged, else None."""
        with self._lock:
            ts = self._timesync
            return ts.offset_ns / 1000.0 if ts.converged and ts.offset_ns is not None else None

    def wait_for(self, predicate: Callable[[MockAutopilot], bool], timeout_s: float) -> bool:
        """Block until ``predicate(self)`` holds (re-checked on every received message) or timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            if predicate(self):
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not self.running:
                return predicate(self)
            with self._cond:
                self._cond.wait(timeout=min(remaining, 0.1))

    @property
    def origin(self) -> GeodeticPoint | None:
        """The EKF origin now (None: not set yet, or rebooting)."""
        return self._origin.origin

    def set_origin(self, origin: GeodeticPoint) -> None:
        """An EKF origin reset in flight: the local frame is about ``origin`` from now on, ODOMETRY's
        ``reset_counter`` steps and GPS_GLOBAL_ORIGIN announces it on the stream's next tick (PX4: 1 Hz)."""
        self._origin.set(origin, self._boot_us(self._clock()))

    def reboot(self, down_s: float, origin: GeodeticPoint | None = None, origin_delay_s: float = 0.0) -> None:
        """Go silent for ``down_s`` (MAVSDK declares the link lost after 3 s), then boot again: the boot clock
        restarts, TIMESYNC is redone and the origin (``origin``, None: home) is set ``origin_delay_s`` later."""
        self._origin.reboot(down_s, origin, origin_delay_s)

    def _origin_tick(self, now: int) -> None:
        if self._origin.tick(now, lambda: self._boot_us(self._clock())):  # booted again
            with self._lock:
                self._boot_usec = now
                self._timesync = _TimesyncEstimator()

    def _silent(self, now: int) -> bool:
        return self._origin.silent(now)

    def _local_ned(self, pos_home_ned_m: FloatArray) -> FloatArray:
        return self._origin.local_ned(pos_home_ned_m)

    def inject_reset(self, d_pos_ned_m: ArrayLike, d_yaw_rad: float = 0.0) -> None:
        """An EKF reset of the autopilot's own: a step in what it publishes and a new ODOMETRY ``reset_counter``
        (needs the emulated fusion, which holds the EKF's output correction)."""
        if self.fusion is None:
            raise ValidationError("inject_reset needs a MockAutopilot with fusion")
        self.fusion.inject_reset(np.asarray(d_pos_ned_m, dtype=np.float64), d_yaw_rad)

    def nav_state_at(self, time_usec: int) -> VehicleState | None:
        """The (uncorrected) state the mock sampled from ``state_fn`` nearest to ``time_usec``, if that
        is within 50 ms of a sample in the history (``nav_history_s``), else None."""
        with self._lock:
            return self._nav_state_at_locked(time_usec)

    def _nav_state_at_locked(self, time_usec: int) -> VehicleState | None:
        if not self._nav_t:
            return None
        times = self._nav_t
        i = bisect.bisect_left(times, time_usec)
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(times) and (best is None or abs(times[j] - time_usec) < abs(times[best] - time_usec)):
                best = j
        assert best is not None
        if abs(times[best] - time_usec) > 50_000:
            return None
        return self._nav_s[best]

    # ---- main loop ------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            now = self._clock()
            for s in self._streams.values():
                s.next_due_usec = now  # everything once right away: MAVSDK discovers us sooner
            while not self._stop.is_set():
                now = self._clock()
                self._origin_tick(now)
                if self._silent(now):  # rebooting: nothing sent, nothing answered
                    assert self._sock is not None
                    ready, _, _ = select.select([self._sock], [], [], 0.05)
                    if ready:
                        self._drain(discard=True)
                    continue
                due = [s for s in self._streams.values() if s.hz > 0 and s.next_due_usec <= now]
                if due:
                    state = self._sample_state(now)
                    for s in due:
                        s.send(now, state)
                        period = int(1e6 / s.hz)
                        s.next_due_usec += period
                        if s.next_due_usec < now - period:  # fell behind (loaded machine): no bursts
                            s.next_due_usec = now + period
                        with self._lock:
                            s.sent += 1
                active = [s.next_due_usec for s in self._streams.values() if s.hz > 0]
                wait_s = min(0.05, max(0.0, (min(active) - self._clock()) * 1e-6)) if active else 0.05
                assert self._sock is not None
                ready, _, _ = select.select([self._sock], [], [], wait_s)
                if ready:
                    self._drain()
        except Exception as exc:  # the thread must not die silently
            logger.exception("mock autopilot stopped on an error")
            self.error = exc
        finally:
            with self._cond:
                self._cond.notify_all()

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

    def _drain(self, discard: bool = False) -> None:
        assert self._sock is not None
        while True:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. ICMP port unreachable reported on a later recv
            arrival = self._clock()
            if discard:
                continue
            msgs = self._mav.parse_buffer(data) or []
            for msg in msgs:
                self._handle(msg, arrival)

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
        # GPS_RAW_INT is the receiver's own fix (PX4 streams sensor_gps), not the EKF's output: the navigation
        # state before vision fusion (the mock's GPS/IMU solution stands for the GNSS fix).
        s = self._last_nav or s
        gps = self.config.gps
        g = ned_to_geodetic(s.pos_ned_m, self.config.home)
        speed = float(np.linalg.norm(s.vel_ned_m_s[:2]))
        cog = int(round(math.degrees(math.atan2(s.vel_ned_m_s[1], s.vel_ned_m_s[0])) % 360.0 * 100)) % 36000
        self._send(self._mav.gps_raw_int_encode(
            self._boot_us(now), gps.fix_type, int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)),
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

    # ---- incoming ------------------------------------------------------------------------------------
    def _handle(self, msg: Any, arrival: int) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        with self._cond:
            self._received[mtype] = self._received.get(mtype, 0) + 1
            if mtype == "HEARTBEAT":
                self._companions.add(src)
                self._companion_status[src] = int(msg.system_status)
        handler = getattr(self, f"_on_{mtype.lower()}", None)
        if handler is not None:
            handler(msg, arrival)
        with self._cond:
            self._cond.notify_all()

    def _targets_us(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.config.system_id) and tc in (0, self.config.component_id)

    def _ack(self, msg: Any, result: int) -> None:
        self._send(self._mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                msg.get_srcComponent()))

    def _on_command_long(self, msg: Any, arrival: int) -> None:
        if not self._targets_us(msg):
            return
        m = mavlink2
        cmd = int(msg.command)
        if cmd == m.MAV_CMD_REQUEST_MESSAGE:
            self._request_message(msg, int(msg.param1), arrival)
        elif cmd == m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
            self._send_autopilot_version()
        elif cmd == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._set_interval(msg, int(msg.param1), float(msg.param2))
        elif cmd == m.MAV_CMD_GET_MESSAGE_INTERVAL:
            stream = self._streams.get(int(msg.param1))
            if stream is None:
                self._ack(msg, m.MAV_RESULT_DENIED)
                return
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
            interval = int(1e6 / stream.hz) if stream.hz > 0 else -1
            self._send(self._mav.message_interval_encode(stream.msg_id, interval))
        else:
            self._ack(msg, m.MAV_RESULT_UNSUPPORTED)

    def _on_command_int(self, msg: Any, arrival: int) -> None:
        if self._targets_us(msg):
            self._ack(msg, mavlink2.MAV_RESULT_UNSUPPORTED)

    def _request_message(self, msg: Any, msg_id: int, now: int) -> None:
        m = mavlink2
        if msg_id == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
            self._send_autopilot_version()
        elif msg_id == m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            if self.origin is None:  # PX4: the stream's request_message() fails while no origin is set
                self._ack(msg, m.MAV_RESULT_FAILED)
                return
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
            self._send_gps_origin(now)
        elif msg_id in self._streams:
            self._ack(msg, m.MAV_RESULT_ACCEPTED)
            state = self._last_state or self._sample_state(now)
            self._streams[msg_id].send(now, state)
        else:
            self._ack(msg, m.MAV_RESULT_UNSUPPORTED)

    def _set_interval(self, msg: Any, msg_id: int, interval_us: float) -> None:
        m = mavlink2
        stream = self._streams.get(msg_id)
        if stream is None:
            self._ack(msg, m.MAV_RESULT_DENIED)
            return
        with self._lock:
            if interval_us < 0:
                stream.hz = 0.0
            elif interval_us == 0:
                stream.hz = stream.default_hz
            else:
                stream.hz = min(1000.0, 1e6 / interval_us)
            stream.next_due_usec = self._clock()
        logger.info("mock autopilot: %s now at %.1f Hz", stream.name, stream.hz)
        self._ack(msg, m.MAV_RESULT_ACCEPTED)

    def _on_timesync(self, msg: Any, arrival: int) -> None:
        now_ns = self._boot_us(arrival) * 1000
        if msg.tc1 == 0:  # a request: answer with our time
            self._send(self._mav.timesync_encode(now_ns, msg.ts1))
        else:  # an answer to one of ours
            with self._lock:
                self._timesync.update(int(msg.ts1), int(msg.tc1), now_ns)

    def _on_ping(self, msg: Any, arrival: int) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            self._send(self._mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def _param_value(self, name: str, index: int) -> Any:
        value, is_int = self._params[name]
        m = mavlink2
        if is_int:  # PX4 sends INT32 parameters byte-wise in the float field
            encoded = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            ptype = m.MAV_PARAM_TYPE_INT32
        else:
            encoded, ptype = float(value), m.MAV_PARAM_TYPE_REAL32
        return self._mav.param_value_encode(name.encode(), encoded, ptype, len(self._params), index)

    def _on_param_request_list(self, msg: Any, arrival: int) -> None:
        if self._targets_us(msg):
            for i, name in enumerate(list(self._params)):
                self._send(self._param_value(name, i))

    def _param_name(self, raw: Any) -> str:
        return raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)

    def _on_param_request_read(self, msg: Any, arrival: int) -> None:
        if not self._targets_us(msg):
            return
        names = list(self._params)
        name = self._param_name(msg.param_id).rstrip("\x00")
        if msg.param_index >= 0 and msg.param_index < len(names):
            name = names[msg.param_index]
        if name in self._params:
            self._send(self._param_value(name, names.index(name)))

    def _on_param_set(self, msg: Any, arrival: int) -> None:
        if not self._targets_us(msg):
            return
        name = self._param_name(msg.param_id).rstrip("\x00")
        if name not in self._params:
            return  # PX4 ignores unknown names (the client times out)
        is_int = self._params[name][1]
        value: float = (struct.unpack("<i", struct.pack("<f", msg.param_value))[0] if is_int
                        else float(msg.param_value))
        with self._lock:
            self._params[name] = (value, is_int)
        self._send(self._param_value(name, list(self._params).index(name)))

    def _on_mission_request_list(self, msg: Any, arrival: int) -> None:
        if self._targets_us(msg):
            self._send(self._mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                      getattr(msg, "mission_type", 0)))

    def _synced(self, time_usec: int, arrival: int) -> int:
        """PX4's ``sync_stamp``: the sender's time on our clock, or the arrival time without a sync."""
        with self._lock:
            ts = self._timesync
            if ts.converged and ts.offset_ns is not None and time_usec > 0:  # boot clock -> host clock
                return int(round((time_usec + ts.offset_ns / 1000.0) / self.config.clock_rate)) + self._boot_usec
        return arrival

    def _record(self, est: ReceivedEstimate) -> None:
        with self._cond:
            self._estimates.append(est)
            fusion = self.fusion
            nav = self._nav_state_at_locked(est.synced_time_usec)
        if fusion is not None:
            fusion.on_estimate(est, nav)

    def _on_vision_position_estimate(self, msg: Any, arrival: int) -> None:
        rpy = (float(msg.roll), float(msg.pitch), float(msg.yaw))
        try:
            q = tuple(float(x) for x in quat_wxyz_from_rotation(rotation_from_euler_rpy(*rpy)))
        except ValidationError:
            q = (math.nan,) * 4
        self._record(ReceivedEstimate(
            arrival_time_usec=arrival, message=EstimateMessage.VISION_POSITION_ESTIMATE,
            time_usec=int(msg.usec), synced_time_usec=self._synced(int(msg.usec), arrival),
            frame="MAV_FRAME_LOCAL_NED", pos_m=(float(msg.x), float(msg.y), float(msg.z)), rpy_rad=rpy,
            q_wxyz=q,  # type: ignore[arg-type]
            covariance_21=tuple(float(c) for c in msg.covariance), reset_counter=int(msg.reset_counter),
            source_system=msg.get_srcSystem(), source_component=msg.get_srcComponent()))

    def _on_odometry(self, msg: Any, arrival: int) -> None:
        q = tuple(float(x) for x in msg.q)
        try:
            rpy = tuple(float(x) for x in euler_rpy_from_rotation(rotation_from_quat_wxyz(q)))
        except ValidationError:
            rpy = (math.nan,) * 3
        self._record(ReceivedEstimate(
            arrival_time_usec=arrival, message=EstimateMessage.ODOMETRY,
            time_usec=int(msg.time_usec), synced_time_usec=self._synced(int(msg.time_usec), arrival),
            frame=_frame_name(int(msg.frame_id)), child_frame=_frame_name(int(msg.child_frame_id)),
            pos_m=(float(msg.x), float(msg.y), float(msg.z)),
            rpy_rad=rpy, q_wxyz=q,  # type: ignore[arg-type]
            covariance_21=tuple(float(c) for c in msg.pose_covariance),
            reset_counter=int(msg.reset_counter), source_system=msg.get_srcSystem(),
            source_component=msg.get_srcComponent(),
            vel_m_s=(float(msg.vx), float(msg.vy), float(msg.vz)),
            ang_vel_rad_s=(float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed)),
            velocity_covariance_21=tuple(float(c) for c in msg.velocity_covariance),
            quality_percent=int(msg.quality), estimator_type=int(msg.estimator_type)))

    def _on_statustext(self, msg: Any, arrival: int) -> None:
        raw = msg.text
        text = raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)
        text = text.split("\x00", 1)[0]
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        msg_id = int(getattr(msg, "id", 0))
        if msg_id != 0:  # chunked: collect until a chunk shorter than the 50-char field
            key = (src[0], src[1], msg_id)
            parts = self._chunks.setdefault(key, [])
            parts.append(text)
            if len(text) >= 50:
                return
            text = "".join(self._chunks.pop(key))
        with self._cond:
            self._status_texts.append(ReceivedStatusText(arrival, int(msg.severity), text, src[0], src[1]))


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


__all__ = [
    "DEFAULT_PARAMS", "EstimateMessage", "GpsReport", "MockAutopilot", "MockAutopilotConfig", "OriginMove",
    "Px4FlightMode", "WRONG_PARAMS", "ReceivedEstimate", "ReceivedStatusText", "StateFn", "StreamRates", "VehicleState",
    "circle_state", "constant_state", "free_udp_port", "monotonic_usec",
]
