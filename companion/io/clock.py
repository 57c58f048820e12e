"""The app's one clock (host monotonic time in integer microseconds) and the autopilot-to-companion mapping.

Every ``time_usec`` inside the app (telemetry arrival, frame capture, estimates) is on this clock. On Linux it
is system-wide, so the SITL processes (camera stream, mock autopilot) stamp on it too.

:class:`ClockMapper` maps the autopilot's own timestamps (µs since its boot) onto this clock, from message
arrival alone. It estimates the autopilot clock's **offset and rate**: a lockstep simulator's clock runs at its
real-time factor (Gazebo's is rarely exactly 1; one simulation measured 2.0-2.7 % slow), and a real flight
controller's crystal is off by tens of ppm. See the class docstring for the method.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass

from companion.errors import ValidationError

logger = logging.getLogger(__name__)


def monotonic_usec() -> int:
    """``time.monotonic_ns() // 1000``."""
    return time.monotonic_ns() // 1000


@dataclass(frozen=True)
class ClockFit:
    """The lower envelope of ``arrival - remote`` against ``remote``: ``offset(remote) = offset_usec +
    slope * (remote - remote_usec)`` (µs), i.e. companion time = remote time + offset + link delay.

    ``rate`` is the autopilot clock's rate measured in companion seconds: 0.975 for a simulator running 2.5 %
    slower than the wall clock (``rate = 1 / (1 + slope)``).
    """

    remote_usec: int
    offset_usec: float
    slope: float
    span_usec: int
    points: int

    @property
    def rate(self) -> float:
        return 1.0 / (1.0 + self.slope)

    def offset_at(self, remote_usec: int) -> float:
        return self.offset_usec + self.slope * (remote_usec - self.remote_usec)


def lower_envelope_fit(xs: list[int], ys: list[float]) -> tuple[float, float]:
    """``(a, b)`` of the line ``y = a + b x`` that lies on or below every point and is highest at the points'
    mean x: the linear programme ``max sum(a + b x_i) s.t. a + b x_i <= y_i`` of Moon, Skelly and Towsley
    ("Estimation and removal of clock skew from network delay measurements", INFOCOM 1999). Its solution is
    the edge of the lower convex hull above the mean x. ``xs`` must be strictly increasing.

    One-way delays only ever add to ``arrival - remote``, so this envelope is the minimum-delay line: the
    queueing and scheduling jitter above it does not bias it (a least-squares fit would carry the mean delay).
    """
    n = len(xs)
    if n == 0:
        raise ValidationError("lower_envelope_fit needs at least one point")
    if n == 1:
        return float(ys[0]), 0.0
    hull: list[tuple[int, float]] = []  # Andrew's monotone chain, lower half
    for p in zip(xs, ys, strict=True):
        while len(hull) >= 2:
            (x1, y1), (x2, y2) = hull[-2], hull[-1]
            # drop hull[-1] if it lies on or above the chord hull[-2] -> p
            if (y2 - y1) * (p[0] - x1) >= (p[1] - y1) * (x2 - x1):
                hull.pop()
            else:
                break
        hull.append(p)
    xbar = sum(xs) / n
    for (x1, y1), (x2, y2) in zip(hull, hull[1:], strict=False):
        if x2 >= xbar:
            b = (y2 - y1) / (x2 - x1)
            return y1 - b * x1, b
    (x1, y1), (x2, y2) = hull[-2], hull[-1]  # unreachable for finite input; keeps the types total
    b = (y2 - y1) / (x2 - x1)
    return y1 - b * x1, b


