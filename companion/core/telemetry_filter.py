"""Smoothing the autopilot's position with its velocity before the pose graph and the publisher use it.

The local position a companion receives carries GPS white noise (0.3-0.5 m) on top of the slow drift; its
velocity is far smoother (IMU-aided). Relative motion between keyframes, and the carry-forward between
keyframes, must come from motion, not from differences of noisy positions. :class:`PositionSmoother` is a
complementary filter per axis: ``p <- p + v dt`` (trapezoidal), then ``p <- p + (dt / tau) (p_gps - p)``:
velocity at high frequency, position at low frequency. The drift (what the images correct) passes
through; white noise of sigma s sampled every T seconds is reduced to about ``s * sqrt(T / (2 tau))``.
Attitude is passed through unchanged (it is already smooth). Pure: time comes in with the samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.core.frames import FloatArray
from companion.errors import ValidationError, require_finite


@dataclass(frozen=True)
class SmootherConfig:
    """``tau_s``: crossover time constant (s); ``max_gap_s``: a longer gap re-initialises at the GPS position."""

    tau_s: float = 5.0
    max_gap_s: float = 1.0

    def __post_init__(self) -> None:
        if not (self.tau_s > 0 and self.max_gap_s > 0):
            raise ValidationError(f"smoother tau_s and max_gap_s must be positive, got {self.tau_s}, {self.max_gap_s}")


class PositionSmoother:
    """Complementary filter on NED position with NED velocity (see the module docstring)."""

    def __init__(self, config: SmootherConfig | None = None) -> None:
        self.config = config or SmootherConfig()
        self._t: int | None = None
        self._p: FloatArray | None = None
        self._v: FloatArray | None = None
        self.resets = 0

    def reset(self) -> None:
        """Forget the state: the next sample starts it again at its own position (after the autopilot's
        estimate stepped, e.g. an EKF reset, which the filter must not blend in over ``tau_s``)."""
        if self._t is not None:
            self.resets += 1
        self._t = self._p = self._v = None

    def expected_position(self, time_usec: int) -> FloatArray | None:
        """The state carried to ``time_usec`` with its last velocity (None before the first sample)."""
        if self._t is None or self._p is None or self._v is None:
            return None
        return self._p + self._v * max(0.0, (time_usec - self._t) * 1e-6)

    @property
    def position_ned_m(self) -> FloatArray | None:
        return None if self._p is None else self._p.copy()

    def update(self, time_usec: int, pos_ned_m: FloatArray, vel_ned_m_s: FloatArray) -> FloatArray:
        """Feed one sample; returns the smoothed position at ``time_usec`` (m, NED)."""
        p_in = np.asarray(pos_ned_m, dtype=np.float64).reshape(3)
        v_in = np.asarray(vel_ned_m_s, dtype=np.float64).reshape(3)
        require_finite("smoother position", p_in)
        require_finite("smoother velocity", v_in)
        if self._t is not None and time_usec < self._t:
            raise ValidationError(f"smoother time_usec went backwards: {time_usec} < {self._t}")
        if (
            self._t is None
            or self._p is None
            or self._v is None
            or (time_usec - self._t) * 1e-6 > self.config.max_gap_s
        ):
            if self._t is not None:
                self.resets += 1
            self._t, self._p, self._v = int(time_usec), p_in.copy(), v_in.copy()
            return self._p.copy()
        dt = (time_usec - self._t) * 1e-6
        p = self._p + 0.5 * (self._v + v_in) * dt
        p += min(1.0, dt / self.config.tau_s) * (p_in - p)
        self._t, self._p, self._v = int(time_usec), p, v_in.copy()
        return p.copy()
