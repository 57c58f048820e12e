"""The pose graph's solvers behind one interface: full iSAM2 (stable factor ids, a relinearisation window,
rebuild after a solver failure), GTSAM's IncrementalFixedLagSmoother, and batch Gauss-Newton (the paper's).

See :mod:`companion.core.graph` for the graph itself."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from companion.core.frames import FloatArray
from companion.core.graph.config import GraphConfig
from companion.core.graph.nacelle import NACELLE_KEY_CHAR, NACELLE_RELINEARIZE_RAD
from companion.core.graph.wiring import _KEY_CHAR
from companion.errors import ValidationError

if TYPE_CHECKING:
    import gtsam

log = logging.getLogger(__name__)


# ---- backends -------------------------------------------------------------------------------------
def _is_pose_key(key: int) -> bool:
    import gtsam

    return bool(gtsam.Symbol(int(key)).chr() == ord(_KEY_CHAR))


class _Backend:
    def update(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        timestamp: float | None,
    ) -> list[int]:
        raise NotImplementedError

    def estimate(self, key: int) -> gtsam.Pose3:
        raise NotImplementedError

    def estimates(self) -> dict[int, gtsam.Pose3]:
        """The keyframes' poses (not the other states)."""
        raise NotImplementedError

    def vector(self, key: int) -> FloatArray:
        """The estimate of a vector state (the nacelle yaw)."""
        raise NotImplementedError

    def marginal(self, key: int) -> FloatArray:
        raise NotImplementedError

    def iterate(self) -> None:
        """One more relinearise-and-solve step (no new factors)."""
        raise NotImplementedError

    def holds(self, key: int) -> bool:
        """Whether ``key`` is still a variable (a fixed-lag smoother marginalises old ones)."""
        return True

    def rebuild(self, values: gtsam.Values, exclude: list[int]) -> None:
        """Recover from a solver failure: re-solve without the ``exclude`` factors, from ``values``."""
        raise ValidationError("the fixed-lag smoother cannot recover from a failed solve (use full iSAM2)")


def _isam2_params(config: GraphConfig) -> gtsam.ISAM2Params:
    import gtsam

    p = gtsam.ISAM2Params()
    thr = gtsam.ISAM2ThresholdMap()
    thr.insert((_KEY_CHAR, np.array([config.relinearize_threshold_rad] * 3 + [config.relinearize_threshold_m] * 3)))
    thr.insert((NACELLE_KEY_CHAR, np.array([NACELLE_RELINEARIZE_RAD])))  # every variable's letter needs one
    p.setRelinearizeThreshold(thr)
    p.relinearizeSkip = config.relinearize_skip
    p.findUnusedFactorSlots = False  # keep factor indices stable (they identify image factors to replace)
    # Check only the cliques whose solution changed for relinearisation, not every variable: O(changed), not
    # O(flight length), per update.
    p.enablePartialRelinearizationCheck = True
    return p


class _SolverFailureError(Exception):
    """A backend update threw (e.g. GTSAM's IndeterminateLinearSystemException) while adding ``new_ids``."""

    def __init__(self, message: str, new_ids: list[int]) -> None:
        super().__init__(message)
        self.new_ids = new_ids


