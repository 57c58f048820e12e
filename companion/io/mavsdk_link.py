"""The autopilot link: MAVSDK (4.x native binding, ``mavsdk.asyncio``) in, typed records out, and back.

``MavsdkLink`` connects as a MAVLink *companion computer* component (MAVSDK's
``ComponentType.COMPANION_COMPUTER``: system id 1, component id 195), waits for the autopilot, and
offers:

- one async generator per telemetry stream (:meth:`attitude`, :meth:`position`, :meth:`gps`,
  :meth:`gps_info`, :meth:`imu`, :meth:`home`, :meth:`flight_state`, :meth:`connection`), yielding the
  frozen records of :mod:`companion.io.telemetry`; each subscribes on first ``anext`` and unsubscribes
  in ``finally`` (closing the generator, breaking out of ``async for``, cancelling the task or
  :meth:`close` all end it);
- :meth:`send_vision_position_estimate` and :meth:`send_odometry` through MAVSDK's mocap plugin
  (``MocapAsync.set_vision_position_estimate`` / ``set_odometry``), refusing NaN/inf with
  ``ValidationError`` *before* anything is sent;
- :meth:`send_status_text` through the ``server_utility`` plugin (``ServerUtilityAsync.send_status_text``:
  MAVSDK offers it to a companion; it sends STATUSTEXT from our component and splits text over 50
  characters into MAVLink 2 chunks, ``id``/``chunk_seq``);
- :meth:`set_rates`: ``Telemetry.set_rate_*`` (MAV_CMD_SET_MESSAGE_INTERVAL) for the streams we use.

Time stamps: see :mod:`companion.io.telemetry`. Arrival times are taken in MAVSDK's callback thread
(not when the asyncio loop gets round to the record), so a busy loop does not skew them. Outgoing
``time_usec`` arguments are the companion's monotonic clock (µs).

Outgoing stamps and TIMESYNC (issue 25): the link runs TIMESYNC itself (``LinkConfig.timesync``), not
MAVSDK. MAVSDK's exchange (``System.enable_timesync()``) estimates an offset only, once every 5 s, and
answers the autopilot's requests on that shifted clock: with the autopilot's clock 5 % slow (a lockstep
simulator's real-time factor) its stamps drifted up to 250 ms between exchanges, and PX4's ``sync_stamp``
saw the estimates -48..+237 ms old. Instead one :class:`~companion.io.clock.ClockMapper` learns the
autopilot clock's offset and rate from the bound autopilot's TIMESYNC messages (its requests carry its time
in ``ts1``, its answers to ours in ``tc1``; the link asks once per HEARTBEAT), the link answers the
autopilot's requests with ``to_remote(now)`` and stamps every estimate with ``to_remote(time_usec)``: the
autopilot's TIMESYNC filter sees a clock running at its own rate (offset constant), and the stamps and the
answers share one clock, so ``sync_stamp`` gives the capture time back within the mapping's jitter. The
stamp goes through MAVSDK's mocap plugin, whose ``time_in`` adds MAVSDK's own offset, which stays 0 while
MAVSDK's TIMESYNC is off (``AutopilotTime::time_in``), so the field carries the stamp as made. The link
answers only once the mapper's points span a second (its rate measured): until then the autopilot is not
synced and stamps estimates on arrival (PX4 and the mock alike), as it did for up to 5 s with MAVSDK's
exchange; before the autopilot's first TIMESYNC message the stamp is the companion's own clock. A TIMESYNC
answer from any other component never enters the mapping (it is still reported: ``LinkTrust.timesync_suspect``).

Streams are async generators: end them deterministically with ``contextlib.aclosing`` (or by
cancelling the task that iterates them). Merely breaking out of ``async for`` leaves the MAVSDK
subscription alive until the generator is garbage-collected and the loop finalises it.

Frames: VISION_POSITION_ESTIMATE is read by PX4 as local NED (the default, and what this app sends).
MAVSDK's ``Odometry.MavFrame`` offers only MOCAP_NED (MAVLink frame 14, deprecated) and LOCAL_FRD (20);
PX4's ODOMETRY handler (v1.14+) accepts LOCAL_NED/ENU/FRD/FLU and silently ignores the position in
frame 14, so ODOMETRY goes out as ``OdometryFrame.LOCAL_NED`` (written MOCAP_NED by MAVSDK, relabelled by
the gate) or LOCAL_FRD (EKF2 then treats it as an FRD frame of arbitrary heading and aligns it itself).

Whom the telemetry comes from (issue 20): MAVSDK's Telemetry plugin merges every component of the
autopilot's system id, so any component claiming system 1 (a rogue 1/99) fed its attitude and position
straight into the estimate. The streams the estimate is built from (:meth:`attitude`, :meth:`position`,
:meth:`imu`, :meth:`gps`, :meth:`gps_info`, :meth:`home`, :meth:`origin`) therefore come through MAVSDK's
``mavlink_direct`` plugin, which hands over each raw message with its system and component id, and only
messages from **the bound autopilot component** are converted. At :meth:`connect` the link binds to the
first HEARTBEAT of the autopilot's system whose ``type`` is a vehicle's ``MAV_TYPE`` and whose
``autopilot`` is ``MAV_AUTOPILOT_PX4`` or ``MAV_AUTOPILOT_ARDUPILOTMEGA``, from component
``LinkConfig.autopilot_component_id`` (1, ``MAV_COMP_ID_AUTOPILOT1``, which PX4's ``MAV_COMP_ID`` and
ArduPilot default to; 0: any component), of system ``LinkConfig.autopilot_system_id`` (0: the first
autopilot MAVSDK discovers). Everything else is ignored and counted (:meth:`trust`, one log line per
sender and message). What cannot be separated is watched instead: MAVSDK's TIMESYNC handler accepts an
answer from any component of the system and then shifts every outgoing ``time_usec`` by what the
stranger claimed, so a TIMESYNC answer from another component marks the time base suspect
(``LinkTrust.timesync_suspect``) until the autopilot's own next answer (MAVSDK asks every 5 s) has reset
it; the app does not send meanwhile. A second component whose HEARTBEAT claims to be an autopilot is
reported (``LinkTrust.rogue_autopilots``). :meth:`flight_state` (armed, in air, flight mode: used for the
log only) and :meth:`connection` still come from MAVSDK's merged view.

Liveness: ``LinkTrust.last_heard_usec`` is the arrival of the newest message of any kind from the bound
autopilot, so the app judges the link by the telemetry that actually arrives, not only by MAVSDK's
heartbeat timer (random datagrams on the port once made MAVSDK miss 3 s of heartbeats while 50 Hz
telemetry kept arriving).

Why the subscriptions stamp in MAVSDK's callback (the synchronous plugins, on the asyncio ``System``'s
underlying system, exactly as the ``...Async`` plugins do internally) instead of ``TelemetryAsync``'s
generators: those enqueue without bound and carry no arrival time. Ours stamp in the callback and keep
at most ``queue_size`` records per subscription (dropping the oldest, counted in :attr:`MavsdkLink.dropped`).
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import json
import logging
import math
import threading
import time
from collections.abc import AsyncGenerator, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from companion.core.frames import GeodeticPoint
from companion.core.origin import EkfOrigin
from companion.errors import ConfigError, LinkError, ValidationError, require_finite
from companion.io.clock import ClockMapper, monotonic_usec
from companion.io.mavlink_gate import GateConfig, UdpGate, binds_all_interfaces, gate_applies
from companion.io.telemetry import (
    AttitudeSample,
    ConnectionState,
    FlightState,
    GpsFixType,
    GpsInfoSample,
    GpsSample,
    HomeSample,
    ImuSample,
    PositionSample,
)

logger = logging.getLogger(__name__)

T = TypeVar("T")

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


# ---- the link ---------------------------------------------------------------------------------
class MavsdkLink:
    """One MAVSDK instance talking to one autopilot. ``async with MavsdkLink(cfg) as link: ...``."""

    def __init__(self, config: LinkConfig | None = None, *, clock: Callable[[], int] = monotonic_usec) -> None:
        self.config = config or LinkConfig()
        self._clock = clock
        self._mavsdk: Any = None
        self._system: Any = None
        self._telemetry: Any = None
        self._mocap: Any = None
        self._server_utility: Any = None
        self._direct: Any = None  # mavsdk.plugins.mavlink_direct.MavlinkDirect
        self.gate: UdpGate | None = None
        self._watch_handles: list[Any] = []
        self._queues: set[asyncio.Queue[Any]] = set()
        self.dropped: dict[str, int] = {}
        self.rate_results: dict[str, bool] = {}
        # who we hear (written in MAVSDK's callback threads, read by trust())
        self._trust_lock = threading.Lock()
        self._bound: tuple[int, int] | None = None
        self._bound_event = threading.Event()
        self._autopilot_kind: str | None = None
        self._last_heard: int | None = None
        self._last_heartbeat: int | None = None
        self._foreign: dict[str, int] = {}
        self._rogues: list[tuple[int, int]] = []
        self._stranger_ts: int | None = None
        self._stranger_ts_from: tuple[int, int] | None = None
        self._genuine_ts: int | None = None
        # the autopilot's clock (offset and rate) from its TIMESYNC messages; fed in MAVSDK's callback thread,
        # read at send time on the loop: see the module docstring
        self._ap_clock = ClockMapper(self.config.latency_usec, name="autopilot (TIMESYNC)",
                                     min_rate_span_usec=1_000_000)  # answered once a second of rate is fitted
        self._ap_clock_lock = threading.Lock()
        self.timesync_answers_sent = 0

    # ---- lifecycle -----------------------------------------------------------------------------
    async def connect(self) -> None:
        """Open the connection and wait for an autopilot; LinkError if none within the timeout."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
        from mavsdk.asyncio.plugins.mocap import MocapAsync
        from mavsdk.asyncio.plugins.server_utility import ServerUtilityAsync
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.telemetry import Telemetry

        cfg = self.config
        if self._mavsdk is not None:
            return
        if cfg.route_mavsdk_log:
            route_mavsdk_log()
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            if binds_all_interfaces(cfg.url):
                logger.warning("%s listens on every network interface: anyone on those networks can talk to the "
                               "link (use 127.0.0.1, the autopilot's interface address, udpout or serial)", cfg.url)
            try:
                if gate_applies(cfg.url, cfg.gate):  # MAVSDK's UDP sends to every peer: our socket, see the gate
                    await self._mavsdk.add_any_connection("raw://")
                    self.gate = UdpGate(cfg.url, cfg.gate, self._mavsdk._mavsdk, cfg.autopilot_system_id,
                                        cfg.autopilot_component_id)
                    self.gate.start()
                else:
                    await self._mavsdk.add_any_connection(cfg.url)
            except MavsdkConnectionError as exc:
                raise LinkError(f"cannot open {cfg.url}: {exc}") from exc
            deadline = time.monotonic() + cfg.connect_timeout_s
            system = await self._find_system(deadline)
            if system is None:
                raise LinkError(f"no autopilot heard on {cfg.url} within {cfg.connect_timeout_s:g} s")
            self._system = system
            sysid = await system.get_system_id()
            self._direct = MavlinkDirect(system._system)
            self._watch_handles = [self._direct.subscribe_message("HEARTBEAT", self._on_heartbeat),
                                   self._direct.subscribe_message("TIMESYNC", self._on_timesync)]
            bound = await asyncio.to_thread(self._bound_event.wait, max(0.0, deadline - time.monotonic()))
            if not bound:
                comp = cfg.autopilot_component_id or "any"
                raise LinkError(f"system {sysid} on {cfg.url}: no HEARTBEAT of a PX4/ArduPilot vehicle autopilot "
                                f"from component {comp} within {cfg.connect_timeout_s:g} s "
                                "([connection] autopilot_component_id)")
            self._telemetry = Telemetry(system._system)  # see the module docstring
            self._mocap = MocapAsync(system)
            self._server_utility = ServerUtilityAsync(system)
            logger.info("autopilot %d/%d connected on %s; telemetry from other components is ignored",
                        *(self._bound or (sysid, 0)), cfg.url)
            # TIMESYNC: the link's own (_on_timesync, _on_heartbeat), not MAVSDK's enable_timesync()
            if cfg.set_rates_on_connect:
                await self.set_rates(cfg.rates)
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """End every open subscription, release the plugins and the MAVSDK instance. Idempotent."""
        for q in list(self._queues):
            self._offer(q, _CLOSED, "")
        # Plugins first: they hold references into the MAVSDK instance (mavsdk destroys them too,
        # via the system, but explicit is cheaper than relying on the weak sets).
        for plugin in (self._telemetry, self._mocap, self._server_utility, self._direct):
            if plugin is not None:
                plugin.destroy()  # MavlinkDirect.destroy also ends its subscriptions
        self._telemetry = self._mocap = self._server_utility = self._direct = None
        self._watch_handles = []
        self._system = None
        if self.gate is not None:
            gate, self.gate = self.gate, None
            await asyncio.get_running_loop().run_in_executor(None, gate.close)
        if self._mavsdk is not None:
            mavsdk, self._mavsdk = self._mavsdk, None
            await asyncio.get_running_loop().run_in_executor(None, mavsdk.destroy)

    async def __aenter__(self) -> MavsdkLink:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def _require(self) -> Any:
        if self._telemetry is None:
            raise LinkError("autopilot link is not connected")
        return self._telemetry

    # ---- binding to the autopilot component ------------------------------------------------------
    async def _find_system(self, deadline: float) -> Any:
        """The configured autopilot system (or MAVSDK's first autopilot), None at the deadline."""
        assert self._mavsdk is not None
        want = self.config.autopilot_system_id
        if want == 0:
            return await self._mavsdk.first_autopilot(timeout_s=max(0.1, deadline - time.monotonic()))
        while time.monotonic() < deadline:
            for system in await self._mavsdk.get_systems():
                if await system.get_system_id() == want and await system.has_autopilot():
                    return system
            await asyncio.sleep(0.05)
        return None

    def _is_bound(self, m: Any) -> bool:
        """Whether raw message ``m`` comes from the bound autopilot; counts (and logs once) the others."""
        ids = (int(m.system_id), int(m.component_id))
        if ids == self._bound:
            self._last_heard = self._clock()
            return True
        key = f"{ids[0]}/{ids[1]} {m.message_name}"
        with self._trust_lock:
            n = self._foreign.get(key, 0) + 1
            self._foreign[key] = n
        if n == 1:
            logger.warning("ignoring %s from %d/%d: not the autopilot %s (counted in LinkTrust.foreign)",
                           m.message_name, ids[0], ids[1], f"{self._bound[0]}/{self._bound[1]}" if self._bound else "-")
        return False

    def _on_heartbeat(self, m: Any, _user_data: Any) -> None:  # MAVSDK's callback thread
        arrival = self._clock()
        ids = (int(m.system_id), int(m.component_id))
        try:
            fields = json.loads(m.fields_json)
        except ValueError:
            return
        if self._bound is None:
            want = self.config.autopilot_component_id
            if claims_autopilot(fields) and (want == 0 or ids[1] == want):
                self._bound = ids
                self._autopilot_kind = AUTOPILOT_TYPES[int(fields["autopilot"])]
                self._bound_event.set()
                logger.info("bound to autopilot %d/%d (%s, MAV_TYPE %d)", ids[0], ids[1],
                            AUTOPILOT_TYPES[int(fields["autopilot"])], int(fields["type"]))
            return
        if self._is_bound(m):
            self._last_heartbeat = arrival
            if self.config.timesync:  # ask the autopilot's time once per HEARTBEAT (1 Hz on PX4)
                self._send_timesync(0, arrival * 1000)
        elif claims_autopilot(fields) and ids not in self._rogues:
            with self._trust_lock:
                self._rogues.append(ids)
            logger.warning("component %d/%d claims to be an autopilot too: ignored", *ids)

    def _on_timesync(self, m: Any, _user_data: Any) -> None:  # MAVSDK's callback thread
        arrival = self._clock()
        try:
            fields = json.loads(m.fields_json)
            tc1, ts1 = int(fields.get("tc1", 0)), int(fields.get("ts1", 0))
        except (ValueError, TypeError, AttributeError):
            return
        if self._bound is None:
            return
        if self._is_bound(m):
            remote_ns = tc1 if tc1 != 0 else ts1  # an answer: its time in tc1; a request: in ts1
            if remote_ns > 0:
                with self._ap_clock_lock:
                    self._ap_clock.map(remote_ns // 1000, arrival)
            if tc1 != 0:
                self._genuine_ts = arrival
            elif ts1 > 0 and self.config.timesync:  # a request: answer on the mapped clock, once its rate is
                # measured (a clock assumed at rate 1 first, then corrected, would teach the autopilot's
                # TIMESYNC filter a skew it then unlearns for seconds)
                with self._ap_clock_lock:
                    fitted = self._ap_clock.rate_fitted
                now = self.autopilot_time_usec(self._clock()) if fitted else None
                if now is not None:
                    self._send_timesync(now * 1000, ts1)
                    self.timesync_answers_sent += 1
        elif tc1 != 0:  # an answer from someone else: never in the mapping, reported (LinkTrust.timesync_suspect)
            with self._trust_lock:
                first = self._stranger_ts_from is None
                self._stranger_ts, self._stranger_ts_from = arrival, (int(m.system_id), int(m.component_id))
            if first:
                logger.warning("TIMESYNC answer from %d/%d, not the autopilot: ignored; reported as suspect "
                               "until the autopilot's next answer", *self._stranger_ts_from)

    def _send_timesync(self, tc1_ns: int, ts1_ns: int) -> None:
        """TIMESYNC to the bound autopilot through mavlink_direct (MAVSDK's callback thread or the loop)."""
        direct = self._direct
        if direct is None or self._telemetry is None or not self.connected:  # not before connect() bound it
            return
        from mavsdk.plugins.mavlink_direct import MavlinkDirectError, MavlinkMessage

        bound = self._bound or (0, 0)
        # zero fields are left out: the message's default, and MAVSDK's JSON setter logs a failure for a 0
        # written to an int64 field
        fields = json.dumps({k: v for k, v in (("tc1", int(tc1_ns)), ("ts1", int(ts1_ns)),
                                               ("target_system", bound[0]), ("target_component", bound[1])) if v})
        try:
            direct.send_message(MavlinkMessage("TIMESYNC", 0, 0, bound[0], bound[1], fields))
        except MavlinkDirectError as exc:
            logger.warning("TIMESYNC not sent: %s", exc)

    def autopilot_time_usec(self, time_usec: int) -> int | None:
        """Our clock (µs) -> the autopilot's (µs since its boot) by the TIMESYNC-fitted offset and rate, or None
        before the autopilot's first TIMESYNC message (module docstring)."""
        with self._ap_clock_lock:
            t = self._ap_clock.to_remote(int(time_usec))
        return t if t is not None and t > 0 else None

    @property
    def autopilot_clock(self) -> tuple[float | None, int | None]:
        """(rate, offset µs) of the autopilot's clock as the link's TIMESYNC mapper estimates it."""
        with self._ap_clock_lock:
            return self._ap_clock.rate, self._ap_clock.offset_usec

    def set_system_status(self, mav_state: int) -> bool:
        """The ``system_status`` (MAV_STATE: 3 STANDBY, 4 ACTIVE, ...) our HEARTBEAT reports from now on.

        MAVSDK's own HEARTBEAT always says 0 (MAV_STATE_UNINIT) and its API cannot change it; the app's gate
        (:mod:`companion.io.mavlink_gate`, udpin/udpout/serial URLs), which carries every byte MAVSDK sends, rewrites
        the field. Without the gate (tcp, or ``[connection.gate] enabled = false``) MAVSDK's 0 goes out: returns False
        then.
        """
        if not 0 <= int(mav_state) <= 8:
            raise ValidationError(f"MAV_STATE must be within 0..8, got {mav_state}")
        if self.gate is None:
            return False
        self.gate.system_status = int(mav_state)
        return True

    def trust(self) -> LinkTrust:
        """Who the link hears now (see :class:`LinkTrust`)."""
        with self._trust_lock:
            return LinkTrust(self._bound, self._last_heard, self._last_heartbeat, dict(self._foreign),
                             tuple(self._rogues), self._stranger_ts, self._stranger_ts_from, self._genuine_ts)

    def _direct_source(self, message: str) -> tuple[Callable[[Callable[[Any, Any], None]], Any], Callable[[Any], None]]:
        """(subscribe, unsubscribe) of ``message`` from the bound autopilot only, as a dict of its fields."""
        if self._direct is None or self._bound is None:
            raise LinkError("autopilot link is not connected")
        direct = self._direct

        def subscribe(callback: Callable[[Any, Any], None]) -> Any:
            def filtered(m: Any, user_data: Any) -> None:
                if not self._is_bound(m):
                    return
                try:
                    fields = json.loads(m.fields_json)
                except ValueError:
                    logger.warning("unreadable %s fields from the autopilot: %.80r", message, m.fields_json)
                    return
                callback(fields, user_data)

            return direct.subscribe_message(message, filtered)

        return subscribe, direct.unsubscribe_message

    @property
    def connected(self) -> bool:
        return self._system is not None and bool(self._system._system.is_connected())

    # ---- rates ---------------------------------------------------------------------------------
    async def set_rates(self, rates: TelemetryRates) -> dict[str, bool]:
        """Request each non-zero rate; a refusal is logged (PX4 may refuse some) and reported as False."""
        telemetry = self._require()
        loop = asyncio.get_running_loop()
        results: dict[str, bool] = {}
        for key, hz in rates.__dict__.items():
            if hz <= 0:
                continue
            name = key.removesuffix("_hz")
            fn = getattr(telemetry, f"set_rate_{name}")
            try:
                await loop.run_in_executor(None, fn, float(hz))
                results[name] = True
            except Exception as exc:  # TelemetryError(result, ...) from MAVSDK
                logger.warning("autopilot refused set_rate_%s(%g Hz): %s", name, hz, exc)
                results[name] = False
        self.rate_results = results
        return results

    # ---- subscriptions -------------------------------------------------------------------------
    def _offer(self, q: asyncio.Queue[Any], item: Any, stream: str) -> None:
        """Put ``item`` without blocking (runs on the loop); drop the oldest record when full."""
        if q.full():
            try:
                q.get_nowait()
                self.dropped[stream] = self.dropped.get(stream, 0) + 1
            except asyncio.QueueEmpty:
                pass
        q.put_nowait(item)

    async def _stream(
        self,
        stream: str,
        subscribe: Callable[[Callable[[Any, Any], None]], Any],
        unsubscribe: Callable[[Any], None],
        convert: Callable[[Any, int], T | None],
    ) -> AsyncGenerator[T, None]:
        loop = asyncio.get_running_loop()
        q: asyncio.Queue[Any] = asyncio.Queue(maxsize=self.config.queue_size)
        clock = self._clock

        def callback(data: Any, _user_data: Any) -> None:  # MAVSDK's callback thread
            arrival = clock()
            try:
                record = convert(data, arrival)
            except Exception:
                logger.exception("could not convert a %s update", stream)
                return
            if record is None:
                return
            with contextlib.suppress(RuntimeError):  # loop closed while MAVSDK still delivers
                loop.call_soon_threadsafe(self._offer, q, record, stream)

        handle = subscribe(callback)
        self._queues.add(q)
        try:
            while True:
                item = await q.get()
                if item is _CLOSED:
                    return
                yield item
        finally:
            self._queues.discard(q)
            unsubscribe(handle)

    def _outgoing_usec(self, time_usec: int) -> int:
        """An estimate's ``usec`` field: our clock mapped onto the autopilot's (module docstring); our own clock
        before the mapping exists (the autopilot, not synced, then stamps on arrival)."""
        t = self.autopilot_time_usec(time_usec)
        return int(time_usec) if t is None else t

    def _mapped(self, mapper: ClockMapper, autopilot_usec: int, arrival: int) -> int:
        if autopilot_usec > 0:
            return mapper.map(autopilot_usec, arrival)
        return arrival - self.config.latency_usec

    def attitude(self) -> AsyncGenerator[AttitudeSample, None]:
        """ATTITUDE_QUATERNION from the bound autopilot as :class:`AttitudeSample` (time mapped from
        ``time_boot_ms``)."""
        sub, unsub = self._direct_source("ATTITUDE_QUATERNION")
        mapper = ClockMapper(self.config.latency_usec, name="autopilot (ATTITUDE_QUATERNION)")

        def convert(f: dict[str, Any], arrival: int) -> AttitudeSample:
            ts = int(f.get("time_boot_ms") or 0) * 1000
            q = (_f(f, "q1"), _f(f, "q2"), _f(f, "q3"), _f(f, "q4"))
            return AttitudeSample(self._mapped(mapper, ts, arrival), q, ts or None)

        return self._stream("attitude", sub, unsub, convert)

    def position(self) -> AsyncGenerator[PositionSample, None]:
        """LOCAL_POSITION_NED from the bound autopilot as :class:`PositionSample` (time mapped from
        ``time_boot_ms``)."""
        sub, unsub = self._direct_source("LOCAL_POSITION_NED")
        mapper = ClockMapper(self.config.latency_usec, name="autopilot (LOCAL_POSITION_NED)")

        def convert(f: dict[str, Any], arrival: int) -> PositionSample:
            ts = int(f.get("time_boot_ms") or 0) * 1000
            return PositionSample(self._mapped(mapper, ts, arrival), (_f(f, "x"), _f(f, "y"), _f(f, "z")),
                                  (_f(f, "vx"), _f(f, "vy"), _f(f, "vz")), ts or None)

        return self._stream("position", sub, unsub, convert)

    def gps(self) -> AsyncGenerator[GpsSample, None]:
        """GPS_RAW_INT from the bound autopilot as :class:`GpsSample` (time mapped from its ``time_usec``;
        MAVLink's UINT16_MAX "unknown" becomes NaN)."""
        sub, unsub = self._direct_source("GPS_RAW_INT")
        mapper = ClockMapper(self.config.latency_usec, name="autopilot (GPS_RAW_INT)")

        def convert(f: dict[str, Any], arrival: int) -> GpsSample:
            ts = int(f.get("time_usec") or 0)
            return GpsSample(self._mapped(mapper, ts, arrival), _f(f, "lat") * 1e-7, _f(f, "lon") * 1e-7,
                             _f(f, "alt") * 1e-3, _u16(f, "eph", 1e-2), _u16(f, "epv", 1e-2), _u16(f, "vel", 1e-2),
                             _u16(f, "cog", 1e-2), _f(f, "h_acc") * 1e-3, _f(f, "v_acc") * 1e-3, ts or None)

        return self._stream("gps", sub, unsub, convert)

    def gps_info(self) -> AsyncGenerator[GpsInfoSample, None]:
        """Fix type and satellites (GPS_RAW_INT) as :class:`GpsInfoSample`; GPS_FIX_TYPE_STATIC/PPP (7, 8)
        count as a 3D fix."""
        sub, unsub = self._direct_source("GPS_RAW_INT")
        lat = self.config.latency_usec

        def convert(f: dict[str, Any], arrival: int) -> GpsInfoSample:
            fix = int(f.get("fix_type") or 0)
            return GpsInfoSample(arrival - lat, int(f.get("satellites_visible") or 0),
                                 GpsFixType(fix) if fix <= GpsFixType.RTK_FIXED else GpsFixType.FIX_3D)

        return self._stream("gps_info", sub, unsub, convert)

    def imu(self) -> AsyncGenerator[ImuSample, None]:
        """HIGHRES_IMU from the bound autopilot as :class:`ImuSample` (time mapped from its ``time_usec``)."""
        sub, unsub = self._direct_source("HIGHRES_IMU")
        mapper = ClockMapper(self.config.latency_usec, name="autopilot (HIGHRES_IMU)")

        def convert(f: dict[str, Any], arrival: int) -> ImuSample:
            ts = int(f.get("time_usec") or 0)
            return ImuSample(self._mapped(mapper, ts, arrival), (_f(f, "xacc"), _f(f, "yacc"), _f(f, "zacc")),
                             (_f(f, "xgyro"), _f(f, "ygyro"), _f(f, "zgyro")),
                             (_f(f, "xmag"), _f(f, "ymag"), _f(f, "zmag")), _f(f, "temperature"), ts or None)

        return self._stream("imu", sub, unsub, convert)

    def reset_counter(self) -> AsyncGenerator[tuple[int, int], None]:
        """ODOMETRY's ``reset_counter`` from the bound autopilot as (arrival time µs less latency, counter): PX4
        changes it at every EKF position or yaw reset (LOCAL_POSITION_NED carries none)."""
        sub, unsub = self._direct_source("ODOMETRY")
        lat = self.config.latency_usec

        def convert(f: dict[str, Any], arrival: int) -> tuple[int, int]:
            return arrival - lat, int(f.get("reset_counter") or 0)

        return self._stream("reset_counter", sub, unsub, convert)

    def home(self) -> AsyncGenerator[HomeSample, None]:
        """HOME_POSITION from the bound autopilot as :class:`HomeSample` (lat/lon degrees, AMSL altitude)."""
        sub, unsub = self._direct_source("HOME_POSITION")

        def convert(f: dict[str, Any], arrival: int) -> HomeSample | None:
            lat, lon, alt = _f(f, "latitude") * 1e-7, _f(f, "longitude") * 1e-7, _f(f, "altitude") * 1e-3
            if not all(math.isfinite(x) for x in (lat, lon, alt)):
                return None
            return HomeSample(lat, lon, alt, arrival)

        return self._stream("home", sub, unsub, convert)

    def origin(self) -> AsyncGenerator[EkfOrigin, None]:
        """GPS_GLOBAL_ORIGIN from the bound autopilot as :class:`~companion.core.origin.EkfOrigin` (its EKF origin:
        PX4 sends it when the origin is set or changes, and on request, :meth:`request_origin`)."""
        sub, unsub = self._direct_source("GPS_GLOBAL_ORIGIN")

        def convert(f: dict[str, Any], arrival: int) -> EkfOrigin | None:
            lat, lon, alt = _f(f, "latitude") * 1e-7, _f(f, "longitude") * 1e-7, _f(f, "altitude") * 1e-3
            if not all(math.isfinite(x) for x in (lat, lon, alt)) or not (-90 <= lat <= 90 and -180 <= lon <= 180):
                logger.warning("GPS_GLOBAL_ORIGIN ignored: not a position (%r, %r, %r)", lat, lon, alt)
                return None
            ts = int(f.get("time_usec") or 0)
            return EkfOrigin(GeodeticPoint(lat, lon, alt), arrival, ts or None)

        return self._stream("origin", sub, unsub, convert)

    def request_origin(self) -> None:
        """Ask the autopilot for GPS_GLOBAL_ORIGIN (MAV_CMD_REQUEST_MESSAGE through MAVSDK's telemetry plugin, which
        retries); the answer arrives on :meth:`origin` (from the bound autopilot only). Returns at once."""
        tel = self._require()

        def done(result: Any, _origin: Any, _user_data: Any) -> None:  # MAVSDK's callback thread
            if getattr(result, "name", "SUCCESS") != "SUCCESS":
                logger.debug("GPS_GLOBAL_ORIGIN request: %s", getattr(result, "name", result))

        tel.get_gps_global_origin_async(done)

    async def read_params(self, names: Sequence[str], timeout_s: float = 3.0) -> dict[str, float | None]:
        """The autopilot's parameters ``names`` (MAVSDK's param plugin: PARAM_REQUEST_READ, INT32 as PX4 encodes
        it), each as a number or None when it could not be read (unknown name, no answer within ``timeout_s``)."""
        if self._system is None:
            raise LinkError("autopilot link is not connected")
        from mavsdk.plugins.param import Param

        plugin = Param(self._system._system)
        loop = asyncio.get_running_loop()
        out: dict[str, float | None] = {}

        def read(name: str) -> float | None:
            for getter in (plugin.get_param_int, plugin.get_param_float):
                try:
                    return float(getter(name))
                except Exception as exc:  # ParamError(WRONG_TYPE | TIMEOUT | ...): try the other type, then give up
                    if "WRONG_TYPE" not in str(exc):
                        logger.debug("param %s not read: %s", name, exc)
                        return None
            return None

        try:
            for name in names:
                try:
                    out[name] = await asyncio.wait_for(loop.run_in_executor(None, read, name), timeout_s)
                except TimeoutError:
                    out[name] = None
        finally:
            plugin.destroy()
        return out

    @property
    def autopilot_kind(self) -> str | None:
        """"PX4" or "ARDUPILOTMEGA": what the bound autopilot's HEARTBEAT says; None before binding."""
        return self._autopilot_kind

    async def flight_state(self) -> AsyncGenerator[FlightState, None]:
        """Armed, in-air and flight mode combined; yields once all three are known, then on every change."""
        tel = self._require()
        from mavsdk.plugins.telemetry import FlightMode

        latest: dict[str, Any] = {}
        merged: asyncio.Queue[Any] = asyncio.Queue(maxsize=self.config.queue_size)
        self._queues.add(merged)

        async def pump(key: str, gen: AsyncGenerator[Any, None]) -> None:
            async for value in gen:
                self._offer(merged, (key, value), "flight_state")

        def plain(key: str) -> Callable[[Any, int], tuple[Any, int]]:
            return lambda v, arrival: (v, arrival)

        sources = {
            "armed": self._stream("armed", tel.subscribe_armed, tel.unsubscribe_armed, plain("armed")),
            "in_air": self._stream("in_air", tel.subscribe_in_air, tel.unsubscribe_in_air, plain("in_air")),
            "flight_mode": self._stream("flight_mode", tel.subscribe_flight_mode, tel.unsubscribe_flight_mode,
                                        plain("flight_mode")),
        }
        tasks = [asyncio.ensure_future(pump(k, g)) for k, g in sources.items()]
        last: FlightState | None = None
        try:
            while True:
                item = await merged.get()
                if item is _CLOSED:
                    return
                key, (value, arrival) = item
                latest[key] = value
                if len(latest) < 3:
                    continue
                mode = latest["flight_mode"]
                name = FlightMode(int(mode)).name if int(mode) in FlightMode._value2member_map_ else str(mode)
                state = FlightState(bool(latest["armed"]), bool(latest["in_air"]), name,
                                    arrival - self.config.latency_usec)
                if last is None or (state.armed, state.in_air, state.flight_mode) != (
                        last.armed, last.in_air, last.flight_mode):
                    last = state
                    yield state
        finally:
            self._queues.discard(merged)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for g in sources.values():
                await g.aclose()

    async def connection(self) -> AsyncGenerator[ConnectionState, None]:
        """MAVSDK's heartbeat-based connection state: the current state first, then every change
        (MAVSDK declares the autopilot lost after about 3 s without a HEARTBEAT)."""
        if self._system is None:
            raise LinkError("autopilot link is not connected")
        raw = self._system._system
        changes = self._stream("connection", raw.subscribe_is_connected, raw.unsubscribe_is_connected,
                               lambda c, arrival: ConnectionState(arrival, bool(c)))
        try:
            last = ConnectionState(self._clock(), bool(raw.is_connected()))
            yield last
            async for state in changes:
                if state.connected != last.connected:
                    last = state
                    yield state
        finally:
            await changes.aclose()

    # ---- sending -------------------------------------------------------------------------------
    async def send_vision_position_estimate(
        self,
        time_usec: int,
        pos_ned_m: ArrayLike,
        rpy_rad: ArrayLike,
        covariance: ArrayLike | None = None,
        reset_counter: int = 0,
    ) -> None:
        """VISION_POSITION_ESTIMATE: local NED position (m), roll/pitch/yaw (rad) of body FRD in NED.

        ``time_usec`` is our clock at the pose's validity (the frame capture time), so the autopilot
        can compensate the delay (PX4 maps it through TIMESYNC). ``covariance``: (21,) upper triangle
        of the 6x6 (x, y, z, roll, pitch, yaw) or the 6x6 itself; None sends MAVLink's "unknown"
        (single NaN). ``reset_counter`` is sent modulo 256 (the MAVLink field is uint8).
        """
        from mavsdk.plugins.mocap import AngleBody, Covariance, MocapError, PositionBody, VisionPositionEstimate

        t = _time("vision estimate time_usec", time_usec)
        p = _vec3("vision estimate pos_ned_m", pos_ned_m)
        r = _vec3("vision estimate rpy_rad", rpy_rad)
        cov = covariance_21("vision estimate covariance", covariance)
        if self._mocap is None:
            raise LinkError("autopilot link is not connected")
        msg = VisionPositionEstimate(self._outgoing_usec(t), PositionBody(*p), AngleBody(*r), Covariance(cov),
                                     int(reset_counter) % 256)
        try:
            await self._mocap.set_vision_position_estimate(msg)
        except MocapError as exc:
            raise LinkError(f"VISION_POSITION_ESTIMATE not sent: {exc.result.name}") from exc

    async def send_odometry(
        self,
        time_usec: int,
        pos_m: ArrayLike,
        q_wxyz: ArrayLike,
        *,
        frame: OdometryFrame = OdometryFrame.LOCAL_NED,
        vel_body_m_s: ArrayLike | None = None,
        ang_vel_body_rad_s: ArrayLike | None = None,
        pose_covariance: ArrayLike | None = None,
        velocity_covariance: ArrayLike | None = None,
        reset_counter: int = 0,
        quality_percent: int = 0,
    ) -> None:
        """ODOMETRY (estimator type VISION): pose of body FRD in ``frame``; child frame BODY_FRD.

        Velocities are in the body frame; None sends NaN (unknown, PX4 then fuses no velocity).
        ``quality_percent``: -1 failed, 0 unknown, 1..100 worst..best (MAVLink semantics).
        """
        from mavsdk.plugins.mocap import (
            AngularVelocityBody,
            Covariance,
            MocapError,
            Odometry,
            PositionBody,
            Quaternion,
            SpeedBody,
        )

        t = _time("odometry time_usec", time_usec)
        p = _vec3("odometry pos_m", pos_m)
        q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1)
        if q.shape != (4,):
            raise ValidationError(f"odometry q_wxyz must have 4 elements, got shape {q.shape}")
        require_finite("odometry q_wxyz", q)
        n = float(np.linalg.norm(q))
        if not 0.9 < n < 1.1:
            raise ValidationError(f"odometry q_wxyz must be a unit quaternion, got norm {n:.3f}")
        q = q / n
        v = _vec3("odometry vel_body_m_s", vel_body_m_s) if vel_body_m_s is not None else (math.nan,) * 3
        w = (_vec3("odometry ang_vel_body_rad_s", ang_vel_body_rad_s) if ang_vel_body_rad_s is not None
             else (math.nan,) * 3)
        pc = covariance_21("odometry pose_covariance", pose_covariance)
        vc = covariance_21("odometry velocity_covariance", velocity_covariance)
        if not -1 <= int(quality_percent) <= 100:
            raise ValidationError(f"odometry quality_percent must be within -1..100, got {quality_percent}")
        if self._mocap is None:
            raise LinkError("autopilot link is not connected")
        if frame is OdometryFrame.LOCAL_NED and self.gate is None:
            raise LinkError(f"ODOMETRY in MAV_FRAME_LOCAL_NED needs the MAVLink gate (a udpin/udpout url), not "
                            f"{self.config.url}: send VISION_POSITION_ESTIMATE or odometry_frame = local_frd")
        if self.gate is not None and frame is not OdometryFrame.LOCAL_FRD:
            self.gate.expect_odometry(frame is OdometryFrame.LOCAL_NED)
        msg = Odometry(
            time_usec=self._outgoing_usec(t),
            frame_id=Odometry.MavFrame["MOCAP_NED" if frame is OdometryFrame.LOCAL_NED else frame.value],
            position_body=PositionBody(*p), q=Quaternion(*(float(x) for x in q)), speed_body=SpeedBody(*v),
            angular_velocity_body=AngularVelocityBody(*w), pose_covariance=Covariance(pc),
            velocity_covariance=Covariance(vc), reset_counter=int(reset_counter) % 256,
            estimator_type=Odometry.MavEstimatorType.VISION, quality_percent=int(quality_percent))
        try:
            await self._mocap.set_odometry(msg)
        except MocapError as exc:
            raise LinkError(f"ODOMETRY not sent: {exc.result.name}") from exc

    async def send_status_text(self, severity: StatusSeverity, text: str) -> None:
        """STATUSTEXT to the autopilot/ground station (MAVSDK's server_utility plugin).

        Whitespace is collapsed; MAVSDK chunks text over 50 characters; more than
        :data:`STATUS_TEXT_MAX_CHARS` is cut (with a log line).
        """
        from mavsdk.plugins.server_utility import ServerUtilityError, StatusTextType

        if self._server_utility is None:
            raise LinkError("autopilot link is not connected")
        sev = StatusSeverity(severity)
        clean = " ".join(str(text).split())
        if len(clean) > STATUS_TEXT_MAX_CHARS:
            logger.info("status text cut to %d characters: %r", STATUS_TEXT_MAX_CHARS, clean)
            clean = clean[:STATUS_TEXT_MAX_CHARS]
        if not clean:
            raise ValidationError("status text is empty")
        try:
            await self._server_utility.send_status_text(StatusTextType[sev.name], clean)
        except ServerUtilityError as exc:
            raise LinkError(f"STATUSTEXT not sent: {exc.result.name}") from exc


def pose_covariance_from_sigmas(pos_sigma_m: Sequence[float], rpy_sigma_rad: Sequence[float]) -> list[float]:
    """Diagonal MAVLink covariance (21 values) from 1-sigma position (m) and roll/pitch/yaw (rad)."""
    s = np.concatenate([np.asarray(pos_sigma_m, float).reshape(3), np.asarray(rpy_sigma_rad, float).reshape(3)])
    return covariance_21("pose sigmas", np.diag(s**2))
