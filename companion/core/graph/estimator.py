"""The pose-graph estimators: the keyframe step (predict, associate, gate, insert, re-associate), shared by
:class:`KeyframeEstimator` (iSAM2 or fixed lag, online) and :class:`BatchGaussNewton` (the paper's solver).

See :mod:`companion.core.graph` for the graph itself."""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.core.camera import CameraIntrinsics
from companion.core.correction_filter import apply_correction
from companion.core.factors import (
    ImageKernel,
    ImageMeasurements,
    LineResidual,
    RobustLoss,
    drift_rate_factor,
    from_gtsam_pose,
    image_factor,
    pose_prior_factor,
    pose_sigmas,
    prepare_measurements,
    relative_motion_factors,
    telemetry_gauss_markov_factor,
    tilt_factor,
    to_gtsam_pose,
)
from companion.core.frames import FloatArray, Pose
from companion.core.graph.backends import (
    _Backend,
    _BatchBackend,
    _FixedLagBackend,
    _Isam2Backend,
    _SolverFailureError,
)
from companion.core.graph.config import BodyWidths, GraphConfig, GraphSeed, KeyframeResult
from companion.core.graph.nacelle import NacelleYaw, moves_with_nacelle, nacelle_image_factor, nacelle_key
from companion.core.graph.wiring import (
    _UNCONSTRAINED,
    MeasureFn,
    _lines_not_along_search,
    fit_rms_px,
    keyframe_index,
    keyframe_key,
    px4_pose_covariance,
    relative_motion,
    single_instance_subset,
)
from companion.core.search import Correspondences
from companion.core.skeleton import LINE_CLASSES, LineClass, TurbineAppearance
from companion.errors import ValidationError

if TYPE_CHECKING:
    import gtsam

log = logging.getLogger(__name__)

#: chi2 99 % quantile, 3 DoF: the images' check of a passed-through telemetry position.
_PASS_THROUGH_CHI2 = 11.345

#: MAVLink GPS_FIX_TYPE_RTK_FIXED (GPS_RAW_INT ``fix_type`` 6): the only receiver state whose position is the
#: RTK class's few centimetres. RTK float (5) is 0.2-1 m, DGPS (4) and a 3D fix (3) 1-3 m (u-blox ZED-F9P
#: integration manual): below 6 a keyframe reports the graph's estimate, as for a standard receiver.
GPS_FIX_TYPE_RTK_FIXED = 6


def _measured_as_turned(measure: MeasureFn, nacelle: NacelleYaw) -> MeasureFn:
    """``measure`` of the turbine description as it is seen: at the pose from which the description looks as
    the turbine, its rotor turned by the nacelle yaw estimate, looks from ``T_world_body``."""

    def turned(T_world_body: Pose) -> Correspondences:
        return measure(nacelle.model_pose(T_world_body))

    return turned