class _Isam2Backend(_Backend):
    """iSAM2 with stable factor ids (its own factor indices change when it has to be rebuilt).

    With ``relinearize_window_keyframes`` set, keyframes that old keep their linearisation point
    (``noRelinKeys``): their estimates still move with the linear solution, but a late correction no longer
    relinearises (and re-eliminates) hundreds of old keyframes at once. That bounds the cost per update.
    """

    def __init__(self, config: GraphConfig) -> None:
        import gtsam

        self._params = _isam2_params(config)
        self._set_isam(gtsam.ISAM2(self._params))
        self._window = config.relinearize_window_keyframes
        # One update-parameter object for the whole flight: its ``noRelinKeys`` (the keys outside the
        # relinearisation window) grows by push_back in place. Assigning a KeyList copies it (O(flight length)
        # per update), and a std::list's size() is O(length) in this build: count the frozen keys here.
        self._uparams = gtsam.ISAM2UpdateParams()
        self._uparams.noRelinKeys = gtsam.KeyList()
        self._frozen = self._uparams.noRelinKeys  # a reference into _uparams (pybind11 reference_internal)
        self._n_frozen = 0
        self._keys: list[int] = []  # every variable key, in insertion order
        self._store: dict[int, gtsam.NonlinearFactor] = {}  # id -> factor, every factor in the graph
        self._to_isam: dict[int, int] = {}  # id -> iSAM2 factor index
        self._next_id = 0

    def _set_isam(self, isam: gtsam.ISAM2) -> None:
        """Use ``isam``, holding a Python reference to its linearisation point.

        The image factors are ``gtsam.CustomFactor``: GTSAM calls back into Python with the Values it
        linearises at, its own ``theta_`` (every keyframe). pybind11 copies a C++ object it passes to Python
        unless a Python object already wraps that very object; ``getLinearizationPoint()`` returns such a
        wrapper (a reference, not a copy), and while it lives every callback receives it instead of a fresh
        copy of all the keyframes (0.5 ms per image-factor linearisation at 3,600 keyframes: the O(flight
        length) part of an update). Nothing else changes.
        """
        self._isam = isam
        self._theta = isam.getLinearizationPoint()

    def update(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        timestamp: float | None,
    ) -> list[int]:
        isam_remove = [self._to_isam.pop(i) for i in remove]
        for i in remove:
            del self._store[i]
        ids = list(range(self._next_id, self._next_id + factors.size()))
        self._next_id += factors.size()
        for j, i in enumerate(ids):
            self._store[i] = factors.at(j)
        # the keyframes, in order (the nacelle yaw, seen by all of them, keeps being relinearised)
        self._keys.extend(int(k) for k in values.keys() if _is_pose_key(k))  # noqa: SIM118 (gtsam.Values)
        if self._window is not None:
            while self._n_frozen < len(self._keys) - self._window:
                self._frozen.push_back(self._keys[self._n_frozen])
                self._n_frozen += 1
        try:
            if self._n_frozen:
                self._uparams.removeFactorIndices = isam_remove
                res = self._isam.update(factors, values, self._uparams)
            else:
                res = self._isam.update(factors, values, isam_remove)
        except RuntimeError as exc:
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
            raise _SolverFailureError(msg, ids) from exc
        for i, idx in zip(ids, res.getNewFactorsIndices(), strict=True):
            self._to_isam[i] = int(idx)
        return ids

    def rebuild(self, values: gtsam.Values, exclude: list[int]) -> None:
        """A fresh iSAM2 over every stored factor but ``exclude``, initialised at ``values``."""
        import gtsam

        for i in exclude:
            self._store.pop(i, None)
        ids = sorted(self._store)
        graph = gtsam.NonlinearFactorGraph()
        for i in ids:
            graph.add(self._store[i])
        self._set_isam(gtsam.ISAM2(self._params))
        try:
            res = self._isam.update(graph, values)
        except RuntimeError:
            # Cholesky refuses a nearly indeterminate system (a long run of keyframes without image factors
            # under loose rotation odometry leaves directions with ~1e-11 relative information); QR solves it.
            log.warning("pose graph rebuild: Cholesky failed; solving with QR from now on")
            self._params.setFactorization("QR")
            self._set_isam(gtsam.ISAM2(self._params))
            try:
                res = self._isam.update(graph, values)
            except RuntimeError as exc:
                msg = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
                raise ValidationError(
                    f"pose graph solve failed even after dropping the offending factors: {msg}"
                ) from exc
        self._to_isam = {i: int(idx) for i, idx in zip(ids, res.getNewFactorsIndices(), strict=True)}

    def estimate(self, key: int) -> gtsam.Pose3:
        return self._isam.calculateEstimatePose3(key)

    def estimates(self) -> dict[int, gtsam.Pose3]:
        v = self._isam.calculateEstimate()
        return {int(k): v.atPose3(k) for k in v.keys() if _is_pose_key(k)}  # noqa: SIM118 (gtsam.Values)

    def vector(self, key: int) -> FloatArray:
        return np.asarray(self._isam.calculateEstimateVector(key), dtype=np.float64).reshape(-1)

    def marginal(self, key: int) -> FloatArray:
        return np.asarray(self._isam.marginalCovariance(key))

    def iterate(self) -> None:
        import gtsam

        self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [])


