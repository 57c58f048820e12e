"""Telemetry into the app, and what may go out: the gate, the smoother and the buffer, and the guard on sending.

:class:`TelemetryIntake` is the only way the autopilot's attitude and local position reach the
:class:`~companion.io.telemetry.TelemetryBuffer`: every sample passes the
:class:`~companion.core.telemetry_gate.TelemetryGate` first, so a rejected sample never enters the position
smoother (one junk LOCAL_POSITION_NED averaged into its ~5 s window once put 42 estimates more than 3 m off),
and a re-anchored stream (the autopilot's estimate stepped) restarts the smoother instead of being blended in.
The gate sees the samples as the autopilot sent them; what the app makes of them afterwards (``*_transform``:
the runner's GNSS anchor, which removes what the autopilot fused from our own estimates) runs only on samples the
gate accepted, so junk reaches neither. An EKF reset the autopilot announces (ODOMETRY ``reset_counter``,
:meth:`TelemetryIntake.expect_step`) restarts the gate's references instead of being rejected for a second.

:meth:`TelemetryIntake.guard` decides, on every publish tick, whether an estimate may go out now and with how
much more covariance:

- telemetry older than ``[output] max_telemetry_age_s``: nothing is sent;
- rejections within ``[telemetry] doubt_window_s``: the covariance grows by the gate's steps
  (:meth:`~companion.core.telemetry_gate.TelemetryDoubt.inflation_6x6`);
- ``stop_after_rejections`` of them: nothing is sent until ``resume_after_s`` without one (STATUSTEXT names
  the message and field);
- a TIMESYNC answer from a component other than the autopilot (MAVSDK may have taken its clock for the
  outgoing time stamps): nothing is sent until the autopilot's own next answer (STATUSTEXT names the sender);
- another component claiming to be an autopilot: STATUSTEXT once (its messages are already ignored).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.core.telemetry_filter import PositionSmoother
from companion.core.telemetry_gate import (
    DoubtLevel,
    GateVerdict,
    TelemetryDoubt,
    TelemetryGate,
    TelemetryGateConfig,
)
from companion.errors import TurbineLocError
from companion.io.clock import monotonic_usec
from companion.io.mavsdk_link import LinkTrust
from companion.io.telemetry import AttitudeSample, PoseLookup, PositionSample, TelemetryBuffer

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SendDecision:
    """One publish tick's verdict. ``texts``: STATUSTEXT lines to send now (severity, text <= 50 chars)."""

    send: bool
    reason: str = ""
    inflation_6x6: np.ndarray | None = None
    texts: tuple[tuple[int, str], ...] = ()


# MAV_SEVERITY
_WARNING, _NOTICE, _CRITICAL = 4, 5, 2


