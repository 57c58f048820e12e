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

import logging
import select
import socket
import threading
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import common as mavlink2

from companion.core.frames import (
    GeodeticPoint,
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
from sitl.mock_commands import _MockCommands
from sitl.mock_origin import OriginMove
from sitl.mock_types import (
    DEFAULT_PARAMS,
    WRONG_PARAMS,
    GpsReport,
    MockAutopilotConfig,
    StateFn,
    StreamRates,
    _TimesyncEstimator,
    _UdpWriter,
    circle_state,
    constant_state,
    free_udp_port,
)

logger = logging.getLogger(__name__)


class MockAutopilot(_MockCommands):
    """PX4-like MAVLink endpoint; see the module docstring. Use as a context manager."""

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

    def inject_reset(self, d_pos_ned_m: ArrayLike, d_yaw_rad: float = 0.0) -> None:
        """An EKF reset of the autopilot's own: a step in what it publishes and a new ODOMETRY ``reset_counter``
        (needs the emulated fusion, which holds the EKF's output correction)."""
        if self.fusion is None:
            raise ValidationError("inject_reset needs a MockAutopilot with fusion")
        self.fusion.inject_reset(np.asarray(d_pos_ned_m, dtype=np.float64), d_yaw_rad)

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



__all__ = [
    "DEFAULT_PARAMS", "EstimateMessage", "GpsReport", "MockAutopilot", "MockAutopilotConfig", "OriginMove",
    "Px4FlightMode", "WRONG_PARAMS", "ReceivedEstimate", "ReceivedStatusText", "StateFn", "StreamRates", "VehicleState",
    "circle_state", "constant_state", "free_udp_port", "monotonic_usec",
]