class _FixedLagBackend(_Backend):
    def __init__(self, config: GraphConfig) -> None:
        import gtsam

        # Timestamps are keyframe indices (window in keyframes) or seconds. The smoother keeps keys whose
        # timestamp is within ``lag`` of the newest; a window of N keyframes is a lag of N - 1 index steps.
        lag = (
            float(config.fixed_lag_keyframes - 1)
            if config.fixed_lag_keyframes is not None
            else float(config.fixed_lag_s or 0.0)
        )
        self._smoother = gtsam.IncrementalFixedLagSmoother(lag, _isam2_params(config))
        # See _Isam2Backend._set_isam: image-factor callbacks then get this object, not a copy of the window.
        self._theta = self._smoother.getLinearizationPoint()
        #: The global states (the nacelle yaw: every keyframe's image factor sees it, its error is the same for
        #: the whole flight). Each update stamps them with the newest keyframe's time again (GTSAM's
        #: FixedLagSmoother moves a key given again in ``timestamps`` to its new time), so they never fall out
        #: of the window: they are never marginalised and keep all the information the flight gave them, the
        #: old keyframes' included (their marginal, a factor on the state and the window's oldest keyframes).
        self._global: list[int] = []

    def update(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        timestamp: float | None,
    ) -> list[int]:
        keys = [int(k) for k in values.keys()]  # noqa: SIM118 (gtsam.Values)
        self._global.extend(k for k in keys if not _is_pose_key(k))
        stamps = {k: float(timestamp) for k in (*keys, *self._global)} if timestamp is not None else {}
        try:
            self._smoother.update(factors, values, stamps, remove)
        except RuntimeError as exc:
            raise _SolverFailureError(str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc), []) from exc
        return [int(i) for i in self._smoother.getISAM2Result().getNewFactorsIndices()]

    def estimate(self, key: int) -> gtsam.Pose3:
        return self._smoother.calculateEstimatePose3(key)

    def holds(self, key: int) -> bool:
        return bool(self._theta.exists(key))

    def vector(self, key: int) -> FloatArray:
        return np.asarray(self._smoother.calculateEstimateVector(key), dtype=np.float64).reshape(-1)

    def estimates(self) -> dict[int, gtsam.Pose3]:
        v = self._smoother.calculateEstimate()
        return {int(k): v.atPose3(k) for k in v.keys() if _is_pose_key(k)}  # noqa: SIM118 (gtsam.Values)

    def marginal(self, key: int) -> FloatArray:
        return np.asarray(self._smoother.marginalCovariance(key))

    def iterate(self) -> None:
        import gtsam

        self._smoother.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, [])


class _BatchBackend(_Backend):
    def __init__(self, config: GraphConfig) -> None:
        import gtsam

        self._graph = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._params = gtsam.GaussNewtonParams()
        self._params.setMaxIterations(config.batch_max_iterations)
        self._params.setRelativeErrorTol(config.batch_relative_error_tol)
        self._params.setAbsoluteErrorTol(1e-12)

    def update(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        timestamp: float | None,
    ) -> list[int]:
        for i in remove:
            self._graph.remove(i)
        start = self._graph.size()
        self._graph.push_back(factors)
        self._values.insert(values)
        ids = list(range(start, start + factors.size()))
        try:
            self.iterate()
        except RuntimeError as exc:
            raise _SolverFailureError(str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc), ids) from exc
        return ids

    def rebuild(self, values: gtsam.Values, exclude: list[int]) -> None:
        for i in exclude:
            self._graph.remove(i)
        self._values = values
        try:
            self.iterate()
        except RuntimeError as exc:
            raise ValidationError(f"pose graph solve failed even after dropping the offending factors: {exc}") from exc

    def iterate(self) -> None:
        import gtsam

        self._values = gtsam.GaussNewtonOptimizer(self._graph, self._values, self._params).optimize()

    def estimate(self, key: int) -> gtsam.Pose3:
        return self._values.atPose3(key)

    def estimates(self) -> dict[int, gtsam.Pose3]:
        return {int(k): self._values.atPose3(k) for k in self._values.keys() if _is_pose_key(k)}  # noqa: SIM118

    def vector(self, key: int) -> FloatArray:
        return np.asarray(self._values.atVector(key), dtype=np.float64).reshape(-1)

    def marginal(self, key: int) -> FloatArray:
        import gtsam

        return np.asarray(gtsam.Marginals(self._graph, self._values).marginalCovariance(key))
