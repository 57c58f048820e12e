"""Health state machine: may estimates be sent to the autopilot, how good are they, what to tell the pilot.

States (:class:`HealthState`)::

    WAITING_FOR_AUTOPILOT --link up--> WAITING_FOR_TURBINE --good keyframes--> TRACKING
    TRACKING --turbine out of view / bad keyframes / no good keyframe for degraded_after_s--> DEGRADED
    DEGRADED --good keyframe--> TRACKING
    TRACKING | DEGRADED --carried correction no longer trustworthy--> LOST --good keyframes--> TRACKING (reinitialise)
    any --heartbeat or telemetry stale--> WAITING_FOR_AUTOPILOT

Estimates may be sent only in TRACKING and DEGRADED (``send_allowed``). **Graceful degradation**: without good
keyframes the app keeps sending the last trusted correction carried forward on the telemetry, whose covariance
grows with time (the correction filter's process model, :mod:`companion.core.correction_filter`), as long as that
carried correction is still trustworthy: from ``degraded_after_s`` after the last good keyframe on, its sent sigmas
(``HealthInputs.carried_sigma_*``) within ``max_carried_sigma_position_m`` / ``max_carried_sigma_yaw_deg``, and at
most ``max_carry_s`` since the last good keyframe. Only beyond them is the turbine LOST and sending stops, so the
autopilot never gets a pose whose covariance understates its error, and never a self-inflicted gap: a stretch of
keyframes without usable correspondences (the tower climb, where the parked blade hangs in front of the tower and
every line sample is covered) no longer stops the stream. Without carried sigmas (a caller that does not know them)
the old rule holds: LOST after ``lost_after_s`` without a good keyframe. Coming back to TRACKING
after LOST, or after the link dropped while tracking, sets ``reinitialise`` (and ``reinit_cause``: which of
the two): the caller restarts the estimator and increments the estimate's ``reset_counter``.

A keyframe is *good* when it has at least ``min_correspondences`` correspondences (points + lines), its
correction passed the filter's gate, and its position covariance trace is at most
``max_position_cov_trace_m2``. Pure: time comes in with the inputs (integer microseconds).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import Enum, IntEnum

from companion.errors import ValidationError

log = logging.getLogger(__name__)

#: MAVLink STATUSTEXT carries at most 50 characters per message.
STATUSTEXT_MAX_CHARS = 50


class HealthState(Enum):
    WAITING_FOR_AUTOPILOT = "waiting_for_autopilot"
    WAITING_FOR_TURBINE = "waiting_for_turbine"
    TRACKING = "tracking"
    DEGRADED = "degraded"
    LOST = "lost"


class ReinitCause(Enum):
    """Why the estimator must restart (:attr:`HealthStatus.reinit_cause`)."""

    #: The turbine was lost (LOST) and found again: the vehicle's telemetry went on meanwhile, so the last
    #: trusted correction of it may seed the new graph (see ``[filter] carry_over_loss_s``).
    TRACKING_LOST = "tracking_lost"
    #: The autopilot link or its telemetry dropped while tracking: the autopilot may have reset its local frame,
    #: so the new graph starts from the bare GPS/IMU pose.
    LINK_LOST = "link_lost"


class Severity(IntEnum):
    """MAVLink ``MAV_SEVERITY`` values (lower is more severe)."""

    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6


_SEVERITY = {
    HealthState.WAITING_FOR_AUTOPILOT: Severity.WARNING,
    HealthState.WAITING_FOR_TURBINE: Severity.NOTICE,
    HealthState.TRACKING: Severity.INFO,
    HealthState.DEGRADED: Severity.WARNING,
    HealthState.LOST: Severity.ERROR,
}


@dataclass(frozen=True)
class HealthConfig:
    """Thresholds (seconds, counts, square metres)."""

    heartbeat_timeout_s: float = 3.0
    telemetry_timeout_s: float = 0.5
    min_prior_visible_fraction: float = 0.2
    min_correspondences: int = 6
    #: Correspondence count giving full marks in ``quality_percent``.
    good_correspondences: int = 30
    max_position_cov_trace_m2: float = 4.0
    #: A keyframe whose correspondences do not fit the model better than this (RMS px at the heatmap size) is
    #: not good: the network saw something the skeleton cannot explain. 2.5 px: with the GPS/IMU chain held at
    #: its real precision (``[graph] odom_sigma_translation_m``) a keyframe no longer bends to fit a few-pixel
    #: offset of the network, and 2.0 px stopped sending for seconds while the estimate was right (nine SITL
    #: flights: estimates sent 92 % of the time instead of 85 %, the same position error).
    max_fit_rms_px: float = 2.5
    #: Consecutive good keyframes needed to start (or restart after LOST) tracking.
    min_good_keyframes_to_track: int = 2
    degraded_after_bad_keyframes: int = 2
    degraded_after_s: float = 1.5
    #: Without a good keyframe for this long the turbine is LOST, unless the caller says how uncertain the carried
    #: correction is (``HealthInputs.carried_sigma_*``): then the bounds below decide.
    lost_after_s: float = 4.0
    #: The carried correction is trusted while the sigmas sent with it (largest position axis, yaw) stay at most
    #: these. 1.5 m: a standard GNSS receiver's horizontal accuracy (u-blox NEO-M9N datasheet: 1.5 m CEP), beyond
    #: which the estimate tells PX4 nothing its GNSS does not; 3 deg: EKF2's yaw with a healthy magnetometer
    #: (``EKF2_MAG_NOISE`` 0.05 gauss; PX4 warns beyond a few degrees of heading innovation).
    max_carried_sigma_position_m: float = 1.5
    max_carried_sigma_yaw_deg: float = 3.0
    #: ... and for at most this long after the last good keyframe, whatever the sigmas say (a drift faster than
    #: the correction filter models would otherwise be carried indefinitely). 30 s: half of the filter's
    #: ``carry_over_loss_s``, a few minutes' share of GNSS wander (time constants of tens of seconds to minutes).
    max_carry_s: float = 30.0

    def __post_init__(self) -> None:
        times = [
            self.heartbeat_timeout_s,
            self.telemetry_timeout_s,
            self.degraded_after_s,
            self.lost_after_s,
            self.max_carried_sigma_position_m,
            self.max_carried_sigma_yaw_deg,
            self.max_carry_s,
        ]
        if not all(math.isfinite(t) and t > 0.0 for t in times):
            raise ValidationError("health timeouts and carried-sigma bounds must be finite and positive")
        if self.lost_after_s < self.degraded_after_s:
            raise ValidationError(
                f"health lost_after_s ({self.lost_after_s}) must be >= degraded_after_s ({self.degraded_after_s})"
            )
        if self.max_carry_s < self.lost_after_s:
            raise ValidationError(
                f"health max_carry_s ({self.max_carry_s}) must be >= lost_after_s ({self.lost_after_s})"
            )
        if not 0.0 <= self.min_prior_visible_fraction <= 1.0:
            raise ValidationError("health min_prior_visible_fraction must be within [0, 1]")
        if not (math.isfinite(self.max_position_cov_trace_m2) and self.max_position_cov_trace_m2 > 0.0):
            raise ValidationError("health max_position_cov_trace_m2 must be finite and positive")
        counts = [
            self.min_correspondences,
            self.good_correspondences,
            self.min_good_keyframes_to_track,
            self.degraded_after_bad_keyframes,
        ]
        if min(counts) < 1:
            raise ValidationError("health counts must all be >= 1")


@dataclass(frozen=True)
class KeyframeHealth:
    """What one processed keyframe says about tracking."""

    n_points: int
    n_lines: int
    #: Trace of the optimised position covariance (m^2); inf when unknown.
    position_cov_trace_m2: float
    #: Whether the correction filter accepted this keyframe (GateResult.accepted).
    gate_accepted: bool = True
    #: RMS re-projection residual of its correspondences at the optimised pose (px; NaN: none).
    fit_rms_px: float = 0.0

    @property
    def n_correspondences(self) -> int:
        return self.n_points + self.n_lines


@dataclass(frozen=True)
class HealthInputs:
    """One tick. Ages in seconds (``math.inf``: never received); ``keyframe`` set when one was processed.

    ``carried_sigma_position_m`` / ``carried_sigma_yaw_deg``: the 1-sigma (largest position axis; yaw) that would
    be sent now with the carried correction (None: unknown, then ``lost_after_s`` decides LOST).
    """

    time_usec: int
    heartbeat_age_s: float
    telemetry_age_s: float
    prior_visible_fraction: float
    keyframe: KeyframeHealth | None = None
    carried_sigma_position_m: float | None = None
    carried_sigma_yaw_deg: float | None = None


@dataclass(frozen=True)
class HealthEvent:
    """A state transition, for the log and for STATUSTEXT (``text``, at most 50 characters)."""

    time_usec: int
    previous: HealthState
    state: HealthState
    reason: str
    severity: Severity

    @property
    def text(self) -> str:
        return f"TL {self.state.name}: {self.reason}"[:STATUSTEXT_MAX_CHARS]


@dataclass(frozen=True)
class HealthStatus:
    """Result of one tick."""

    state: HealthState
    send_allowed: bool
    quality_percent: int
    reinitialise: bool
    events: tuple[HealthEvent, ...]
    #: Why the machine is in this state (human-readable, short).
    reason: str
    #: Why ``reinitialise`` is set (None when it is not).
    reinit_cause: ReinitCause | None = None


class HealthMonitor:
    """The state machine. Call :meth:`update` on every tick (and with ``keyframe`` set after each keyframe)."""

    def __init__(self, config: HealthConfig | None = None) -> None:
        self.config = config or HealthConfig()
        self._state = HealthState.WAITING_FOR_AUTOPILOT
        self._reason = "no autopilot yet"
        self._time_usec: int | None = None
        self._last_good_usec: int | None = None
        self._last_quality = 0.0
        self._good_run = 0
        self._bad_run = 0
        self._has_tracked = False
        self._need_reinit = False
        self._carry_limit_s = self.config.lost_after_s  # the longest carry the latest inputs allow

    @property
    def state(self) -> HealthState:
        return self._state

    def keyframe_is_good(self, kf: KeyframeHealth) -> bool:
        c = self.config
        trace = kf.position_cov_trace_m2
        return (
            kf.gate_accepted
            and kf.n_correspondences >= c.min_correspondences
            and not math.isnan(trace)
            and trace <= c.max_position_cov_trace_m2
            and not (kf.fit_rms_px > c.max_fit_rms_px)
        )

    def keyframe_quality(self, kf: KeyframeHealth) -> float:
        """0..100 from the correspondence count and the position covariance."""
        c = self.config
        corr = min(1.0, kf.n_correspondences / c.good_correspondences)
        cov = min(1.0, max(0.0, 1.0 - kf.position_cov_trace_m2 / c.max_position_cov_trace_m2))
        return 100.0 * corr * (0.5 + 0.5 * cov)

    def update(self, inp: HealthInputs) -> HealthStatus:
        """Advance the machine by one tick."""
        self._check(inp)
        c = self.config
        t = inp.time_usec
        self._time_usec = t
        events: list[HealthEvent] = []
        reinitialise = False
        cause: ReinitCause | None = None

        kf = inp.keyframe
        if kf is not None:
            if self.keyframe_is_good(kf):
                if self._last_good_usec is not None and (t - self._last_good_usec) * 1e-6 > c.degraded_after_s:
                    self._good_run = 0  # "consecutive" good keyframes must also be close in time
                self._last_good_usec = t
                self._last_quality = self.keyframe_quality(kf)
                self._good_run += 1
                self._bad_run = 0
            else:
                self._good_run = 0
                self._bad_run += 1

        if inp.heartbeat_age_s > c.heartbeat_timeout_s or inp.telemetry_age_s > c.telemetry_timeout_s:
            why = (
                f"no heartbeat {_age(inp.heartbeat_age_s)}"
                if inp.heartbeat_age_s > c.heartbeat_timeout_s
                else f"telemetry stale {_age(inp.telemetry_age_s)}"
            )
            if self._state in (HealthState.TRACKING, HealthState.DEGRADED, HealthState.LOST):
                self._need_reinit = self._has_tracked
            self._good_run = 0
            self._go(HealthState.WAITING_FOR_AUTOPILOT, why, events)
            return self._status(events, False)

        if self._state is HealthState.WAITING_FOR_AUTOPILOT:
            self._go(HealthState.WAITING_FOR_TURBINE, "autopilot link up", events)

        age_s = math.inf if self._last_good_usec is None else (t - self._last_good_usec) * 1e-6
        in_view = inp.prior_visible_fraction >= c.min_prior_visible_fraction
        s = self._state
        if s in (HealthState.WAITING_FOR_TURBINE, HealthState.LOST):
            if self._good_run >= c.min_good_keyframes_to_track and age_s == 0.0:
                reinitialise = self._need_reinit or s is HealthState.LOST
                if reinitialise:
                    cause = ReinitCause.LINK_LOST if self._need_reinit else ReinitCause.TRACKING_LOST
                self._need_reinit = False
                self._has_tracked = True
                self._go(HealthState.TRACKING, "reacquired, reinit" if reinitialise else "turbine found", events)
            elif s is HealthState.WAITING_FOR_TURBINE:
                self._reason = "turbine not in view" if not in_view else "searching"
        elif s in (HealthState.TRACKING, HealthState.DEGRADED):
            lost = self._lost_reason(inp, age_s)
            if lost is not None:
                self._good_run = 0
                self._go(HealthState.LOST, lost, events)
            elif s is HealthState.DEGRADED and age_s == 0.0:
                self._go(HealthState.TRACKING, "recovered", events)
            elif s is HealthState.TRACKING and age_s > 0.0:
                if not in_view:
                    self._go(HealthState.DEGRADED, "turbine out of view", events)
                elif self._bad_run >= c.degraded_after_bad_keyframes:
                    self._go(HealthState.DEGRADED, f"{self._bad_run} bad keyframes", events)
                elif age_s > c.degraded_after_s:
                    self._go(HealthState.DEGRADED, f"no good keyframe {_age(age_s)}", events)
        return self._status(events, reinitialise, age_s, cause)

    # ---- internals --------------------------------------------------------------------------------
    def _lost_reason(self, inp: HealthInputs, age_s: float) -> str | None:
        """Why the carried correction may no longer be sent (None: it may), ``age_s`` since the last good
        keyframe (module doc: graceful degradation)."""
        c = self.config
        if age_s == 0.0:
            return None
        sp, sy = inp.carried_sigma_position_m, inp.carried_sigma_yaw_deg
        self._carry_limit_s = c.lost_after_s if sp is None or sy is None else c.max_carry_s
        if sp is None or sy is None:
            return f"no good keyframe {_age(age_s)}" if age_s > c.lost_after_s else None
        if age_s <= c.degraded_after_s:
            return None  # a good keyframe is this recent: its own covariance vouches for it (trace bound)
        if age_s > c.max_carry_s:
            return f"no good keyframe {_age(age_s)}"
        if not sp <= c.max_carried_sigma_position_m:
            return f"carried sigma {sp:.1f}m after {_age(age_s)}"
        if not sy <= c.max_carried_sigma_yaw_deg:
            return f"carried yaw sigma {sy:.1f}deg after {_age(age_s)}"
        return None

    def _check(self, inp: HealthInputs) -> None:
        for name, v in (
            ("heartbeat_age_s", inp.heartbeat_age_s),
            ("telemetry_age_s", inp.telemetry_age_s),
            ("prior_visible_fraction", inp.prior_visible_fraction),
        ):
            if math.isnan(v) or v < 0.0:
                raise ValidationError(f"health input {name} must be >= 0 (inf allowed), got {v}")
        if self._time_usec is not None and inp.time_usec < self._time_usec:
            raise ValidationError(f"health time_usec went backwards: {inp.time_usec} < {self._time_usec}")
        for name, sig in (
            ("carried_sigma_position_m", inp.carried_sigma_position_m),
            ("carried_sigma_yaw_deg", inp.carried_sigma_yaw_deg),
        ):
            if sig is not None and (math.isnan(sig) or sig < 0.0):  # inf: not trustworthy at all
                raise ValidationError(f"health input {name} must be >= 0 (inf allowed), got {sig}")

    def _go(self, state: HealthState, reason: str, events: list[HealthEvent]) -> None:
        self._reason = reason
        if state is self._state:
            return
        ev = HealthEvent(int(self._time_usec or 0), self._state, state, reason, _SEVERITY[state])
        events.append(ev)  # logged once, by whoever handles the events (companion.app.runner), not here
        self._state = state

    def _status(
        self,
        events: list[HealthEvent],
        reinitialise: bool,
        age_s: float = math.inf,
        cause: ReinitCause | None = None,
    ) -> HealthStatus:
        send = self._state in (HealthState.TRACKING, HealthState.DEGRADED)
        quality = 0.0
        if send:
            fresh = max(0.0, 1.0 - age_s / self._carry_limit_s)
            quality = self._last_quality * fresh
            if self._state is HealthState.DEGRADED:
                quality = min(quality, 50.0)
        return HealthStatus(self._state, send, int(round(quality)), reinitialise, tuple(events), self._reason, cause)


def _age(age_s: float) -> str:
    return "ever" if math.isinf(age_s) else f"{age_s:.1f}s"