class TelemetryIntake:
    """Gate -> smoother -> buffer for attitude and position; :meth:`guard` for the publisher's output."""

    def __init__(
        self,
        buffer: TelemetryBuffer,
        smoother: PositionSmoother,
        config: TelemetryGateConfig | None = None,
        max_telemetry_age_s: float = 0.3,
        clock: Callable[[], int] = monotonic_usec,
        attitude_transform: Callable[[AttitudeSample], AttitudeSample] | None = None,
        position_transform: Callable[[PositionSample], PositionSample] | None = None,
    ) -> None:
        if not (math.isfinite(max_telemetry_age_s) and max_telemetry_age_s > 0.0):
            raise ValueError(f"max_telemetry_age_s must be finite and > 0, got {max_telemetry_age_s}")
        self.buffer = buffer
        self.smoother = smoother
        self.config = config or TelemetryGateConfig()
        self.gate = TelemetryGate(self.config)
        self.doubt = TelemetryDoubt(self.config)
        self.max_telemetry_age_s = float(max_telemetry_age_s)
        self._clock = clock
        self._att_transform = attitude_transform
        self._pos_transform = position_transform
        self.rejected = 0
        #: samples older than their stream's newest, dropped (by stream)
        self.out_of_order: dict[str, int] = {}
        self._newest: dict[str, int] = {}
        self._stopped_for: str | None = None  # what the last STOP text named
        self._rogues_told: set[tuple[int, int]] = set()
        self._pos_stamps: tuple[int, int] | None = None  # (app, autopilot) stamps of the last position smoothed

    # ---- samples ---------------------------------------------------------------------------------
    def expect_step(self) -> None:
        """The autopilot announced a reset of its estimate (ODOMETRY ``reset_counter``): see
        :meth:`TelemetryGate.expect_step`."""
        self.gate.expect_step()

    def on_attitude(self, s: AttitudeSample) -> bool:
        """Gate one attitude sample (as the autopilot sent it), transform it (``attitude_transform``) and store it
        if plausible; True when stored."""
        if self._older("attitude", s.time_usec):
            return False
        v = self.gate.check_attitude(s.time_usec, s.q_wxyz, s.autopilot_time_usec)
        if not v.accepted:
            self._rejected(v)
            return False
        if v.reanchored:
            log.warning("telemetry: %s", v.reason)
        if self._att_transform is not None:
            try:
                s = self._att_transform(s)
            except TurbineLocError as exc:
                self._rejected(GateVerdict(False, False, "ATTITUDE_QUATERNION (transform)", str(exc)))
                return False
        return self.buffer.add_attitude(s)

    def on_position(self, s: PositionSample) -> bool:
        """Gate one local-position sample (as the autopilot sent it); if plausible transform it
        (``position_transform``), smooth it and store it; True when stored."""
        if self._older("position", s.time_usec):
            return False
        v = self.gate.check_position(s.time_usec, s.pos_ned_m, s.vel_ned_m_s, s.autopilot_time_usec)
        if not v.accepted:
            self._rejected(v)
            return False
        if self._pos_transform is not None:
            try:
                s = self._pos_transform(s)
            except TurbineLocError as exc:
                self._rejected(GateVerdict(False, False, "LOCAL_POSITION_NED (transform)", str(exc)))
                return False
        expected = self.smoother.expected_position(s.time_usec)
        jump = math.inf if expected is None else float(np.linalg.norm(np.asarray(s.pos_ned_m) - expected))
        if v.reanchored or (expected is not None and jump > self.config.max_position_step_m):
            # a step the smoother must not blend in over its tau_s (re-anchored, or announced by the autopilot)
            log.warning("telemetry: position stepped %.1f m (%s); position smoother restarted", jump,
                        v.reason or "autopilot reset")
            self.smoother.reset()
        vel = self._on_app_clock(s)
        try:
            p = self.smoother.update(s.time_usec, np.asarray(s.pos_ned_m), vel)
        except TurbineLocError as exc:  # never let one sample end the stream
            self._rejected(GateVerdict(False, False, "LOCAL_POSITION_NED (smoother)", str(exc)))
            return False
        return self.buffer.add_position(
            PositionSample(s.time_usec, (float(p[0]), float(p[1]), float(p[2])), (float(vel[0]), float(vel[1]),
                           float(vel[2])), s.autopilot_time_usec)
        )

    def _on_app_clock(self, s: PositionSample) -> np.ndarray:
        """The sample's velocity per second of the app's clock: the autopilot's is per second of its own, which a
        lockstep simulator runs at its real-time factor (issue 25). The ratio of the two stamps' intervals is the
        clock mapping's rate (the app stamp is the mapped autopilot stamp); at 1.05x an unconverted velocity made
        the smoother (tau_s 5 s) lag 5 % x v x tau = 0.75 m at 3 m/s."""
        v = np.asarray(s.vel_ned_m_s, dtype=np.float64)
        last, ap = self._pos_stamps, s.autopilot_time_usec
        self._pos_stamps = None if ap is None else (s.time_usec, ap)
        if last is None or ap is None or s.time_usec <= last[0] or ap <= last[1]:
            return v
        ratio = (ap - last[1]) / (s.time_usec - last[0])
        return v * ratio if 0.8 <= ratio <= 1.25 else v  # beyond any simulator's rate: a stall or a step

    def _older(self, stream: str, time_usec: int) -> bool:
        """Whether a sample is older than the stream's newest one (dropped, not doubted: the clock mapping of the
        autopilot's stamps can step back a little when it re-learns the offset after a stall)."""
        last = self._newest.get(stream)
        if last is not None and time_usec < last:
            self.out_of_order[stream] = self.out_of_order.get(stream, 0) + 1
            n = self.out_of_order[stream]
            if n == 1 or n % 100 == 0:
                log.warning("telemetry: %s sample %d us older than the newest dropped (%d so far)", stream,
                            last - time_usec, n)
            return True
        self._newest[stream] = int(time_usec)
        return False

    def _rejected(self, v: GateVerdict) -> None:
        self.rejected += 1
        self.doubt.reject(self._clock(), v)
        if self.rejected <= 5 or self.rejected % 100 == 0:
            log.warning("telemetry sample rejected (%d so far): %s: %s", self.rejected, v.field, v.reason)

    # ---- output ----------------------------------------------------------------------------------
    def telemetry_age_s(self, now_usec: int) -> float:
        """Age of the newest pose the buffer can give (the older of attitude and position), s; inf if none."""
        latest = self.buffer.latest_time_usec()
        return math.inf if latest is None else max(0.0, (now_usec - latest) * 1e-6)

    def pose_to_publish(self, now_usec: int, after_usec: int | None = None) -> PoseLookup | None:
        """The telemetry pose an estimate is built on at ``now_usec``: the pose at ``now_usec`` (interpolated, or
        extrapolated within the buffer's ``max_extrapolation_usec``); if the newest telemetry is older than that
        margin (a busy event loop handed it over late, a message or two lost), the pose *at* the newest telemetry,
        stamped with its own time, as long as it is at most ``max_telemetry_age_s`` old: the autopilot places a
        vision estimate by its time stamp (PX4 maps it through TIMESYNC), so a late pose is still exact, where
        skipping the tick would leave a gap. None when there is none, or no newer one than ``after_usec`` (time
        stamps sent must increase)."""
        look = self.buffer.pose_at(now_usec)
        if not look.ok:
            latest = self.buffer.latest_time_usec()
            if latest is None or (now_usec - latest) * 1e-6 > self.max_telemetry_age_s:
                return None
            look = self.buffer.pose_at(latest)
            if not look.ok:
                return None
        if after_usec is not None and look.time_usec <= after_usec:
            return None
        return look

    def guard(self, now_usec: int, trust: LinkTrust | None = None) -> SendDecision:
        """May an estimate be sent at ``now_usec``, and with how much more covariance (module docstring)."""
        texts: list[tuple[int, str]] = []
        if trust is not None:
            for ids in trust.rogue_autopilots:
                if ids not in self._rogues_told:
                    self._rogues_told.add(ids)
                    texts.append((_CRITICAL, f"TL rogue autopilot {ids[0]}/{ids[1]} ignored"))
        stop: str | None = None
        d = self.doubt.state(now_usec)
        if trust is not None and trust.timesync_suspect:
            src = trust.stranger_timesync_from or (0, 0)
            stop = f"TIMESYNC from {src[0]}/{src[1]}"
        elif d.level is DoubtLevel.STOPPED:
            stop = f"bad {d.field}"
        prev = self._stopped_for
        if stop is not None and prev is not None and stop.startswith("bad") == prev.startswith("bad"):
            stop = prev  # the same episode: said once, with what started it
        if stop != self._stopped_for:
            if stop is not None:
                texts.append((_CRITICAL, f"TL STOP: {stop}"[:50]))
                log.error("estimates stopped: %s (%s)", stop, d.reason if stop.startswith("bad") else "time base")
            else:
                texts.append((_NOTICE, "TL telemetry trusted again"))
                log.warning("estimates resume: telemetry trusted again")
            self._stopped_for = stop
        if stop is not None:
            return SendDecision(False, stop, None, tuple(texts))
        age = self.telemetry_age_s(now_usec)
        if age > self.max_telemetry_age_s:
            return SendDecision(False, f"telemetry {age:.2f} s old", None, tuple(texts))
        inflation = self.doubt.inflation_6x6() if d.level is DoubtLevel.DOUBTFUL else None
        return SendDecision(True, "doubtful" if inflation is not None else "", inflation, tuple(texts))