# ---- the estimator ------------------------------------------------------------------------------------
class _PoseGraphEstimator:
    """Front end shared by the incremental and batch estimators (same factors, same association loop)."""

    def __init__(
        self,
        cam: CameraIntrinsics,
        T_body_cam: Pose,
        config: GraphConfig,
        backend: _Backend,
        body_widths: BodyWidths | None = None,
        seed: GraphSeed | None = None,
        nacelle_prior: tuple[float, float] | None = None,
    ) -> None:
        self.cam = cam
        self.T_body_cam = T_body_cam
        self.config = config
        #: The first keyframe's prior (None: its GPS/IMU pose with ``prior_sigma_*``).
        self.seed = seed
        #: The turbine's body sizes (default: those of the default turbine description).
        self.body_widths = body_widths if body_widths is not None else BodyWidths.of(TurbineAppearance())
        bw = self.body_widths
        by_class = {
            LineClass.TOWER: config.tower_axis_sigma_diameters * bw.tower_m,
            LineClass.TOWER_HUB: config.nacelle_axis_sigma_heights * bw.nacelle_m,
            LineClass.BLADE: config.blade_axis_sigma_chords * bw.blade_m,
        }
        #: Off-axis sigma (m) of each skeleton line (``LINES`` order) and of every point.
        self._line_body_sigma_m = np.array([by_class[c] for c in LINE_CLASSES])
        self._point_body_sigma_m = config.point_body_sigma_hub_diameters * bw.hub_m
        self._backend = backend
        self._n = 0
        self._last_time_usec: int | None = None
        self._last_gps: Pose | None = None
        #: The last step's GPS/IMU world displacement (m) and duration (s), for the drift-rate factor.
        self._last_step: tuple[FloatArray, float] | None = None
        self._last_estimate: Pose | None = None
        self._times: list[int] = []
        self._last_marginal: FloatArray | None = None
        self._online: list[Pose] = []  # each keyframe's estimate when it was added (recovery initial values)
        self._solver_failures = 0
        self._warned_no_fix = False  # the RTK pass-through without a fix type: logged once
        self._last_fix_type: int | None = GPS_FIX_TYPE_RTK_FIXED  # a drop from RTK fixed is logged once
        #: Covariance (GTSAM tangent ``[omega, v]``) of the predicted pose of the keyframe being added, set
        #: before its first ``measure()`` call: a measure function may size its search windows from it.
        self.prediction_covariance: FloatArray | None = None
        #: The local fit the innovation gate last refused while adding the current keyframe (None: none).
        self._refused_fit: Pose | None = None
        #: The nacelle yaw state (``GraphConfig.nacelle_yaw_state``; None: off, or no tower position; a fixed-lag
        #: smoother keeps it in its window, ``_FixedLagBackend``). ``nacelle_prior``: (rad, 1 sigma rad) instead
        #: of the survey's (0, ``nacelle_yaw_sigma_deg``), a previous graph's estimate carried over a restart.
        self._nacelle: NacelleYaw | None = None
        axis = self.body_widths.tower_axis_ne_m
        yaw_sigma_deg = config.nacelle_yaw_sigma_deg
        if config.nacelle_yaw_state and yaw_sigma_deg is not None and axis is not None:
            mean, sigma = nacelle_prior or (0.0, float(np.radians(yaw_sigma_deg)))
            self._nacelle = NacelleYaw((float(axis[0]), float(axis[1])), float(mean), float(sigma))
        self._nacelle_key = nacelle_key() if self._nacelle is not None else 0

    @property
    def n_keyframes(self) -> int:
        return self._n

    @property
    def nacelle_yaw(self) -> tuple[float, float] | None:
        """The nacelle yaw state (rad, 1 sigma rad: the rotor's turn from the turbine description's), None
        without one (:mod:`companion.core.graph.nacelle`)."""
        n = self._nacelle
        return None if n is None else (n.estimate_rad, n.sigma_rad)

    def model_pose(self, T_world_body: Pose) -> Pose:
        """Where a body at ``T_world_body`` sees the turbine description as it sees the turbine, its rotor turned
        by the estimated nacelle yaw (:func:`companion.core.graph.nacelle.model_pose`; the pose itself without
        that state): what the description is projected at, for priors and residuals."""
        return T_world_body if self._nacelle is None else self._nacelle.model_pose(T_world_body)

    def _refresh_nacelle(self, sigma: bool = False) -> None:
        n = self._nacelle
        if n is None or not n.inserted:
            return
        n.estimate_rad = float(self._backend.vector(self._nacelle_key)[0])
        if sigma:
            n.sigma_rad = float(np.sqrt(max(float(self._backend.marginal(self._nacelle_key).reshape(-1)[0]), 0.0)))

    def _as_seen(self, meas: ImageMeasurements) -> ImageMeasurements:
        """``meas`` with its landmarks where the turbine is (the nacelle yaw estimate applied)."""
        return meas if self._nacelle is None else self._nacelle.rotated(meas)

    # ---- measurements ---------------------------------------------------------------------------
    def measurements(
        self, corr: Correspondences, T_world_body: Pose | None = None, sigma_floor_px: float | None = None
    ) -> ImageMeasurements:
        """Validate, filter and weight one keyframe's correspondences (raises ValidationError on NaN/inf or
        bad shapes). Line samples flagged ``line_ambiguous`` get ``ambiguous_line_sigma_px``. ``T_world_body``:
        the pose they were associated at, for the depths of the body-width sigmas (None: no body-width term);
        ``sigma_floor_px``: the least sigma of any of them (None: none)."""
        if not isinstance(corr, Correspondences):
            raise ValidationError(f"measure() must return Correspondences, got {type(corr).__name__}")
        li = np.asarray(corr.line_index).reshape(-1)
        ul = np.asarray(corr.line_uv_px, dtype=np.float64).reshape(-1, 2)
        nl = np.asarray(corr.line_normal_px, dtype=np.float64).reshape(-1, 2)
        if len(li) != len(ul):
            raise ValidationError(f"correspondences: {len(li)} line indices but {len(ul)} line pixels")
        meas = prepare_measurements(
            self.cam,
            self.T_body_cam,
            corr.point_world_ned_m,
            corr.point_uv_px,
            corr.line_world_ned_m,
            ul,
            nl,
            self.config.point_sigma_px,
            self.config.line_sigma_px,
            self.config.line_residual,
            self.config.min_depth_m,
        )
        amb_sigma = self.config.ambiguous_line_sigma_px
        if amb_sigma is not None and corr.line_ambiguous is not None:
            ambiguous = np.asarray(corr.line_ambiguous, dtype=bool).reshape(-1)
            if len(ambiguous) != len(li):
                raise ValidationError(f"correspondences: {len(li)} line indices but {len(ambiguous)} ambiguity flags")
            sigma = meas.sigma_px.copy()
            sigma[meas.n_points :][ambiguous] = amb_sigma
            meas = replace(meas, sigma_px=sigma)
        if T_world_body is not None:
            meas = self._add_body_sigma(meas, li, T_world_body)
        keep_line = _lines_not_along_search(li, ul, nl, self.config.min_line_search_angle_deg)
        if not keep_line.all():
            keep = np.concatenate([np.ones(meas.n_points, dtype=bool), keep_line])
            meas = meas.subset(keep)
            li = li[keep_line]
        n_eff = self.config.line_effective_samples
        if n_eff is not None and len(li):
            _, inverse, counts = np.unique(li, return_inverse=True, return_counts=True)
            scale = np.sqrt(np.maximum(1.0, counts[inverse] / n_eff))
            sigma = meas.sigma_px.copy()
            sigma[meas.n_points :] *= scale
            meas = replace(meas, sigma_px=sigma)
        if sigma_floor_px is not None:
            meas = replace(meas, sigma_px=np.maximum(meas.sigma_px, sigma_floor_px))
        return meas

    def _add_body_sigma(
        self, meas: ImageMeasurements, line_index: NDArray[np.integer], T_world_body: Pose
    ) -> ImageMeasurements:
        """Add each body's off-axis uncertainty (metres, at the correspondence's depth) to its pixel sigma."""
        cfg = self.config
        body_m = np.concatenate(
            [np.full(meas.n_points, self._point_body_sigma_m), self._line_body_sigma_m[line_index]]
        )
        axis = self.body_widths.tower_axis_ne_m
        if self._nacelle is None and cfg.nacelle_yaw_sigma_deg is not None and axis is not None:
            # Without the nacelle yaw state (which holds this error once for all keyframes): the rotor turns
            # with the nacelle about the tower's axis, so a sample r metres from it is r * sigma off.
            r = np.hypot(meas.world_ned_m[:, 0] - axis[0], meas.world_ned_m[:, 1] - axis[1])
            body_m = np.hypot(body_m, r * np.radians(cfg.nacelle_yaw_sigma_deg))
        if not np.any(body_m > 0.0):
            return meas
        T_cam_world = (T_world_body @ self.T_body_cam).inverse()
        z = T_cam_world.apply(meas.world_ned_m)[:, 2]
        f = 0.5 * (self.cam.fx_px + self.cam.fy_px)
        extra = f * body_m / np.maximum(z, cfg.min_depth_m)
        return replace(meas, sigma_px=np.sqrt(meas.sigma_px**2 + extra**2))

    def _image_graph(self, key: int, meas: ImageMeasurements) -> gtsam.NonlinearFactorGraph:
        import gtsam

        g = gtsam.NonlinearFactorGraph()
        if meas.n >= self.config.min_correspondences:
            n, loss, k = self._nacelle, self.config.robust_loss, self.config.robust_threshold
            if n is not None and moves_with_nacelle(meas, n.axis_ne_m):
                g.add(nacelle_image_factor(key, self._nacelle_key, meas, n.axis_ne_m, loss, k))
            else:
                g.add(image_factor(key, self._as_seen(meas), loss, k))
        return g

    def image_condition(self, meas: ImageMeasurements, T_world_body: Pose) -> float:
        """Condition number of what the image observes of the pose (inf when it cannot fix all 6 DoF).

        The information ``J^T J`` of the correspondences with every line measured along its normal only (all a
        line match observes, whatever the residual mode), no robust weights, rotation scaled by the median
        depth of the points (so that rotation and translation are both in metres at the structure).
        """
        if meas.n < 3:
            return float("inf")
        m = replace(meas, line_residual=LineResidual.POINT_TO_LINE)
        kern = ImageKernel(m, RobustLoss.NONE)
        _, H = kern.residual(T_world_body.R, T_world_body.t, jacobian=True)
        assert H is not None
        p_b = (meas.world_ned_m - T_world_body.t) @ T_world_body.R
        depth = float(np.median(np.linalg.norm(p_b, axis=1)))
        S = np.array([1.0 / max(depth, 1e-3)] * 3 + [1.0] * 3)
        ev = np.linalg.eigvalsh((H * S[None, :]).T @ (H * S[None, :]))
        return float("inf") if ev[0] <= ev[-1] * 1e-15 else float(ev[-1] / ev[0])

    def image_degenerate(self, meas: ImageMeasurements, T_world_body: Pose) -> bool:
        """Whether the image measurements cannot fix all 6 DoF at this pose (see the module docstring)."""
        if meas.n < self.config.min_correspondences:
            return True
        return self.image_condition(meas, T_world_body) > self.config.max_image_condition

    def _update(
        self,
        factors: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        stamp: float | None,
        image_positions: list[int],
        key: int,
        current: Pose,
    ) -> list[int | None]:
        """Backend update; on a solver failure, rebuild without this call's image factor (None in its id)."""
        try:
            return list(self._backend.update(factors, values, remove, stamp))
        except _SolverFailureError as failure:
            import gtsam

            log.warning(
                "keyframe %d: pose graph solve failed (%s); dropping its image factor and re-solving",
                keyframe_index(key),
                failure,
            )
            self._solver_failures += 1
            exclude = [failure.new_ids[j] for j in image_positions if j < len(failure.new_ids)]
            init = gtsam.Values()
            for i, pose in enumerate(self._online):
                init.insert(keyframe_key(i), to_gtsam_pose(pose))
            if self._nacelle is not None and self._nacelle.inserted:
                init.insert(self._nacelle_key, np.array([self._nacelle.estimate_rad]))
            if not init.exists(key):
                init.insert(key, to_gtsam_pose(current))
            self._backend.rebuild(init, exclude)
            return [None if j in image_positions else i for j, i in enumerate(failure.new_ids)]

    def _first_prior_sigmas(self) -> tuple[float, float]:
        """(metres, radians) of the first keyframe's prior: the seed's, or ``prior_sigma_*`` around GPS/IMU."""
        if self.seed is not None:
            return self.seed.sigma_translation_m, self.seed.sigma_rotation_rad
        return self.config.first_prior_sigma_translation_m, self.config.prior_sigma_rotation_rad

    def predicted_covariance(self, rel: Pose | None) -> FloatArray:
        """Covariance (GTSAM tangent ``[omega, v]``) of the predicted pose of the next keyframe.

        The previous keyframe's marginal carried through the GPS/IMU motion ``rel`` (adjoint) plus one
        relative- motion step; for the first keyframe, the prior (or the seed's).
        """
        cfg = self.config
        if rel is None or self._last_marginal is None:
            return np.diag(pose_sigmas(*self._first_prior_sigmas()) ** 2)
        Ad = np.asarray(to_gtsam_pose(rel.inverse()).AdjointMap())
        Q = np.diag(pose_sigmas(cfg.odom_sigma_translation_m, cfg.odom_sigma_rotation_rad) ** 2)
        return Ad @ self._last_marginal @ Ad.T + Q

    def local_fit(
        self, meas: ImageMeasurements, start: Pose, predicted: Pose, P_pred: FloatArray, iterations: int = 8
    ) -> tuple[Pose, float]:
        """This keyframe alone: Gauss-Newton on its image factor plus a prior ``N(predicted, P_pred)``.

        Returns the fitted pose and the Mahalanobis distance squared (chi2, 6 DoF) of its correction from the
        prediction. Used to gate the measurements before they enter the graph (a wrong association that would
        make the pose jump is refused) and as the keyframe's initial value (iSAM2 then starts near its
        optimum).
        """
        kern = ImageKernel(meas, self.config.robust_loss, self.config.robust_threshold)
        P_inv = np.linalg.inv(P_pred)
        P0 = to_gtsam_pose(predicted)
        X = to_gtsam_pose(start)

        def cost(P: gtsam.Pose3) -> tuple[float, FloatArray, FloatArray | None, FloatArray]:
            r, J = kern.residual(np.asarray(P.rotation().matrix()), np.asarray(P.translation()))
            xi = np.asarray(P0.localCoordinates(P))
            return float(r @ r + xi @ P_inv @ xi), r, J, xi

        c, r, J, xi = cost(X)
        for _ in range(iterations):
            assert J is not None
            try:
                d = -np.linalg.solve(J.T @ J + P_inv, J.T @ r + P_inv @ xi)
            except np.linalg.LinAlgError:
                return start, float("inf")
            if not np.all(np.isfinite(d)):
                return start, float("inf")
            step = float(np.max(np.abs(d)))
            if step < 1e-6:  # rad / m: far below what the image resolves
                break
            # Gauss-Newton step, halved while it makes the (robust) cost clearly worse: no wild steps.
            for _halving in range(6):
                Xn = X.retract(d)
                cn, rn, Jn, xin = cost(Xn)
                if cn <= c * (1.0 + 1e-9) + 1e-12:
                    break
                d = 0.5 * d
            else:
                break
            converged = c - cn <= 1e-8 * c + 1e-12
            X, c, r, J, xi = Xn, cn, rn, Jn, xin
            if converged:
                break
        chi2 = float(xi @ P_inv @ xi)
        return from_gtsam_pose(X), chi2 if np.isfinite(chi2) else float("inf")

    def _gate(
        self, meas: ImageMeasurements, start: Pose, predicted: Pose, P_pred: FloatArray
    ) -> tuple[Pose | None, float]:
        """(initial value for the keyframe, chi2) when the measurements pass the gate, else (None, chi2)."""
        if meas.n < self.config.min_correspondences:
            return None, 0.0
        if self._nacelle is not None:  # this keyframe alone: the yaw estimate so far, and its uncertainty
            meas = self._nacelle.corrected(meas, start, 0.5 * (self.cam.fx_px + self.cam.fy_px))
        fit, chi2 = self.local_fit(meas, start, predicted, P_pred)
        gate = self.config.innovation_gate_chi2
        dt, dr = fit.distance_to(predicted)
        too_far = dt > self.config.max_correction_m or dr > self.config.max_correction_rad
        if (gate is not None and not chi2 <= gate) or too_far:
            self._refused_fit = fit
            return None, chi2
        return fit, chi2

    def _reassociate(self, measure: MeasureFn, T_world_body: Pose) -> tuple[ImageMeasurements | ValidationError, float]:
        """``measure()`` again at ``T_world_body``: its measurements, or the error that refused them, and the
        seconds spent."""
        t = time.perf_counter()
        try:
            return self.measurements(measure(T_world_body), T_world_body), time.perf_counter() - t
        except ValidationError as exc:
            return exc, time.perf_counter() - t

    # ---- the keyframe step -------------------------------------------------------------------------
    def add_keyframe(
        self, time_usec: int, T_world_body_gps: Pose, measure: MeasureFn, gnss_fix_type: int | None = None
    ) -> KeyframeResult:
        """Add one keyframe with its GPS/IMU pose; ``measure(T_world_body)`` associates at a pose estimate.

        ``gnss_fix_type``: the receiver's latest recent GPS_RAW_INT ``fix_type`` (GPS_FIX_TYPE; None: none
        known). The RTK pass-through (``GraphConfig.image_position_floor_m``) applies only at RTK fixed (6).

        Each association is first fitted to this keyframe alone against its prediction (:meth:`local_fit`):
        if the correction is implausible (chi2 above ``innovation_gate_chi2``) the measurements are refused
        and the keyframe follows the GPS/IMU chain (``image_rejected``). Raises ValidationError (before the
        graph is touched) for a non-increasing or non-integer ``time_usec`` or invalid correspondences from
        the first ``measure`` call. Invalid correspondences from a later re-association stop the
        re-association (logged); the keyframe keeps its last valid image factor.
        """
        import gtsam

        if isinstance(time_usec, bool) or not isinstance(time_usec, int | np.integer):
            raise ValidationError(f"time_usec must be an integer (microseconds), got {time_usec!r}")
        time_usec = int(time_usec)
        if self._last_time_usec is not None and time_usec <= self._last_time_usec:
            raise ValidationError(f"keyframe time_usec must increase: {time_usec} after {self._last_time_usec}")
        if not isinstance(T_world_body_gps, Pose):
            raise ValidationError(f"T_world_body_gps must be a Pose, got {type(T_world_body_gps).__name__}")
        cfg = self.config
        t_start = time.perf_counter()
        k = self._n
        key = keyframe_key(k)
        factors = gtsam.NonlinearFactorGraph()
        predicted, rel = self._prediction(T_world_body_gps)
        values = gtsam.Values()
        gm_sigma, gm_tau = cfg.telemetry_sigma_translation_m, cfg.telemetry_correlation_s
        gauss_markov = cfg.telemetry_gauss_markov and gm_sigma is not None and gm_tau is not None
        if rel is None:
            st0, sr0 = self._first_prior_sigmas()
            if gauss_markov and self.seed is None and cfg.prior_sigma_translation_m is None:
                st0 = _UNCONSTRAINED  # the process's own N(0, sigma^2) below is this prior (not counted twice)
            factors.add(pose_prior_factor(key, predicted, st0, sr0))
        else:
            for f in relative_motion_factors(
                keyframe_key(k - 1),
                key,
                rel,
                cfg.odom_sigma_translation_m,
                cfg.odom_sigma_rotation_rad,
                cfg.odom_cauchy_k,
            ):
                factors.add(f)
        nac = self._nacelle
        if nac is not None:
            if not nac.inserted:
                factors.add(nac.prior_factor(self._nacelle_key))
                values.insert(self._nacelle_key, np.array([nac.prior_rad]))
                nac.inserted = True
            measure = _measured_as_turned(measure, nac)
        step = None
        if rel is not None and self._last_gps is not None and self._last_time_usec is not None:
            step = (T_world_body_gps.t - self._last_gps.t, (time_usec - self._last_time_usec) * 1e-6)
            if (
                cfg.drift_rate_sigma_m_per_s_sqrt_s is not None
                and self._last_step is not None
                and self._backend.holds(keyframe_key(k - 2))  # a short fixed lag may have marginalised it
            ):
                factors.add(
                    drift_rate_factor(
                        (keyframe_key(k - 2), keyframe_key(k - 1), key),
                        self._last_step[0],
                        step[0],
                        self._last_step[1],
                        step[1],
                        cfg.drift_rate_sigma_m_per_s_sqrt_s,
                    )
                )
        if cfg.tilt_sigma_rad is not None:
            factors.add(tilt_factor(key, T_world_body_gps, cfg.tilt_sigma_rad))
        if gauss_markov:
            assert gm_sigma is not None and gm_tau is not None
            # The GPS/IMU position error as a Gauss-Markov process: its stationary N(0, sigma^2) on a graph's
            # first keyframe, then one transition per step (GraphConfig.telemetry_gauss_markov). Not on a seeded
            # graph's: the seed's correction was found with it (counted twice, a seed as uncertain as the
            # receiver would land halfway back to the bare GPS/IMU pose).
            if rel is None:
                if self.seed is None:
                    factors.add(pose_prior_factor(key, T_world_body_gps, gm_sigma, _UNCONSTRAINED))
            elif step is not None and self._last_gps is not None:
                factors.add(
                    telemetry_gauss_markov_factor(
                        (keyframe_key(k - 1), key),
                        self._last_gps.t,
                        T_world_body_gps.t,
                        max(step[1], 1e-3),
                        gm_sigma,
                        gm_tau,
                        cfg.telemetry_jitter_m,
                        cfg.odom_cauchy_k,
                    )
                )
        st_on = cfg.telemetry_sigma_translation_m is not None and not gauss_markov
        if rel is not None and (st_on or cfg.telemetry_sigma_rotation_rad):
            # The GPS/IMU error persists over its correlation time: the keyframes within it share one error,
            # so together they may hold the pose no tighter than one prior of these sigmas.
            dt_s = max(step[1], 1e-3) if step is not None else 1.0
            inflate = float(np.sqrt(max(1.0, (cfg.telemetry_correlation_s or 0.0) / dt_s)))
            st = cfg.telemetry_sigma_translation_m if st_on else None
            sr = cfg.telemetry_sigma_rotation_rad
            st_i, sr_i = st * inflate if st else _UNCONSTRAINED, sr * inflate if sr else _UNCONSTRAINED
            factors.add(pose_prior_factor(key, T_world_body_gps, st_i, sr_i))
        P_pred = self.predicted_covariance(rel)
        self.prediction_covariance = P_pred
        self._refused_fit = None

        t_m = time.perf_counter()
        corr0 = measure(predicted)
        meas = self.measurements(corr0, predicted, cfg.prediction_sigma_px)
        measure_time = time.perf_counter() - t_m
        associations = 1

        start, chi2 = None, 0.0
        if cfg.single_instance_first:
            single = self.measurements(single_instance_subset(corr0), predicted, cfg.prediction_sigma_px)
            start, chi2 = self._gate(single, predicted, predicted, P_pred)
            if start is not None:
                meas = single
        if start is None:
            start, chi2 = self._gate(meas, predicted, predicted, P_pred)
        rejected = start is None and meas.n >= cfg.min_correspondences
        # Cheap re-associations at this keyframe's own fit before it enters the graph.
        for _ in range(cfg.local_association_iterations):
            if start is None:
                break
            new_meas, dt = self._reassociate(measure, start)
            measure_time += dt
            if isinstance(new_meas, ValidationError):
                log.warning("keyframe %d: re-association rejected (%s)", k, new_meas)
                break
            associations += 1
            fit, chi2_new = self._gate(new_meas, start, predicted, P_pred)
            if fit is None:
                break
            meas, start, chi2 = new_meas, fit, chi2_new
        img = self._image_graph(key, meas) if start is not None else gtsam.NonlinearFactorGraph()
        factors.push_back(img)
        values.insert(key, to_gtsam_pose(start if start is not None else predicted))
        failures_before = self._solver_failures
        init_pose = start if start is not None else predicted
        img_pos = [factors.size() - 1] if img.size() else []
        idx = self._update(factors, values, [], self._timestamp(k, time_usec), img_pos, key, init_pose)
        image_idx = [i for i in idx[-1:] if i is not None] if img.size() else []
        used = meas if image_idx else None
        self._n = k + 1
        self._last_time_usec = time_usec
        self._last_gps = T_world_body_gps
        self._last_step = step
        self._times.append(time_usec)
        estimate = from_gtsam_pose(self._backend.estimate(key))
        self._refresh_nacelle()
        for _ in range(cfg.reassociation_iterations):
            new_meas, dt = self._reassociate(measure, estimate)
            measure_time += dt
            if isinstance(new_meas, ValidationError):
                log.warning(
                    "keyframe %d: re-association rejected (%s); keeping the previous image factor", k, new_meas
                )
                break
            associations += 1
            fit, chi2_new = self._gate(new_meas, estimate, predicted, P_pred)
            if fit is None:
                if new_meas.n >= cfg.min_correspondences:
                    log.debug("keyframe %d: re-association refused by the gate (chi2 %.1f)", k, chi2_new)
                    rejected = rejected or not image_idx
                    break
                # Too few correspondences now: drop the image factor (follows the chain).
                self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), image_idx, None, [], key, estimate)
                image_idx, used = [], None
            else:
                rejected = False
                chi2 = chi2_new
                img = self._image_graph(key, new_meas)
                idx = self._update(img, gtsam.Values(), image_idx, None, [0], key, estimate)
                image_idx = [i for i in idx if i is not None]
                used = new_meas if image_idx else None
            estimate = from_gtsam_pose(self._backend.estimate(key))
            self._refresh_nacelle()
        if used is not None and cfg.max_fit_rms_px is not None:
            rms = fit_rms_px(self._as_seen(used), estimate)
            if not rms <= cfg.max_fit_rms_px:
                # The skeleton cannot explain what the network saw near the prediction: not this pose's image.
                log.debug("keyframe %d: image factor dropped, fit RMS %.1f px", k, rms)
                self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), image_idx, None, [], key, estimate)
                image_idx, used, rejected = [], None, True
                estimate = from_gtsam_pose(self._backend.estimate(key))
        self._last_estimate = estimate
        self._online.append(estimate)
        marginal = self._backend.marginal(key)
        self._last_marginal = marginal
        self._refresh_nacelle(sigma=True)
        condition = self.image_condition(self._as_seen(used), estimate) if used is not None else float("inf")
        degenerate = used is None or condition > cfg.max_image_condition
        sent, covariance = self._pass_through(
            estimate, px4_pose_covariance(estimate, marginal), T_world_body_gps, gnss_fix_type
        )
        solve_time = time.perf_counter() - t_start - measure_time
        return KeyframeResult(
            index=k,
            time_usec=time_usec,
            T_world_body=sent,
            T_world_body_predicted=predicted,
            covariance_6x6=covariance,
            n_points=used.n_points if used is not None else 0,
            n_lines=used.n_lines if used is not None else 0,
            degenerate=degenerate,
            image_rejected=rejected,
            solver_failure=self._solver_failures > failures_before,
            innovation_chi2=chi2,
            image_condition=condition,
            solve_time_s=solve_time,
            measure_time_s=measure_time,
            associations=associations,
            T_world_body_refused=self._refused_fit if rejected else None,
            nacelle_yaw_rad=None if nac is None else nac.estimate_rad,
            nacelle_yaw_sigma_rad=None if nac is None else nac.sigma_rad,
        )

    def _pass_through(
        self, estimate: Pose, cov: FloatArray, T_world_body_gps: Pose, gnss_fix_type: int | None = None
    ) -> tuple[Pose, FloatArray]:
        """What a keyframe reports: the graph's estimate, or, for a receiver better than the images
        (``GraphConfig.image_position_floor_m``) that reports RTK fixed (``gnss_fix_type`` 6,
        :data:`GPS_FIX_TYPE_RTK_FIXED`), the telemetry's position with the graph's attitude, checked against the
        graph's position. Any other fix type, or none known, reports the graph's estimate: an RTK receiver that
        dropped to float, DGPS or a 3D fix is 0.2-3 m off, not its class's sigma."""
        floor, st = self.config.image_position_floor_m, self.config.telemetry_sigma_translation_m
        if floor is None or st is None or not st < floor:
            return estimate, cov
        if gnss_fix_type != GPS_FIX_TYPE_RTK_FIXED:
            if gnss_fix_type is None and not self._warned_no_fix:
                self._warned_no_fix = True
                log.warning("RTK receiver class but no recent GPS_RAW_INT fix type: the graph's estimate is sent")
            elif gnss_fix_type is not None and gnss_fix_type != self._last_fix_type:
                log.info("keyframe %d: GNSS fix type %d, not RTK fixed: the graph's estimate is sent",
                         self._n - 1, gnss_fix_type)
            self._last_fix_type = gnss_fix_type
            return estimate, cov
        self._last_fix_type = gnss_fix_type
        d = estimate.t - T_world_body_gps.t
        S = cov[:3, :3] + (floor**2 + st**2) * np.eye(3)
        chi2 = float(d @ np.linalg.solve(S, d))
        out = cov.copy()
        if not chi2 <= _PASS_THROUGH_CHI2:
            n = float(np.linalg.norm(d))
            log.info("keyframe %d: the images disagree with the telemetry by %.2f m (chi2 %.1f)", self._n - 1, n, chi2)
            out[:3, :3] += np.outer(d, d)
            return estimate, out
        out[:3, :3] = st**2 * np.eye(3)
        out[:3, 3:] = 0.0
        out[3:, :3] = 0.0
        return Pose(estimate.R, T_world_body_gps.t.copy()), out

    def predict(self, T_world_body_gps: Pose) -> Pose:
        """Where the next keyframe, at this GPS/IMU pose, is predicted (what ``add_keyframe`` first associates
        at): the last estimate moved by the GPS/IMU relative motion (:func:`relative_motion`); for a graph's
        first keyframe, the GPS/IMU pose, or with a seed the carried correction applied to it."""
        return self._prediction(T_world_body_gps)[0]

    def _prediction(self, T_world_body_gps: Pose) -> tuple[Pose, Pose | None]:
        """(predicted pose, relative motion from the last keyframe, None for a graph's first keyframe)."""
        if self._n == 0 or self._last_gps is None or self._last_estimate is None:
            if self.seed is None:
                return T_world_body_gps, None
            return apply_correction(self.seed.correction, T_world_body_gps), None
        rel = relative_motion(self._last_gps, T_world_body_gps, self._last_estimate, self.config.relative_motion_frame)
        return self._last_estimate @ rel, rel

    def _timestamp(self, k: int, time_usec: int) -> float | None:
        if self.config.fixed_lag_keyframes is not None:
            return float(k)
        if self.config.fixed_lag_s is not None:
            return (time_usec - self._times[0]) * 1e-6 if self._times else 0.0
        return None

    # ---- whole-trajectory access -----------------------------------------------------------------
    def estimates(self) -> dict[int, Pose]:
        """Current estimates of every keyframe still in the graph (all of them, unless fixed-lag)."""
        return {keyframe_index(k): from_gtsam_pose(p) for k, p in sorted(self._backend.estimates().items())}

    def covariance(self, index: int) -> FloatArray:
        """Current marginal covariance (x, y, z, roll, pitch, yaw) of keyframe ``index`` (must be in the
        graph)."""
        key = keyframe_key(index)
        T = from_gtsam_pose(self._backend.estimate(key))
        return px4_pose_covariance(T, self._backend.marginal(key))

    def refine(self, max_iterations: int = 20, tol: float = 1e-10) -> int:
        """Iterate the solver without new factors until no pose moves more than ``tol`` (m or rad).

        Returns the iterations run. With iSAM2 the result is as converged as ``relinearize_threshold`` allows
        (variables whose update is below it keep their linearisation point).
        """
        prev = self._backend.estimates()
        for it in range(1, max_iterations + 1):
            self._backend.iterate()
            cur = self._backend.estimates()
            change = max(
                (float(np.max(np.abs(prev[k].localCoordinates(p)))) for k, p in cur.items() if k in prev),
                default=0.0,
            )
            prev = cur
            if change <= tol:
                self._refresh_nacelle(sigma=True)
                return it
        self._refresh_nacelle(sigma=True)
        return max_iterations


