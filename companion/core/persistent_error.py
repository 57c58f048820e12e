"""The persistent (unmodelled) error of the image corrections, estimated in flight from the innovations.

The correction filter (:mod:`companion.core.correction_filter`) takes each keyframe's correction with the graph's
marginal covariance ``R_k``. That covariance treats the network's heatmap samples and the keyframes as independent
measurements, so it misses what they share: the network's consistent offsets and the directions the images fix
weakly. This module estimates the size of that extra error, per group (position, per axis; roll and pitch; yaw),
from nothing but what the flight itself sees: how far apart the accepted keyframes' corrections are, against what
their declared covariances and the filter's drift model allow.

**Method: covariance matching** (innovation-based adaptive estimation): R. K. Mehra, "On the identification of
variances and adaptive Kalman filtering", IEEE Trans. Automatic Control 15(2), 1970; K. A. Myers and B. D. Tapley,
"Adaptive sequential estimation with unknown noise statistics", IEEE Trans. Automatic Control 21(4), 1976;
A. H. Mohamed and K. P. Schwarz, "Adaptive Kalman filtering for INS/GPS", Journal of Geodesy 73, 1999 (the
windowed form used here). Two accepted keyframes ``k`` and ``j``, ``dt`` apart, measure the same slowly changing
offset, each with its declared covariance and an undeclared error ``Rp``: their difference ``d = z_k - z_j`` has
``E[d d^T] = R_k + R_j + D(dt) + 2 Rp``, ``D(dt)`` the filter's own model of how much the true offset changes over
``dt`` (random walk and Gauss-Markov wander). So, over the pairs ``i`` of a window,

    Rp_hat = max(0, mean_i(d_i d_i^T - R_k - R_j - D(dt_i))) / 2

taken per group (the mean of the group's diagonal: one sigma for the three position axes, one for roll and pitch,
one for yaw), then held between a floor and a ceiling (:class:`PersistentErrorConfig`). Each keyframe is paired with
the latest one at least ``lag_s`` older (``lag_s = 0``: the previous one, the classic innovation form), and no pair
spans a restart of the correction.

**What it cannot see.** An error that changes more slowly than the window (a bias of the network that stays for
the whole flight, or that changes only with the view) is in every keyframe of the window alike, and cancels in
the innovations. It is invisible to any estimate made from the corrections alone: the telemetry's own error drifts
over the same time scales and the images are the only reference. The floor is there for it, below which the
estimate never goes. On the SITL flights of ``results/nees.md`` the image error is strongly correlated (0.9-0.98
from one keyframe to the next, still ~0.5 after 6 s), so this is not a corner case: on benign and realistic flights
the floor carries the error; on ``harsh`` ones, keyframes 6 s apart disagree beyond the marginals and the drift
model, and the estimate rises above the floor there.

A keyframe whose position is the telemetry's (the graph's RTK pass-through, ``image_position_floor_m``: the
correction's position offset is then exactly zero) measures no image position error: it is left out of the
position group, and its published position sigma is the receiver's (in ``R_k``), with the graph's check.

Pure maths: no I/O, no clock; time comes in with every call.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from companion.core.frames import FloatArray, so3_exp, so3_log
from companion.errors import ValidationError, require_finite

#: Index groups of the correction vector (x, y, z, rx, ry, rz).
GROUPS: tuple[tuple[int, ...], ...] = ((0, 1, 2), (3, 4), (5,))


@dataclass(frozen=True)
class PersistentErrorConfig:
    """Window, floors and ceilings of the adaptive estimate (1 sigma; position per axis)."""

    #: Innovations older than this (s) leave the estimate; a flight's view of the turbine changes over tens of
    #: seconds, so does the network's error.
    window_s: float = 30.0
    #: Pairs of keyframes at least this far apart (s). Next keyframes (0.27 s) share the image error almost whole
    #: (correlation 0.9-0.98 on the SITL matrix), so their difference shows nothing of it; 6 s apart the benign and
    #: realistic flights' corrections still agree within the graph's marginals and the drift model, while on
    #: ``harsh`` they do not (``results/nees.md``).
    lag_s: float = 6.0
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
        require_finite("persistent error lag_s", self.lag_s)
        if self.lag_s < 0.0:
            raise ValidationError(f"persistent error lag_s must be >= 0, got {self.lag_s}")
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
class _Keyframe:
    time_s: float
    xi: FloatArray
    var: FloatArray  # the diagonal of its declared covariance
    position_measured: bool


@dataclass(frozen=True)
class _Pair:
    time_s: float
    excess: FloatArray  # per group: mean over the group's axes of (d^2 - expected); NaN where the group is left out


def _difference(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a - b`` of two corrections (x, y, z, rx, ry, rz), the rotation on the manifold."""
    return np.concatenate([a[:3] - b[:3], so3_log(so3_exp(a[3:]) @ so3_exp(b[3:]).T)])


