"""The localisation pipeline: one object shared by the live app, the offline SITL runner and MCAP replay.

Per camera frame (with the telemetry body pose interpolated at its capture time)::

    predicted pose (last optimised keyframe composed with the GPS/IMU motion since)
      -> keyframe decision (time/distance/rotation, prior in view, image usable)
      -> prior heatmaps from the predicted pose -> perception (CNN) -> heatmaps
      -> active search (line samples where one body covers another dropped) + iSAM2 update (re-association at the
         updated estimate)
      -> KeyframeOutput (optimised pose + covariance, correspondences, timings)

It holds no clock and does no I/O: the caller feeds frames and telemetry poses, so the same code runs on
real or simulated time.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import cv2
import numpy as np

from companion.core.camera import CameraIntrinsics, project_points
from companion.core.correction_filter import correction_from_poses
from companion.core.edges import (
    REFINED_LINES,
    EdgeConfig,
    ambiguous_samples,
    body_max_width_m,
    body_width_range_m,
    prepare_gray,
    refine_lines,
)
from companion.core.frames import CameraMount, Pose, so3_log
from companion.core.graph import BodyWidths, GraphConfig, GraphSeed, KeyframeEstimator
from companion.core.heatmaps import PRIOR_SIGMA_PX, project_skeleton, render_heatmaps
from companion.core.keyframes import KeyframeDecision, KeyframePolicy, KeyframeSelector, image_quality
from companion.core.occlusion import occluded_line_samples
from companion.core.search import (
    Correspondences,
    Occlusion,
    SearchConfig,
    find_correspondences,
    window_for_uncertainty,
)
from companion.core.skeleton import TurbineModel
from companion.errors import ValidationError
from companion.io.frame_source import Frame

from .perception import Perception

if TYPE_CHECKING:
    from companion.io.config import AppConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class KeyframeTimings:
    """Milliseconds spent per stage of one keyframe."""

    prior_ms: float
    cnn_ms: float
    graph_ms: float
    total_ms: float
    #: the part of ``graph_ms`` spent measuring (association, occlusion, edge refinement) at each linearisation
    search_ms: float = float("nan")
    #: CPU time of the calling thread over the keyframe (``time.thread_time``; ONNX Runtime's other intra-op
    #: thread not included): unlike the wall times, it does not grow while other threads or processes hold the cores
    cpu_ms: float = float("nan")


@dataclass(frozen=True)
class KeyframeOutput:
    """Everything one keyframe produced (published, logged and scored).

    ``covariance_6x6`` is in PX4's VISION_POSITION_ESTIMATE order (x, y, z, roll, pitch, yaw), m^2 / rad^2.
    ``prior`` and ``heatmaps`` are (7, H, W) float32 at the perception size.
    """

    index: int
    time_usec: int
    seq: int
    T_world_body_telemetry: Pose
    T_world_body_predicted: Pose
    T_world_body: Pose
    covariance_6x6: np.ndarray
    n_points: int
    n_lines: int
    degenerate: bool
    reinitialised: bool
    #: RMS (px, heatmap image) of the correspondences re-projected through the optimised pose: points by
    #: distance, lines along their search normal. Sub-pixel when the heatmaps agree with the model; large when
    #: the network saw something else. NaN without correspondences.
    fit_rms_px: float
    prior: np.ndarray
    heatmaps: np.ndarray
    correspondences: Correspondences
    timings: KeyframeTimings
    #: Line samples its last association dropped because one body covered another (``[search] occlusion``).
    n_lines_occluded: int = 0
    #: The graph refused its correspondences (innovation gate or fit check, ``KeyframeResult.image_rejected``).
    image_rejected: bool = False
    #: The pose its image alone asked for when the innovation gate refused it (``KeyframeResult``), else None.
    T_world_body_refused: Pose | None = None


@dataclass(frozen=True)
class FrameSkipped:
    """A frame that did not become a keyframe, and why."""

    time_usec: int
    seq: int
    decision: KeyframeDecision
    prior_visible_fraction: float


class LocalisationPipeline:
    """Keyframe selection, priors, perception, search and the pose graph for one turbine and camera."""

    def __init__(
        self,
        turbine: TurbineModel,
        cam: CameraIntrinsics,
        mount: CameraMount,
        perception: Perception,
        search: SearchConfig,
        graph: GraphConfig,
        keyframes: KeyframePolicy,
        edges: EdgeConfig | None = None,
    ) -> None:
        self.turbine = turbine
        self.edges = edges if edges is not None else EdgeConfig()
        self._body_max_width_m = body_max_width_m(turbine.appearance)
        self.search = search
        self.skeleton = turbine.skeleton(search.s_tower, search.s_hub, search.s_blade)
        self.cam = cam
        self.T_body_cam = mount.T_body_cam
        self.perception = perception
        w, h = perception.size_px
        self.cam_hm = cam.scaled(w, h)
        self.graph_config = graph
        self.body_widths = BodyWidths.of(turbine.appearance, (turbine.base_ned_m[0], turbine.base_ned_m[1]))
        self.keyframe_policy = keyframes
        self.selector = KeyframeSelector(keyframes)
        self.estimator = KeyframeEstimator(self.cam_hm, self.T_body_cam, graph, self.body_widths)
        self.n_keyframes = 0
        self._reinit_pending = False
        #: Consecutive keyframes whose images the graph's gate refused: (refused fit, prediction, telemetry).
        self._refusals: list[tuple[Pose | None, Pose, Pose]] = []
        self.relocks = 0

    @classmethod
    def from_config(cls, config: AppConfig, perception: Perception) -> LocalisationPipeline:
        """The pipeline an app config describes (``companion run``, replay and the offline SITL flight)."""
        c = config
        return cls(c.turbine, c.camera, c.mount, perception, c.search, c.graph, c.keyframes, edges=c.edges)

    # ---- state ------------------------------------------------------------------------------------
    def predict(self, T_world_body_telemetry: Pose) -> Pose:
        """The graph's prediction of a keyframe at this telemetry pose (:meth:`KeyframeEstimator.predict`):
        the last optimised keyframe moved by the GPS/IMU motion since, or the (seeded) GPS/IMU pose before the
        first keyframe of a graph."""
        return self.estimator.predict(T_world_body_telemetry)

    def reinitialise(self, seed: GraphSeed | None = None) -> None:
        """Drop the graph: the next keyframe starts a new one (after a loss of tracking or of the link).

        From the GPS/IMU pose, or with ``seed`` from that pose corrected by the last trusted correction
        (:meth:`companion.app.publisher.EstimatePublisher.reinit_seed`), which then also predicts the next
        keyframe's pose.
        """
        log.info("pipeline re-initialised after %d keyframes (%s)", self.n_keyframes, "seeded" if seed else "GPS/IMU")
        # the turbine has not turned: the new graph starts from the nacelle yaw the old one had found
        self.estimator = KeyframeEstimator(self.cam_hm, self.T_body_cam, self.graph_config, self.body_widths, seed,
                                           nacelle_prior=self.estimator.nacelle_yaw)
        self.selector.reset()
        self._reinit_pending = True
        self._refusals.clear()

    def prior_visible_fraction(self, T_world_body: Pose) -> float:
        proj = project_skeleton(self.cam_hm, self.estimator.model_pose(T_world_body) @ self.T_body_cam, self.skeleton)
        return proj.visible_fraction()

    def fit_rms_px(self, c: Correspondences, T_world_body: Pose) -> float:
        """RMS re-projection residual of ``c`` at ``T_world_body`` (see :attr:`KeyframeOutput.fit_rms_px`), the
        turbine description's rotor turned by the graph's nacelle yaw estimate (``KeyframeEstimator.model_pose``)."""
        if c.n_points + c.n_lines == 0:
            return float("nan")
        T_cam_world = (self.estimator.model_pose(T_world_body) @ self.T_body_cam).inverse()
        res: list[np.ndarray] = []
        if c.n_points:
            pr = project_points(self.cam_hm, T_cam_world, c.point_world_ned_m)
            res.append(np.linalg.norm(pr.uv_px - c.point_uv_px, axis=1))
        if c.n_lines:
            pr = project_points(self.cam_hm, T_cam_world, c.line_world_ned_m)
            res.append(np.abs(np.sum((pr.uv_px - c.line_uv_px) * c.line_normal_px, axis=1)))
        r = np.concatenate(res)
        r = r[np.isfinite(r)]
        return float(np.sqrt(np.mean(r**2))) if len(r) else float("inf")

    # ---- per frame --------------------------------------------------------------------------------
    def process(
        self, frame: Frame, T_world_body_telemetry: Pose, gnss_fix_type: int | None = None
    ) -> KeyframeOutput | FrameSkipped:
        """Run one frame through the pipeline. ``gnss_fix_type``: the receiver's latest recent GPS_RAW_INT
        ``fix_type`` (None: none known); an RTK class's pass-through needs RTK fixed (``add_keyframe``).

        Raises:
            ValidationError: the frame's size differs from the calibrated camera's (a wrong size would give
                wrong poses silently), or it is not RGB uint8.
        """
        t_start = time.perf_counter()
        cpu_start = time.thread_time()
        h_img, w_img = frame.rgb.shape[:2]
        if (
            (w_img, h_img) != (self.cam.width_px, self.cam.height_px)
            or frame.rgb.ndim != 3
            or frame.rgb.dtype != np.uint8
        ):
            raise ValidationError(
                f"frame {frame.seq}: {w_img}x{h_img} {frame.rgb.dtype} image, but the camera calibration is "
                f"{self.cam.width_px}x{self.cam.height_px} RGB uint8 (check camera.stream and the calibration file)"
            )
        T_pred = self.predict(T_world_body_telemetry)
        # the description as the turbine is seen: its rotor turned by the graph's nacelle yaw estimate
        proj = project_skeleton(self.cam_hm, self.estimator.model_pose(T_pred) @ self.T_body_cam, self.skeleton)
        visible = proj.visible_fraction()
        w, h = self.cam_hm.width_px, self.cam_hm.height_px
        gray = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
        if gray.shape != (h, w):
            gray = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
        decision = self.selector.decide(frame.time_usec, T_world_body_telemetry, visible, image_quality(gray))
        if not decision.take:
            return FrameSkipped(frame.time_usec, frame.seq, decision, visible)

        prior = render_heatmaps(proj, PRIOR_SIGMA_PX)
        t_prior = time.perf_counter()
        heatmaps = self.perception.heatmaps(frame, prior)
        t_cnn = time.perf_counter()

        last: list[Correspondences] = [Correspondences.empty()]
        occluded = [0]
        gray_full = prepare_gray(frame.rgb, self.edges) if self.edges.enabled else None

        first = [True]
        search_s = [0.0]

        def measure(T_world_body: Pose) -> Correspondences:
            t_measure = time.perf_counter()
            T_world_cam = T_world_body @ self.T_body_cam
            search = self.search
            if first[0]:  # at the prediction: windows sized from its covariance (a first lock, a re-lock)
                first[0] = False
                search = window_for_uncertainty(
                    search, self.cam_hm, T_world_cam, self.skeleton.points_ned_m, self.estimator.prediction_covariance
                )
            c = find_correspondences(heatmaps, self.cam_hm, T_world_cam, self.skeleton, search)
            occluded[0] = 0
            if self.search.occlusion is not Occlusion.KEEP and c.n_lines:
                covered = occluded_line_samples(
                    self.cam_hm,
                    T_world_cam,
                    self.skeleton.points_ned_m,
                    self.turbine.appearance,
                    c.line_index,
                    c.line_world_ned_m,
                    self.search.occlusion_margin_px,
                    self.search.min_depth_m,
                    nearer_too=self.search.occlusion is Occlusion.BOTH,
                )
                if covered.any():
                    c = c.subset(np.ones(c.n_points, dtype=bool), ~covered)
                occluded[0] = int(covered.sum())
            if gray_full is not None and c.n_lines:
                pts = self.skeleton.points_ned_m
                widths = body_width_range_m(self.turbine.appearance, pts, c.line_index, c.line_world_ned_m)
                ambiguous = ambiguous_samples(
                    self.cam,
                    T_world_cam,
                    pts,
                    c.line_index,
                    c.line_world_ned_m,
                    self._body_max_width_m,
                    self.edges.margin_px,
                )
                widths[ambiguous] = np.nan
                c, _ = refine_lines(gray_full, self.cam, self.cam_hm, c, T_world_cam, widths, self.edges)
                # The graph weighs these less (``GraphConfig.ambiguous_line_sigma_px``): tower and blade samples
                # only, as the nacelle (which meets every blade at the hub) has its own wide body sigma.
                c = replace(c, line_ambiguous=ambiguous & np.isin(c.line_index, REFINED_LINES))
            last[0] = c
            search_s[0] += time.perf_counter() - t_measure
            return c

        result = self.estimator.add_keyframe(frame.time_usec, T_world_body_telemetry, measure, gnss_fix_type)
        t_graph = time.perf_counter()
        reinit, self._reinit_pending = self._reinit_pending, False
        out = KeyframeOutput(
            index=self.n_keyframes,
            time_usec=frame.time_usec,
            seq=frame.seq,
            T_world_body_telemetry=T_world_body_telemetry,
            T_world_body_predicted=T_pred,
            T_world_body=result.T_world_body,
            covariance_6x6=result.covariance_6x6,
            n_points=result.n_points,
            n_lines=result.n_lines,
            degenerate=result.degenerate,
            reinitialised=reinit,
            fit_rms_px=self.fit_rms_px(last[0], result.T_world_body),
            prior=prior,
            heatmaps=heatmaps,
            correspondences=last[0],
            timings=KeyframeTimings(
                (t_prior - t_start) * 1e3,
                (t_cnn - t_prior) * 1e3,
                (t_graph - t_cnn) * 1e3,
                (t_graph - t_start) * 1e3,
                search_s[0] * 1e3,
                (time.thread_time() - cpu_start) * 1e3,
            ),
            n_lines_occluded=occluded[0],
            image_rejected=result.image_rejected,
            T_world_body_refused=result.T_world_body_refused,
        )
        self.n_keyframes += 1
        self._check_relock(result.image_rejected, result.T_world_body_refused, T_pred, T_world_body_telemetry)
        return out

    def _check_relock(
        self, image_rejected: bool, refused: Pose | None, predicted: Pose, telemetry: Pose | None = None
    ) -> None:
        """Restart the graph when it keeps refusing this many images in a row (``GraphConfig.relock_after_refusals``)
        unless the corrections they asked for disagree with each other (outliers do; a GNSS step does not). The
        next keyframe starts a new graph at the GPS/IMU pose, which its images place again."""
        n = self.graph_config.relock_after_refusals
        if not image_rejected or n is None:
            self._refusals.clear()
            return
        self._refusals.append((refused, predicted, predicted if telemetry is None else telemetry))
        if len(self._refusals) < n:
            return
        last = self._refusals[-n:]
        fits = [(f, p) for f, p, _ in last if f is not None]
        if len(fits) >= 2:
            d_t = np.array([f.t - p.t for f, p in fits])
            d_r = np.array([so3_log(f.R @ p.R.T) for f, p in fits])
            mean_t = d_t.mean(axis=0)
            tol_m = self.graph_config.relock_consistency_m + 0.2 * float(np.linalg.norm(mean_t))
            spread_t = float(np.max(np.linalg.norm(d_t - mean_t, axis=1)))
            spread_r = float(np.max(np.linalg.norm(d_r - d_r.mean(axis=0), axis=1)))
            if spread_t > tol_m or spread_r > np.radians(1.0):
                return  # different corrections each time: outliers, rightly refused
        self.relocks += 1
        cfg = self.graph_config
        newest = next(((f, t) for f, _, t in reversed(last) if f is not None), None)
        if cfg.relock_from_images and newest is not None and telemetry is not None:
            # What the images asked for (GraphConfig.relock_from_images): the newest refused fit's correction of
            # its GPS/IMU pose, with the first keyframe's prior sigmas; keeps the origin offset and the survey
            # error the old graph had found, where the bare GPS/IMU pose has them all again.
            log.warning("re-lock: the graph refused %d keyframes' images in a row: restarting it at their fit", n)
            correction = correction_from_poses(newest[0], newest[1])
            self.reinitialise(GraphSeed(correction, cfg.first_prior_sigma_translation_m, cfg.prior_sigma_rotation_rad))
            return
        log.warning("re-lock: the graph refused %d keyframes' images in a row: restarting it from the GPS/IMU pose", n)
        self.reinitialise()