class KeyframeEstimator(_PoseGraphEstimator):
    """Online estimator: iSAM2, or GTSAM's IncrementalFixedLagSmoother when a fixed-lag window is
    configured."""

    def __init__(
        self,
        cam: CameraIntrinsics,
        T_body_cam: Pose,
        config: GraphConfig | None = None,
        body_widths: BodyWidths | None = None,
        seed: GraphSeed | None = None,
        nacelle_prior: tuple[float, float] | None = None,
    ) -> None:
        cfg = config or GraphConfig()
        backend = _FixedLagBackend(cfg) if cfg.fixed_lag else _Isam2Backend(cfg)
        super().__init__(cam, T_body_cam, cfg, backend, body_widths, seed, nacelle_prior)


class BatchGaussNewton(_PoseGraphEstimator):
    """The paper's solver (reference): the whole graph re-solved by Gauss-Newton after every update."""

    def __init__(
        self,
        cam: CameraIntrinsics,
        T_body_cam: Pose,
        config: GraphConfig | None = None,
        body_widths: BodyWidths | None = None,
        seed: GraphSeed | None = None,
        nacelle_prior: tuple[float, float] | None = None,
    ) -> None:
        cfg = config or GraphConfig()
        super().__init__(cam, T_body_cam, cfg, _BatchBackend(cfg), body_widths, seed, nacelle_prior)

    @classmethod
    def from_estimator(cls, est: KeyframeEstimator) -> BatchGaussNewton:
        """A batch solver continuing an iSAM2 estimator's flight: its factors, warm-started at its estimate.

        For benchmarking the batch update cost at a given flight length without re-solving the whole flight.
        Not for fixed-lag estimators (their marginalised keyframes are gone).
        """
        if not isinstance(est._backend, _Isam2Backend):
            raise ValidationError("BatchGaussNewton.from_estimator needs a full iSAM2 KeyframeEstimator")
        import gtsam

        out = cls(est.cam, est.T_body_cam, est.config, est.body_widths, est.seed)
        backend = out._backend
        assert isinstance(backend, _BatchBackend)
        backend._graph = gtsam.NonlinearFactorGraph(est._backend._isam.getFactorsUnsafe())
        backend._values = est._backend._isam.calculateEstimate()
        out._n, out._last_time_usec, out._last_gps = est._n, est._last_time_usec, est._last_gps
        out._last_step = est._last_step
        out._last_estimate, out._times = est._last_estimate, list(est._times)
        out._last_marginal = est._last_marginal
        out._online = list(est._online)
        if est._nacelle is not None and out._nacelle is not None:
            out._nacelle = replace(est._nacelle)
        return out