class PersistentErrorEstimator:
    """Windowed covariance matching of pairs of accepted keyframes ``lag_s`` apart (module doc).

    ``drift_variance(dt_s)``: the variance (6, xi order) the filter's process model gives the change of the true
    offset over ``dt_s`` (None: none)."""

    def __init__(
        self,
        config: PersistentErrorConfig | None = None,
        drift_variance: Callable[[float], FloatArray] | None = None,
    ) -> None:
        self.config = config or PersistentErrorConfig()
        self._drift = drift_variance
        self._keyframes: deque[_Keyframe] = deque()
        self._pairs: deque[_Pair] = deque()
        self._sigmas: FloatArray | None = None  # sigmas() of the current window (None: to compute)

    def clear(self) -> None:
        """Forget everything (a new graph)."""
        self._keyframes.clear()
        self._pairs.clear()
        self._sigmas = None

    def break_chain(self) -> None:
        """The correction restarted (a prior, a forced re-initialisation): no pair across this point."""
        self._keyframes.clear()

    def add(self, time_s: float, xi: np.ndarray, cov: np.ndarray, position_measured: bool = True) -> None:
        """One accepted keyframe's correction ``xi`` (6) and its declared covariance (6x6); it is paired with the
        latest accepted keyframe at least ``lag_s`` older since the chain began. ``position_measured`` False: the
        keyframe's position is the telemetry's (pass-through), left out of the position group."""
        require_finite("keyframe time_s", time_s)
        z = np.asarray(xi, dtype=np.float64).reshape(6)
        C = np.asarray(cov, dtype=np.float64).reshape(6, 6)
        require_finite("keyframe correction", z)
        require_finite("keyframe covariance", C)
        t = float(time_s)
        kf = _Keyframe(t, z, np.diag(C).copy(), position_measured)
        older = [k for k in self._keyframes if t - k.time_s >= self.config.lag_s]
        if older:
            j = older[-1]
            dt = t - j.time_s
            expected = kf.var + j.var + (self._drift(dt) if self._drift is not None else 0.0)
            d = _difference(z, j.xi)
            e = d * d - expected
            excess = np.array([float(np.mean(e[list(g)])) for g in GROUPS])
            if not (position_measured and j.position_measured):
                excess[0] = math.nan
            self._pairs.append(_Pair(t, excess))
        self._keyframes.append(kf)
        horizon = self.config.lag_s + self.config.window_s
        while self._keyframes and self._keyframes[0].time_s < t - horizon:
            self._keyframes.popleft()
        while self._pairs and self._pairs[0].time_s < t - self.config.window_s:
            self._pairs.popleft()
        self._sigmas = None

    def counts(self) -> tuple[int, int, int]:
        """Pairs in the window per group."""
        if not self._pairs:
            return 0, 0, 0
        e = np.array([p.excess for p in self._pairs])
        n = np.sum(np.isfinite(e), axis=0)
        return int(n[0]), int(n[1]), int(n[2])

    def raw_variances(self) -> FloatArray:
        """Per group, ``max(0, mean(d^2 - expected)) / 2`` over the window (NaN for a group with no pair)."""
        if not self._pairs:
            return np.full(3, math.nan)
        e = np.array([p.excess for p in self._pairs])
        out = np.full(3, math.nan)
        for g in range(3):
            col = e[:, g][np.isfinite(e[:, g])]
            if len(col):
                out[g] = max(0.0, float(col.mean())) / 2.0
        return out

    def sigmas(self) -> FloatArray:
        """Per group (position m per axis, roll/pitch rad, yaw rad): the estimate within [floor, ceiling]; the
        floor for a group with fewer than ``min_pairs`` pairs in the window. Computed once per change of the window
        (a keyframe), not per published estimate."""
        if self._sigmas is None:
            self._sigmas = self._window_sigmas()
        return self._sigmas.copy()

    def _window_sigmas(self) -> FloatArray:
        c = self.config
        lo, hi = c.floors(), c.ceilings()
        n = self.counts()
        raw = self.raw_variances()
        out = lo.copy()
        for g in range(3):
            if n[g] >= c.min_pairs and math.isfinite(raw[g]):
                out[g] = min(max(math.sqrt(raw[g]), lo[g]), hi[g])
        return out
