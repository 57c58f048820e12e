"""The persistent (unmodelled) error of the image corrections, estimated in flight from the innovations.

The correction filter (:mod:`companion.core.correction_filter`) takes each keyframe's correction with the graph's
marginal covariance ``R_k``. That covariance treats the network's heatmap samples and the keyframes as independent
measurements, so it misses what they share: the network's consistent offsets and the directions the images fix
weakly. This module estimates the size of that extra error, per group (position, per axis; roll and pitch; yaw),
from nothing but what the flight itself sees: the innovations of accepted keyframes against the filter's
prediction.

**Method: covariance matching** (innovation-based adaptive estimation): R. K. Mehra, "On the identification of
variances and adaptive Kalman filtering", IEEE Trans. Automatic Control 15(2), 1970; K. A. Myers and B. D. Tapley,
"Adaptive sequential estimation with unknown noise statistics", IEEE Trans. Automatic Control 21(4), 1976;
A. H. Mohamed and K. P. Schwarz, "Adaptive Kalman filtering for INS/GPS", Journal of Geodesy 73, 1999 (the
windowed form used here). With a true measurement noise ``R_k + Rp`` (``Rp`` unmodelled), the innovation
``y_k = z_k - x_k|k-1`` has ``E[y y^T] = S_k + c Rp`` where ``S_k = P_k|k-1 + R_k`` is the filter's own innovation
covariance and ``c`` counts the measurements that carry ``Rp`` into ``y``: 2 when the filter adopts each accepted
keyframe (``fuse_keyframes = false``: the prediction is the previous keyframe, carried), 1 when it fuses them
(the prediction then averages many). So, over the pairs ``i`` of a window,

    Rp_hat = max(0, mean_i(y_i y_i^T - S_i)) / c

taken per group (the mean of the group's diagonal: one sigma for the three position axes, one for roll and pitch,
one for yaw), then held between a floor and a ceiling (:class:`PersistentErrorConfig`).

**What it cannot see.** An error that changes more slowly than the window (a bias of the network that stays for
the whole flight, or that changes only with the view) is in every keyframe of the window alike, and cancels in
the innovations. It is invisible to any estimate made from the corrections alone: the telemetry's own error drifts
over the same time scales and the images are the only reference. The floor is there for it, below which the
estimate never goes. On the SITL flights of ``results/nees.md`` the image error is strongly correlated (0.9-0.98
from one keyframe to the next, still ~0.5 after 6 s), so this is not a corner case: there the floor carries the
error and the estimate adds only a fast part above it, where there is one (re-locks, views the network reads
inconsistently).

A keyframe whose position is the telemetry's (the graph's RTK pass-through, ``image_position_floor_m``: the
correction's position offset is then exactly zero) measures no image position error: it is left out of the
position group, and its published position sigma is the receiver's (in ``R_k``), with the graph's check.

Pure maths: no I/O, no clock; time comes in with every call.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from companion.core.frames import FloatArray
from companion.errors import ValidationError, require_finite

#: Index groups of the correction vector (x, y, z, rx, ry, rz).
GROUPS: tuple[tuple[int, ...], ...] = ((0, 1, 2), (3, 4), (5,))


@dataclass(frozen=True)
class PersistentErrorConfig:
    """Window, floors and ceilings of the adaptive estimate (1 sigma; position per axis)."""

    #: Innovations older than this (s) leave the estimate; a flight's view of the turbine changes over tens of
    #: seconds, so does the network's error.
    window_s: float = 30.0
    #: Before this many innovation pairs in the window, the floor is sent (the estimate has nothing to add yet).
    min_pairs: int = 10
    #: Floors: the part of the image error the innovations cannot show (module doc), a property of the network and
    #: the camera, not of a flight. On the SITL matrix with the shipped CNN v4 (``results/nees.md``) the keyframes'
    #: position error is 0.2-0.45 m per axis and 0.9-0.98 correlated from one keyframe to the next, the innovations'
    #: spread below the graph's own marginals, so the estimate stays at its floor; lower floors (0.4 m / 0.4 deg)
    #: bring benign and realistic flights closer to honest but put more estimates beyond 3 sigma on ``harsh``
    #: (hard_drift: 660 -> 977), where the estimator is wrong for long stretches without the innovations showing
    #: it. So the floors are the figures measured with v1 on nine flights (the ``persistent_sigma_*`` defaults):
    #: 0.6 m per axis, 0.18 deg roll/pitch, 0.6 deg yaw.
    floor_position_m: float = 0.6
    floor_roll_pitch_deg: float = 0.18
    floor_yaw_deg: float = 0.6
    #: Ceilings: beyond these the keyframes disagree with each other so much that the images are not the issue
    #: (the telemetry jumped, or a wrong lock): the gate and health deal with that, not the sigma. Below health's
    #: ``max_carried_sigma_*`` (1.5 m, 3 deg) so that the ceiling alone never stops the stream.
    ceiling_position_m: float = 1.2
    ceiling_roll_pitch_deg: float = 0.5
    ceiling_yaw_deg: float = 1.5

    def __post_init__(self) -> None:
        vals = [
            self.window_s,
            self.floor_position_m,
            self.floor_roll_pitch_deg,
            self.floor_yaw_deg,
            self.ceiling_position_m,
            self.ceiling_roll_pitch_deg,
            self.ceiling_yaw_deg,
        ]
        require_finite("persistent error config", vals)
        if self.window_s <= 0.0:
            raise ValidationError(f"persistent error window_s must be > 0, got {self.window_s}")
        if min(vals[1:]) < 0.0:
            raise ValidationError("persistent error floors and ceilings must be >= 0")
        for lo, hi, name in (
            (self.floor_position_m, self.ceiling_position_m, "position"),
            (self.floor_roll_pitch_deg, self.ceiling_roll_pitch_deg, "roll_pitch"),
            (self.floor_yaw_deg, self.ceiling_yaw_deg, "yaw"),
        ):
            if hi < lo:
                raise ValidationError(f"persistent error ceiling_{name} ({hi}) is below its floor ({lo})")
        if self.min_pairs < 1:
            raise ValidationError(f"persistent error min_pairs must be >= 1, got {self.min_pairs}")

    def floors(self) -> FloatArray:
        """Per group (position m, roll/pitch rad, yaw rad)."""
        return np.array(
            [self.floor_position_m, math.radians(self.floor_roll_pitch_deg), math.radians(self.floor_yaw_deg)]
        )

    def ceilings(self) -> FloatArray:
        """Per group (position m, roll/pitch rad, yaw rad)."""
        return np.array(
            [self.ceiling_position_m, math.radians(self.ceiling_roll_pitch_deg), math.radians(self.ceiling_yaw_deg)]
        )


@dataclass(frozen=True)
class _Pair:
    time_s: float
    excess: FloatArray  # per group: mean over the group's axes of (y^2 - S_ii); NaN where the group is left out


class PersistentErrorEstimator:
    """Windowed covariance matching of the innovations (module doc)."""

    def __init__(self, config: PersistentErrorConfig | None = None, measurements_per_innovation: float = 2.0):
        self.config = config or PersistentErrorConfig()
        require_finite("measurements_per_innovation", measurements_per_innovation)
        if measurements_per_innovation <= 0.0:
            raise ValidationError(f"measurements_per_innovation must be > 0, got {measurements_per_innovation}")
        self._c = float(measurements_per_innovation)
        self._pairs: deque[_Pair] = deque()

    def clear(self) -> None:
        self._pairs.clear()

    def add(self, time_s: float, innovation: np.ndarray, S: np.ndarray, position_measured: bool = True) -> None:
        """One accepted keyframe's innovation ``y`` (6, xi order) against a prediction that holds the previous
        accepted keyframe, with the filter's innovation covariance ``S`` (6x6). ``position_measured`` False: the
        keyframe's position is the telemetry's (pass-through), left out of the position group."""
        require_finite("innovation time_s", time_s)
        y = np.asarray(innovation, dtype=np.float64).reshape(6)
        S = np.asarray(S, dtype=np.float64).reshape(6, 6)
        require_finite("innovation", y)
        require_finite("innovation covariance", S)
        d = y * y - np.diag(S)
        excess = np.array([float(np.mean(d[list(g)])) for g in GROUPS])
        if not position_measured:
            excess[0] = math.nan
        self._pairs.append(_Pair(float(time_s), excess))
        self._expire(float(time_s))

    def _expire(self, now_s: float) -> None:
        w = self.config.window_s
        while self._pairs and self._pairs[0].time_s < now_s - w:
            self._pairs.popleft()

    def counts(self) -> tuple[int, int, int]:
        """Innovation pairs in the window per group."""
        if not self._pairs:
            return 0, 0, 0
        e = np.array([p.excess for p in self._pairs])
        n = np.sum(np.isfinite(e), axis=0)
        return int(n[0]), int(n[1]), int(n[2])

    def raw_variances(self) -> FloatArray:
        """Per group, ``max(0, mean(y^2 - S)) / c`` over the window (NaN for a group with no pair)."""
        if not self._pairs:
            return np.full(3, math.nan)
        e = np.array([p.excess for p in self._pairs])
        out = np.full(3, math.nan)
        for g in range(3):
            col = e[:, g][np.isfinite(e[:, g])]
            if len(col):
                out[g] = max(0.0, float(col.mean())) / self._c
        return out

    def sigmas(self) -> FloatArray:
        """Per group (position m per axis, roll/pitch rad, yaw rad): the estimate within [floor, ceiling]; the
        floor for a group with fewer than ``min_pairs`` pairs in the window."""
        c = self.config
        lo, hi = c.floors(), c.ceilings()
        n = self.counts()
        raw = self.raw_variances()
        out = lo.copy()
        for g in range(3):
            if n[g] >= c.min_pairs and math.isfinite(raw[g]):
                out[g] = min(max(math.sqrt(raw[g]), lo[g]), hi[g])
        return out