class ClockMapper:
    """Maps autopilot timestamps (µs since its boot) onto the companion's monotonic clock (µs).

    Every sample gives one point ``(remote, arrival - remote)``; delays only add to the second value, so the
    autopilot clock's offset *and rate* are the lower envelope of those points. The mapper keeps the least
    delayed point of each ``bucket_usec`` of remote time over the last ``window_usec`` of arrivals, fits the
    envelope's line (:func:`lower_envelope_fit`) each time a bucket closes, and maps

        ``mapped = remote + offset(remote) - latency_usec``, capped at ``arrival - latency_usec``

    (a sample cannot have been taken after it arrived). While the points span less than ``min_rate_span_usec``
    (0.3 s) the rate is taken as 1 (the minimum offset, as a plain sliding-window minimum). With a rate off by
    ``e`` a window minimum is wrong by up to ``e * window`` (250 ms at 2.5 % over 10 s); the line's error is
    the delay jitter of its supporting points.

    The mapping is continuous: from one sample to the next it moves against the autopilot's own time by at most
    ``MAX_SLEW`` of the interval plus 2 ms, so a new line (the first fitted rate, a rate re-fitted after a
    burst of delayed samples) is taken over a few samples instead of as a step: the app's telemetry gate
    refuses a stamp that moves more than 50 ms against the autopilot's (``max_stamp_step_s``), and with a
    1 s rate-1 phase at 0.95x the first fit moved it 53 ms (a live flight stopped its estimates for it).

    Resets (as PX4's ``Timesync`` does when its samples deviate, ``MAX_CONSECUTIVE_HIGH_DEVIATION`` = 5
    beyond ``MAX_DEVIATION_SAMPLE`` = 100 ms):

    - the autopilot clock jumping back by more than a second (a reboot);
    - ``step_samples`` consecutive samples arriving more than ``step_usec`` *before* the line allows (the
      autopilot's clock stepped forward): the new clock is learnt afresh. A single such sample is kept out of
      the fit (and mapped to its arrival). Samples arriving late are only delayed, never a reason to reset: a
      stalled callback thread on a loaded computer delivers bursts hundreds of ms late, and their times are
      still mapped by the line (a backward step of the clock shows the same way and is handled by the
      window: the old points leave it).

    ``rate`` and ``offset_usec`` report the estimate; it is logged when first fitted and when the rate moves by
    more than 0.1 %. Not thread-safe: use one instance per stream, fed from one thread.
    """

    #: the fitted rate is kept within [1/1.25, 1/0.8]; beyond that no simulator or crystal runs
    MAX_ABS_SLOPE = 0.2
    #: how fast the mapping may move against the autopilot's clock (a fraction of the time between samples)
    MAX_SLEW = 0.25

    def __init__(
        self,
        latency_usec: int = 0,
        window_usec: int = 10_000_000,
        *,
        bucket_usec: int = 100_000,
        min_rate_span_usec: int = 300_000,
        step_usec: int = 100_000,
        step_samples: int = 5,
        name: str = "autopilot",
    ) -> None:
        if latency_usec < 0 or window_usec <= 0:
            raise ValidationError("ClockMapper latency_usec must be >= 0 and window_usec > 0")
        if bucket_usec <= 0 or min_rate_span_usec < 0 or step_usec <= 0 or step_samples < 1:
            raise ValidationError("ClockMapper bucket_usec, step_usec, step_samples must be > 0")
        self.latency_usec = int(latency_usec)
        self.window_usec = int(window_usec)
        self.bucket_usec = int(bucket_usec)
        self.min_rate_span_usec = int(min_rate_span_usec)
        self.step_usec = int(step_usec)
        self.step_samples = int(step_samples)
        self.name = name
        self.resets = 0
        #: samples kept out of the fit (more than step_usec off the line)
        self.outliers = 0
        self._reset_state()
        self._last_remote: int | None = None

    def _reset_state(self) -> None:
        # closed buckets: (bucket index, remote, offset, arrival), remote increasing
        self._points: deque[tuple[int, int, int, int]] = deque()
        self._open: tuple[int, int, int, int] | None = None  # the current bucket's least-delayed sample
        self._fit: ClockFit | None = None
        self._min_offset: int | None = None  # before the first fit
        self._deviant = 0
        self._logged_rate: float | None = None
        self._last_out: tuple[int, int] | None = None  # (remote, mapped) of the last sample mapped on the line

    def reset(self) -> None:
        """Forget the estimate (the next sample starts a new one)."""
        self._reset_state()
        self.resets += 1

    # ---- estimate ------------------------------------------------------------------------------
    def _refit(self, arrival: int) -> None:
        while self._points and self._points[0][3] < arrival - self.window_usec:
            self._points.popleft()
        pts = list(self._points)
        if self._open is not None:
            pts.append(self._open)
        if not pts:
            self._fit = None
            return
        ref = pts[-1][1]
        xs = [p[1] - ref for p in pts]
        ys = [float(p[2]) for p in pts]
        span = xs[-1] - xs[0]
        if span < self.min_rate_span_usec:
            a, b = min(ys), 0.0
        else:
            a, b = lower_envelope_fit(xs, ys)
            if abs(b) > self.MAX_ABS_SLOPE:
                b = math.copysign(self.MAX_ABS_SLOPE, b)
                a = min(y - b * x for x, y in zip(xs, ys, strict=True))
        self._fit = ClockFit(ref, a, b, span, len(pts))
        if span >= self.min_rate_span_usec and (
            self._logged_rate is None or abs(self._fit.rate - self._logged_rate) > 1e-3
        ):
            self._logged_rate = self._fit.rate
            logger.info("%s clock: runs at %.4f x the companion's clock, offset %+.1f ms (fit over %.1f s)",
                        self.name, self._fit.rate, a / 1000.0, span / 1e6)

    def map(self, autopilot_usec: int, arrival_usec: int) -> int:
        remote = int(autopilot_usec)
        arrival = int(arrival_usec)
        if self._last_remote is not None and remote < self._last_remote - 1_000_000:
            logger.info("%s clock jumped back by %d us: reboot? resetting clock mapping", self.name,
                        self._last_remote - remote)
            self.reset()
        self._last_remote = remote
        offset = arrival - remote
        fit = self._fit
        if fit is not None:
            dev = offset - fit.offset_at(remote)
            if dev < -self.step_usec:  # arrived before the mapping allows: not a delay
                self._deviant += 1
                if self._deviant >= self.step_samples:
                    logger.warning("%s clock: %d samples in a row %.0f ms off the mapping: clock step? "
                                   "resetting clock mapping", self.name, self._deviant, dev / 1000.0)
                    self.reset()
                    fit = None
                else:
                    self.outliers += 1
                    return min(arrival, remote + int(round(fit.offset_at(remote)))) - self.latency_usec
            else:
                self._deviant = 0
        bucket = remote // self.bucket_usec
        if self._open is None or bucket != self._open[0]:
            if self._open is not None and bucket > self._open[0]:
                self._points.append(self._open)
                self._open = (bucket, remote, offset, arrival)
                self._refit(arrival)
            else:  # first sample, or the clock went back a little: start the bucket over
                self._open = (bucket, remote, offset, arrival)
                if self._points and remote <= self._points[-1][1]:
                    self._points.clear()
                self._refit(arrival)
        elif offset < self._open[2]:
            self._open = (bucket, remote, offset, arrival)
            if self._fit is None or self._fit.points <= 1:
                self._refit(arrival)
        fit = self._fit
        assert fit is not None
        mapped = remote + int(round(fit.offset_at(remote)))
        last = self._last_out
        if last is not None and remote > last[0]:  # continuous: see MAX_SLEW
            pred = last[1] + (remote - last[0])
            room = int(self.MAX_SLEW * (remote - last[0])) + 2000
            mapped = min(max(mapped, pred - room), pred + room)
        mapped = min(arrival, mapped)
        self._last_out = (remote, mapped)
        return mapped - self.latency_usec

    def to_remote(self, companion_usec: int) -> int | None:
        """The inverse of :meth:`map`: the autopilot clock's reading (µs since its boot) at ``companion_usec``
        on our clock, by the fitted offset *and rate*; None before the first sample.

        This is how the link stamps what it sends the autopilot (issue 25): it answers the autopilot's TIMESYNC
        requests with ``to_remote(now)`` and stamps each estimate ``to_remote(capture time)``. The autopilot's
        TIMESYNC filter (PX4's ``Timesync``) then sees a clock that runs at its own rate, so its offset is a
        constant near 0 and ``sync_stamp`` maps the estimate onto the capture time within the mapping's jitter;
        the assumed ``latency_usec`` cancels (it biases both the answers and the stamps alike). MAVSDK's own
        TIMESYNC shifts an offset only, every 5 s: at a 5 % rate difference the stamps it makes drift 250 ms
        between its exchanges.
        """
        fit = self._fit
        if fit is None:
            return None
        # companion = remote + offset_usec + slope * (remote - ref) - latency, solved for remote
        local = float(companion_usec) + self.latency_usec
        return int(round((local - fit.offset_usec + fit.slope * fit.remote_usec) / (1.0 + fit.slope)))

    # ---- report --------------------------------------------------------------------------------
    @property
    def fit(self) -> ClockFit | None:
        """The current line, or None before the first sample (and after a reset)."""
        return self._fit

    @property
    def offset_usec(self) -> int | None:
        """``companion_clock - autopilot_clock`` at the newest sample (before the latency), or None."""
        if self._fit is None or self._last_remote is None:
            return None
        return int(round(self._fit.offset_at(self._last_remote)))

    @property
    def rate_fitted(self) -> bool:
        """Whether the current line's points span ``min_rate_span_usec`` (its rate measured, not assumed 1)."""
        return self._fit is not None and self._fit.span_usec >= self.min_rate_span_usec

    @property
    def rate(self) -> float | None:
        """The autopilot clock's rate in companion seconds per second (1.0 until the points span
        ``min_rate_span_usec``), or None before the first sample."""
        return None if self._fit is None else self._fit.rate
