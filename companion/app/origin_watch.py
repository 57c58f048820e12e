"""Following the autopilot's EKF origin: when the app's world frame is known, and when it changed.

:class:`OriginWatch` is the app's state machine for it (no I/O: the runner feeds it GPS_GLOBAL_ORIGIN samples, link
changes and EKF resets, with times, and asks it what to do)::

    UNKNOWN --origin--> KNOWN --link lost / EKF reset--> CONFIRMING --same origin--> KNOWN
                          |                                   |
                          +-------- a different origin -------+--> KNOWN (a new frame: epoch + 1)

- Nothing is sent unless the state is KNOWN (:attr:`OriginWatch.send_allowed`): without an origin the app never
  sends, since it cannot place the turbine in the autopilot's frame.
- A different origin starts a new **epoch**: the runner re-initialises everything that holds positions in the old
  frame (telemetry buffer, anchor, graph, correction) and places the turbine about the new origin, and drops any
  keyframe computed in an earlier epoch. A link loss (the autopilot may have rebooted: PX4 sets a new origin at
  the first fix after boot) and an EKF reset (PX4 bumps ODOMETRY's ``reset_counter`` when it resets its origin)
  stop the sending until the autopilot has reported its origin again.
- A new origin counts once reported twice (the app asks again at once): a single forged or garbled
  GPS_GLOBAL_ORIGIN on the autopilot's path moves nothing, it only pauses the sending for a round trip.
- A ``[home]`` in the config farther than ``home_mismatch_warn_m`` from the reported origin gives a warning.

Every event carries a one-line text for STATUSTEXT and the log (:class:`OriginEvent`).
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import numpy as np

from companion.core.frames import GeodeticPoint
from companion.core.origin import EkfOrigin, OriginConfig, TurbineSite, origin_distance_m, same_origin

log = logging.getLogger(__name__)


class OriginState(enum.Enum):
    UNKNOWN = "unknown"  # never reported this run
    CONFIRMING = "confirming"  # was known; the link dropped or the EKF reset: waiting for the autopilot's word
    KNOWN = "known"


@dataclass(frozen=True)
class OriginEvent:
    """Something to say about the origin: ``severity`` is MAV_SEVERITY (4 warning, 5 notice, 6 info)."""

    time_usec: int
    kind: str  # "candidate", "set", "changed", "confirmed", "doubted", "home_mismatch"
    severity: int
    text: str
    new_epoch: bool = False
    #: also a STATUSTEXT (else the log only): origin set or moved, a [home] mismatch, a reboot; not the pause and
    #: confirmation around every EKF reset, which would flood the ground station
    statustext: bool = True


def _fmt(p: GeodeticPoint) -> str:
    return f"{p.lat_deg:.7f} {p.lon_deg:.7f} {p.alt_m:.1f}m"


class OriginWatch:
    """The origin the app works about (see the module docstring). Times in µs on the app's clock."""

    def __init__(self, config: OriginConfig, site: TurbineSite, home: GeodeticPoint | None = None) -> None:
        self.config = config
        self.site = site
        self.home = home
        self.state = OriginState.UNKNOWN
        self.origin: GeodeticPoint | None = None
        self.first_origin: GeodeticPoint | None = None  # the frame of a base_ned_m given without [home]
        self.epoch = 0  # +1 at each new frame (first origin, then each change)
        self.changes = 0
        self._last_request_usec: int | None = None
        self._doubt_reason = ""
        self._doubt_told = True
        self._candidate: GeodeticPoint | None = None  # a new point reported once, to be confirmed

    # ---- what the runner asks --------------------------------------------------------------------------------
    @property
    def send_allowed(self) -> bool:
        return self.state is OriginState.KNOWN

    def turbine_base_ned_m(self) -> np.ndarray | None:
        """The turbine's base about the current origin (m), None while no origin is known."""
        if self.origin is None:
            return None
        return self.site.base_about(self.origin, self.first_origin)

    def request_due(self, now_usec: int) -> bool:
        """Whether to ask the autopilot for its origin now (then call :meth:`requested`)."""
        if self._last_request_usec is None:
            return True
        interval = self.config.request_interval_s if self.state is OriginState.KNOWN else self.config.retry_interval_s
        return now_usec - self._last_request_usec >= interval * 1e6

    def requested(self, now_usec: int) -> None:
        self._last_request_usec = now_usec

    @property
    def reason(self) -> str:
        """Why nothing may be sent (empty while KNOWN)."""
        if self.state is OriginState.UNKNOWN:
            return "no EKF origin from the autopilot yet"
        if self.state is OriginState.CONFIRMING:
            return f"EKF origin to be confirmed ({self._doubt_reason})"
        return ""

    # ---- what the runner tells -------------------------------------------------------------------------------
    def on_origin(self, o: EkfOrigin) -> list[OriginEvent]:
        """A GPS_GLOBAL_ORIGIN from the autopilot. A point other than the current origin counts only once it has been
        reported twice (the second time in answer to the request it triggers at once): one forged or garbled message
        on the autopilot's path must not move the turbine; meanwhile nothing is sent."""
        p, t = o.point, o.time_usec
        if self.origin is not None and same_origin(self.origin, p):
            self._candidate = None
            if self.state is OriginState.CONFIRMING:
                self.state = OriginState.KNOWN
                return [OriginEvent(t, "confirmed", 6, "EKF origin unchanged: sending may resume",
                                    statustext=self._doubt_told)]
            self.state = OriginState.KNOWN
            return []
        if self._candidate is None or not same_origin(self._candidate, p):
            self._candidate = p
            self._last_request_usec = None  # ask again at once: it counts when reported twice
            if self.state is OriginState.KNOWN:
                self.state = OriginState.CONFIRMING
                self._doubt_reason, self._doubt_told = "a new EKF origin reported", False
            return [OriginEvent(t, "candidate", 6, f"EKF origin {_fmt(p)} reported; asking again to confirm it",
                                statustext=False)]
        self._candidate = None
        events: list[OriginEvent] = []
        if self.origin is None:
            self.first_origin = p
            events.append(OriginEvent(t, "set", 6, f"EKF origin {_fmt(p)}: turbine placed about it", True))
        else:
            d = origin_distance_m(self.origin, p)
            self.changes += 1
            events.append(OriginEvent(t, "changed", 4, f"EKF origin moved {d:.1f} m: re-initialised, turbine "
                                                       f"placed about {_fmt(p)}", True))
        self.origin = p
        self.epoch += 1
        if self.home is not None:
            d_home = origin_distance_m(self.home, p)
            if d_home > self.config.home_mismatch_warn_m:
                events.append(OriginEvent(t, "home_mismatch", 4, f"config [home] is {d_home:.1f} m from the "
                                                                 f"autopilot's EKF origin; using the autopilot's"))
        self.state = OriginState.KNOWN
        return events

    def doubt(self, time_usec: int, reason: str, tell: bool = True) -> list[OriginEvent]:
        """The frame may have changed (link lost, reboot, EKF reset): stop sending until the origin is reported
        again. ``tell``: say so in STATUSTEXT too (and of the confirmation)."""
        if self.state is not OriginState.KNOWN:
            return []
        self.state = OriginState.CONFIRMING
        self._doubt_reason = reason
        self._doubt_told = tell
        self._last_request_usec = None  # ask at once
        return [OriginEvent(time_usec, "doubted", 5, f"{reason}: estimates paused until the EKF origin is confirmed",
                            statustext=tell)]

    def on_link(self, time_usec: int, connected: bool) -> list[OriginEvent]:
        return [] if connected else self.doubt(time_usec, "autopilot link lost")

    def on_reset(self, time_usec: int) -> list[OriginEvent]:
        return self.doubt(time_usec, "EKF reset", tell=False) if self.config.confirm_after_reset else []
