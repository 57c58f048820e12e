"""The mock autopilot's EKF origin (:class:`MockOrigin`), as PX4 keeps and announces it.

PX4 sets its EKF origin (``vehicle_local_position.ref_lat/ref_lon/ref_alt``) at the first GNSS fix after boot, may
reset it in flight (which steps the local position and the ODOMETRY ``reset_counter``) and loses it at a reboot. Its
``GPS_GLOBAL_ORIGIN`` stream (1 Hz in Onboard mode) sends only when the origin was set or changed since it last sent,
and ``MAV_CMD_REQUEST_MESSAGE`` forces a send (refused while none is set). :class:`MockOrigin` holds that state for
:class:`sitl.mock_autopilot.MockAutopilot` (thread-safe: the mock's loop and the test's thread both call it).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.core.frames import GeodeticPoint, geodetic_to_ned, ned_to_geodetic

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class OriginMove:
    """A scheduled change of the mock's EKF origin, ``at_s`` after start: to ``origin`` in flight (an EKF origin
    reset), or with ``reboot_s`` > 0 a reboot: silent for that long, then a new boot whose origin ``origin`` is set
    ``origin_delay_s`` after it (None: the config's home)."""

    at_s: float
    origin: GeodeticPoint | None = None
    reboot_s: float = 0.0
    origin_delay_s: float = 0.0


class MockOrigin:
    """The EKF origin of one mock autopilot. ``clock()``: the mock's host clock (µs)."""

    def __init__(self, home: GeodeticPoint, clock: Callable[[], int], moves: tuple[OriginMove, ...] = ()) -> None:
        self.home = home
        self._clock = clock
        self._lock = threading.Lock()
        self._origin: GeodeticPoint | None = None
        self.set_at_boot_us = 0  # the boot time it was set (PX4's ref_timestamp, GPS_GLOBAL_ORIGIN.time_usec)
        self._announced: GeodeticPoint | None = None
        self._due_usec: int | None = None  # when this boot's origin gets set
        self._next: GeodeticPoint | None = None
        self._reboot_next: tuple[GeodeticPoint | None, float] = (None, 0.0)
        self.resets = 0  # in-flight origin resets, added to ODOMETRY's reset_counter
        self._silent_until_usec = 0  # rebooting: nothing sent or answered before
        self._moves = sorted(moves, key=lambda m: m.at_s)
        self._start_usec = 0

    @property
    def origin(self) -> GeodeticPoint | None:
        with self._lock:
            return self._origin

    def start(self, origin: GeodeticPoint | None, delay_s: float) -> None:
        """At boot: the origin (None: home) is set ``delay_s`` from now."""
        self._start_usec = self._clock()
        self._schedule(origin, delay_s)

    def _schedule(self, origin: GeodeticPoint | None, delay_s: float) -> None:
        with self._lock:
            self._next = origin if origin is not None else self.home
            self._due_usec = self._clock() + int(delay_s * 1e6)

    def set(self, origin: GeodeticPoint, boot_us: int) -> None:
        """Set it now (``boot_us``: the autopilot's time since boot); a change of a set origin is a reset."""
        with self._lock:
            if self._origin is not None:
                self.resets += 1
            self._origin = origin
            self.set_at_boot_us = boot_us
            self._due_usec = None
        logger.info("mock autopilot: EKF origin now %.7f %.7f %.1f", origin.lat_deg, origin.lon_deg, origin.alt_m)

    def reboot(self, down_s: float, origin: GeodeticPoint | None, origin_delay_s: float) -> None:
        with self._lock:
            self._silent_until_usec = self._clock() + int(down_s * 1e6)
            self._origin = None
            self._announced = None
            self._due_usec = None
            self._reboot_next = (origin, origin_delay_s)
        logger.info("mock autopilot: rebooting (%.1f s silent)", down_s)

    def silent(self, now: int) -> bool:
        return bool(self._silent_until_usec) and now < self._silent_until_usec

    def tick(self, now: int, boot_us: Callable[[], int]) -> bool:
        """Scheduled moves, the end of a reboot (returns True: the caller restarts its boot clock), an origin due."""
        while self._moves and now - self._start_usec >= self._moves[0].at_s * 1e6:
            mv = self._moves.pop(0)
            if mv.reboot_s > 0:
                self.reboot(mv.reboot_s, mv.origin, mv.origin_delay_s)
            else:
                self.set(mv.origin if mv.origin is not None else self.home, boot_us())
        with self._lock:
            booted = bool(self._silent_until_usec) and now >= self._silent_until_usec
            if booted:
                self._silent_until_usec = 0
        if booted:
            self._schedule(*self._reboot_next)
            logger.info("mock autopilot: booted again")
            return True
        with self._lock:
            due = self._due_usec is not None and now >= self._due_usec and not self._silent_until_usec
            nxt = self._next
        if due and nxt is not None:
            self.set(nxt, boot_us())
        return False

    def to_announce(self, force: bool = False) -> GeodeticPoint | None:
        """The origin GPS_GLOBAL_ORIGIN should carry now: when set or changed since the last (or ``force``: a
        request), marking it announced; None: nothing to send."""
        with self._lock:
            o = self._origin
            if o is None or (not force and o == self._announced):
                return None
            self._announced = o
            return o

    def local_ned(self, pos_home_ned_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """A position given about ``home`` (the simulator's world) in the local frame about the EKF origin."""
        o = self._origin
        if o is None or o == self.home:
            return np.asarray(pos_home_ned_m, dtype=np.float64)
        return geodetic_to_ned(ned_to_geodetic(pos_home_ned_m, self.home), o)
