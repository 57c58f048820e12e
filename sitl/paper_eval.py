"""The paper's simulated evaluation (IV-B): progressive GPS/IMU error, error-free heatmaps, pose-graph
correction.

**Flights.** Ground-truth keyframes every ``spacing_m`` (0.75 m) along the inspection plan of
:mod:`sitl.inspection_plan`: the tower climb, the passes along each blade, the hub survey and the transfers
between them (take-off, approach, return and landing are left out: the turbine is not the subject there).
The plan is flown so that every view fixes all six degrees of freedom (see ``PaperEvalConfig.plan``): from
straight in front, the tower climb sees the tower, the blade hanging before it and their end points on one
image column, and a blade pass 3 m beside the lower blade sees the same; such views leave a direction that only
the drifting GPS/IMU chain fixes, and the error-free goal cannot be met through them.

**Progressive error** (the paper: "a random 3D offset ... and a random angle about a random normalised axis"
per node, so that the error grows through the flight). Node ``i``'s GPS/IMU relative motion is the true one
times an error ``d_i = (Exp(theta_i a_i), e_i)`` with ``e_i ~ N(0, sigma_t^2 I3)`` (m, body frame), ``theta_i
~ N(0, sigma_r^2)`` and ``a_i`` a uniformly random unit axis; the GPS/IMU poses are the chain of these motions
from the true first pose: ``T_gps_i = T_gps_{i-1} (T_gt_{i-1}^-1 T_gt_i) d_i``. So the relative motions the
graph uses are wrong by exactly one ``d_i`` each (the "noise per node" of the sweep) while the absolute error
accumulates node by node (random walk plus the lever arm of the rotation error).

**Image measurements** are the paper's error-free network output: heatmaps rendered from the ground-truth
camera pose (:func:`~companion.core.heatmaps.render_heatmaps` of
:func:`~companion.core.heatmaps.project_skeleton`, 320x240, sigma 5 px) and searched with
:func:`~companion.core.search.find_correspondences` from each pose estimate (no shortcut). The *realistic*
sweep corrupts what the network would output before rendering: landmark and line-vertex jitter (px), missed
detections (each landmark / line dropped with a probability) and false detections (spurious blobs and line
segments of random classes, Poisson per frame).

**Estimator.** :class:`~companion.core.graph.KeyframeEstimator` (iSAM2). By default the relative-motion sigmas
follow the cell's noise (the paper sets ``C`` "based on the expected error in the IMU/GPS measurements"), with
floors, and so do the point and line sigmas: the sweep's jitter, or 0.05 px for error-free heatmaps (what the
sub-pixel search resolves on them). At 1 px, images of a structure 30-50 m away fix a keyframe to only 0.3-0.7 m
along its weakest direction, so the 0.1 m/node odometry kept a 0.2 m error in the estimate. The first
association of each keyframe, at a prediction up to tens of degrees off, is fitted on the single-instance
landmarks first and weighted at 1 px at least (``GraphConfig.single_instance_first``, ``prediction_sigma_px``).
Reported per flight: mean translation error (m) and rotation error (deg) over all keyframes of the GPS/IMU
input, of the **online** estimate (each keyframe's pose when it was added: what the autopilot gets) and of the
**final** smoothed trajectory (after the last keyframe, as the paper's batch solver ends). A short flight is
also solved with :class:`~companion.core.graph.BatchGaussNewton` (the paper's solver) for agreement and time.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.camera import CameraIntrinsics
from companion.core.factors import LineResidual
from companion.core.frames import CameraMount, FloatArray, Pose, so3_exp
from companion.core.graph import PAPER_GRAPH, BatchGaussNewton, GraphConfig, KeyframeEstimator, KeyframeResult
from companion.core.heatmaps import LABEL_SIGMA_PX, ProjectedSkeleton, project_skeleton, render_heatmaps
from companion.core.search import Correspondences, SearchConfig, find_correspondences
from companion.core.skeleton import TurbineModel
from companion.errors import ConfigError
from companion.progress import progress as progress_bar
from sitl.inspection_plan import PlanOptions, SegmentKind, plan_inspection, sample_keyframe_poses

log = logging.getLogger(__name__)

#: Plan segments flown around the turbine (the paper's inspection paths).
INSPECTION_KINDS = (
    SegmentKind.TOWER_CLIMB,
    SegmentKind.TRANSFER,
    SegmentKind.BLADE_PASS,
    SegmentKind.HUB_SURVEY,
)
KEYFRAME_DT_USEC = 500_000  # 2 Hz keyframes (timestamps only matter to a fixed-lag window in seconds)


class Measurements(Enum):
    ERROR_FREE = "error_free"
    REALISTIC = "realistic"


@dataclass(frozen=True)
class MeasurementNoise:
    """Corruption of the network output before rendering (all zero = the paper's error-free heatmaps).

    ``jitter_px``: standard deviation of each landmark's and each line vertex's image position;
    ``miss_probability``: each visible landmark / line is missing with this probability;
    ``false_points_per_frame`` / ``false_lines_per_frame``: Poisson means of spurious blobs / segments
    (random class, uniform position, segments 20-80 px long).
    """

    jitter_px: float = 0.0
    miss_probability: float = 0.0
    false_points_per_frame: float = 0.0
    false_lines_per_frame: float = 0.0

    def __post_init__(self) -> None:
        vals = [
            self.jitter_px,
            self.miss_probability,
            self.false_points_per_frame,
            self.false_lines_per_frame,
        ]
        if not all(math.isfinite(v) and v >= 0.0 for v in vals) or self.miss_probability >= 1.0:
            raise ConfigError(f"measurement noise must be finite, >= 0 (miss_probability < 1), got {vals}")

    @property
    def is_error_free(self) -> bool:
        return not (
            self.jitter_px
            or self.miss_probability
            or self.false_points_per_frame
            or self.false_lines_per_frame
        )


#: The default realistic noise: ~1.5 px localisation error, 10 % misses, some clutter.
REALISTIC_NOISE = MeasurementNoise(
    jitter_px=1.5, miss_probability=0.1, false_points_per_frame=1.0, false_lines_per_frame=0.5
)


def default_turbine() -> TurbineModel:
    """The paper-eval turbine: 2 MW onshore, parked in inverted Y (blade 2 straight down) as inspections
    are."""
    return TurbineModel(nacelle_yaw_deg=200.0, rotor_phase_deg=60.0, name="onshore-2mw")


@dataclass(frozen=True)
class PaperEvalConfig:
    """The sweep: grid of per-node noise, seeds, flight, camera, estimator and search settings."""

    translation_noise_m: tuple[float, ...] = (0.01, 0.025, 0.05, 0.075, 0.1)
    rotation_noise_deg: tuple[float, ...] = (1.0, 2.5, 5.0, 7.5, 10.0)
    seeds: int = 3
    spacing_m: float = 0.75
    #: Keep only the first N inspection keyframes (None: the whole inspection).
    max_keyframes: int | None = None
    width_px: int = 320
    height_px: int = 240
    hfov_deg: float = 90.0
    mount: CameraMount = CameraMount(offset_frd_m=(0.1, 0.0, 0.05), pitch_deg=0.0)
    turbine: TurbineModel = field(default_factory=default_turbine)
    #: The flight is designed so that every view fixes all 6 DoF (as an inspection crew would fly for this
    #: method): 30 m from the rotor plane (more of the skeleton in view than the SITL default 15 m, at half the
    #: pixels per metre); the tower climb 45 deg around the tower from the rotor axis (from straight in front,
    #: the tower and the blade hanging before it fall on one image column); blade passes 12 m to the side of
    #: each blade and a gimbal-like camera elevation up to 45 deg, so the hub stays in view at the lower tip.
    plan: PlanOptions = PlanOptions(
        standoff_m=30.0, climb_azimuth_deg=45.0, blade_side_offset_m=12.0, max_body_pitch_deg=45.0
    )
    heatmap_sigma_px: float = LABEL_SIGMA_PX
    #: Denser line samples than the search defaults (more correspondences per view; see the report), and all
    #: four point classes, as in the paper (error-free heatmaps place the tower base and top exactly).
    search: SearchConfig = SearchConfig(s_tower=30, s_hub=3, s_blade=20, point_classes=("base", "top", "hub", "tip"))
    #: First association of each keyframe (at the GPS/IMU prediction, the farthest from the truth): windows
    #: sized from the predicted covariance (see ``adaptive_search``); re-associations use ``search``.
    adaptive_search: bool = True
    #: 4 sigma: at 10 deg/node a 3-sigma window misses the landmarks of a 2.5-sigma prediction a few times a flight.
    adaptive_sigmas: float = 4.0
    adaptive_depth_m: float = 15.0
    #: 120 px = 37 deg at this camera: the 10 deg/node cells draw 25-30 deg prediction errors a few times a flight.
    adaptive_max_px: float = 120.0
    #: The first keyframe's GPS/IMU pose is the true one (the error starts at 0): tight prior (the gauge). The
    #: first association of each keyframe, at a GPS/IMU prediction up to tens of degrees off, is fitted with its
    #: single-instance landmarks first (tower, nacelle, base, top, hub: no blade can be taken for another) and
    #: weighted as the paper's 1 px at least (``prediction_sigma_px``: it only seeds the re-associations; see
    #: ``match_measurement_sigmas``).
    graph: GraphConfig = replace(
        PAPER_GRAPH,
        prior_sigma_translation_m=0.01,
        prior_sigma_rotation_rad=0.002,
        prediction_sigma_px=1.0,
        single_instance_first=True,
        # A 10 deg/node cell draws a 35 deg prediction error a few times a flight: a sanity limit of 34 deg would
        # refuse the image that corrects it (the chi2 gate still judges every correction).
        max_correction_rad=1.0,
    )
    #: Relative-motion sigmas = the cell's per-node noise (floored), else ``graph``'s own.
    match_odometry_sigmas: bool = True
    odom_sigma_floor_m: float = 0.01
    odom_sigma_floor_deg: float = 0.5
    #: Point and line sigmas = the sweep's measurement noise (its jitter, px), floored at what the search
    #: resolves on error-free heatmaps (sub-pixel peaks within 0.06 px at the true pose, 99th percentile), else
    #: ``graph``'s own. The paper weights its residuals by the expected error of each measurement too.
    match_measurement_sigmas: bool = True
    measurement_sigma_floor_px: float = 0.05
    realistic: MeasurementNoise = REALISTIC_NOISE
    #: Also run the error-free sweep with the other line residual (point-to-line vs point-to-point), on the
    #: grid's diagonal cells.
    compare_line_residuals: bool = True
    #: Keyframes of the iSAM2-vs-batch comparison flight (0: skip).
    batch_keyframes: int = 150

    def __post_init__(self) -> None:
        if not self.translation_noise_m or not self.rotation_noise_deg:
            raise ConfigError("paper eval: the noise grid is empty")
        if min(self.translation_noise_m) < 0.0 or min(self.rotation_noise_deg) < 0.0:
            raise ConfigError("paper eval: noise levels must be >= 0")
        if self.seeds < 1:
            raise ConfigError(f"paper eval: seeds must be >= 1, got {self.seeds}")
        if not 0.05 <= self.spacing_m <= 10.0:
            raise ConfigError(f"paper eval: spacing_m must be within [0.05, 10], got {self.spacing_m}")
        if self.max_keyframes is not None and self.max_keyframes < 2:
            raise ConfigError("paper eval: max_keyframes must be >= 2")
        if not self.measurement_sigma_floor_px > 0.0:
            raise ConfigError(
                f"paper eval: measurement_sigma_floor_px must be positive, got {self.measurement_sigma_floor_px}"
            )

    def camera(self) -> CameraIntrinsics:
        return CameraIntrinsics.from_fov(self.width_px, self.height_px, self.hfov_deg)


def quick_config() -> PaperEvalConfig:
    """A 2x2 grid, one seed, the first 60 keyframes (the tower climb): runs in seconds."""
    return PaperEvalConfig(
        translation_noise_m=(0.01, 0.1),
        rotation_noise_deg=(1.0, 10.0),
        seeds=1,
        max_keyframes=60,
        compare_line_residuals=False,
        batch_keyframes=30,
    )


# ---- flights ------------------------------------------------------------------------------------------
def inspection_keyframes(config: PaperEvalConfig) -> list[Pose]:
    """Ground-truth ``T_world_body`` keyframes of the inspection segments (see the module docstring)."""
    poses = sample_keyframe_poses(config.turbine, config.spacing_m, config.plan, config.mount)
    samples = plan_inspection(config.turbine, config.plan).sample(config.spacing_m)
    if len(samples.segment_index) != len(poses):
        raise ConfigError("paper eval: inspection plan sampling disagrees with sample_keyframe_poses")
    kinds = [s.kind for s in plan_inspection(config.turbine, config.plan).segments]
    keep = [i for i, s in enumerate(samples.segment_index) if kinds[int(s)] in INSPECTION_KINDS]
    out = [poses[i] for i in keep]
    return out[: config.max_keyframes] if config.max_keyframes is not None else out


def progressive_error_poses(
    gt: Sequence[Pose], sigma_translation_m: float, sigma_rotation_deg: float, rng: np.random.Generator
) -> list[Pose]:
    """Simulated GPS/IMU poses: the true relative motions, each times a random error, chained from
    ``gt[0]``."""
    out = [gt[0]]
    for i in range(1, len(gt)):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = math.radians(float(rng.normal(0.0, sigma_rotation_deg))) if sigma_rotation_deg > 0 else 0.0
        e = rng.normal(0.0, sigma_translation_m, size=3) if sigma_translation_m > 0 else np.zeros(3)
        out.append(out[-1] @ (gt[i - 1].inverse() @ gt[i]) @ Pose(so3_exp(axis * angle), e))
    return out


def corrupt_projection(
    proj: ProjectedSkeleton, noise: MeasurementNoise, rng: np.random.Generator
) -> tuple[ProjectedSkeleton, ProjectedSkeleton | None]:
    """(the jittered/missing true skeleton, the false detections or None) for one frame."""
    W, H = proj.width_px, proj.height_px
    pts = (
        proj.points_uv_px + rng.normal(0.0, noise.jitter_px, proj.points_uv_px.shape)
        if noise.jitter_px
        else proj.points_uv_px
    )
    vis = proj.points_in_image & (rng.random(6) >= noise.miss_probability)
    vis &= np.all(np.isfinite(pts), axis=1)
    vis &= (pts[:, 0] >= -0.5) & (pts[:, 0] <= W - 0.5) & (pts[:, 1] >= -0.5) & (pts[:, 1] <= H - 0.5)
    lines: list[FloatArray | None] = []
    for seg in proj.lines_uv_px:
        if seg is None or rng.random() < noise.miss_probability:
            lines.append(None)
            continue
        lines.append(seg + rng.normal(0.0, noise.jitter_px, seg.shape) if noise.jitter_px else seg)
    true = replace(proj, points_uv_px=pts, points_in_image=vis, lines_uv_px=tuple(lines))
    n_fp = int(rng.poisson(noise.false_points_per_frame)) if noise.false_points_per_frame else 0
    n_fl = int(rng.poisson(noise.false_lines_per_frame)) if noise.false_lines_per_frame else 0
    if n_fp == 0 and n_fl == 0:
        return true, None
    fp = np.full((6, 2), np.nan)
    fvis = np.zeros(6, dtype=bool)
    for j in rng.choice(6, size=min(n_fp, 6), replace=False):
        fp[j] = [rng.uniform(0, W - 1), rng.uniform(0, H - 1)]
        fvis[j] = True
    flines: list[FloatArray | None] = [None] * 5
    for j in rng.choice(5, size=min(n_fl, 5), replace=False):
        a = np.array([rng.uniform(0, W - 1), rng.uniform(0, H - 1)])
        ang, length = rng.uniform(0, np.pi), rng.uniform(20.0, 80.0)
        flines[int(j)] = np.stack([a, a + length * np.array([np.cos(ang), np.sin(ang)])])
    false = ProjectedSkeleton(fp, fvis, tuple(flines), W, H)
    return true, false


# ---- one flight -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FlightMetrics:
    """Errors of one flight: means over its keyframes (m, deg), and estimator statistics."""

    translation_noise_m: float
    rotation_noise_deg: float
    seed: int
    n_keyframes: int
    input_translation_m: float
    input_rotation_deg: float
    online_translation_m: float
    online_rotation_deg: float
    final_translation_m: float
    final_rotation_deg: float
    max_online_translation_m: float
    degenerate_fraction: float
    mean_points: float
    mean_lines: float
    solve_ms_p50: float
    solve_ms_p99: float
    measure_ms_p50: float


@dataclass(frozen=True)
class FlightTrajectories:
    """Positions (N, 3) of one flight for Fig. 8."""

    gt_ned_m: FloatArray
    input_ned_m: FloatArray
    online_ned_m: FloatArray
    final_ned_m: FloatArray


def _graph_config(
    config: PaperEvalConfig,
    sigma_t: float,
    sigma_r_deg: float,
    line_residual: LineResidual | None,
    noise: MeasurementNoise | None = None,
) -> GraphConfig:
    g = config.graph
    if config.match_measurement_sigmas and noise is not None:
        s = max(noise.jitter_px, config.measurement_sigma_floor_px)
        g = replace(g, point_sigma_px=s, line_sigma_px=s)
    if config.match_odometry_sigmas:
        g = replace(
            g,
            odom_sigma_translation_m=max(sigma_t, config.odom_sigma_floor_m),
            odom_sigma_rotation_rad=math.radians(max(sigma_r_deg, config.odom_sigma_floor_deg)),
        )
    if line_residual is not None:
        g = replace(g, line_residual=line_residual)
    return g


def adaptive_search(
    base: SearchConfig, cam: CameraIntrinsics, P_pred: FloatArray | None, cfg: PaperEvalConfig
) -> SearchConfig:
    """The first association's search windows sized from the prediction's covariance (active search).

    Pixel uncertainty ~ ``f (sigma_rot + sigma_trans / adaptive_depth_m)`` (largest rotation / translation
    standard deviations); windows of ``adaptive_sigmas`` times it, never smaller than ``base``'s, at most
    ``adaptive_max_px``.
    """
    if P_pred is None or not cfg.adaptive_search:
        return base
    s_rot = float(np.sqrt(max(np.linalg.eigvalsh(P_pred[:3, :3])[-1], 0.0)))
    s_tr = float(np.sqrt(max(np.linalg.eigvalsh(P_pred[3:, 3:])[-1], 0.0)))
    px = max(cam.fx_px, cam.fy_px) * (s_rot + s_tr / cfg.adaptive_depth_m) * cfg.adaptive_sigmas
    r = float(np.clip(px, base.point_radius_px, cfg.adaptive_max_px))
    a = float(np.clip(2.0 * px, base.line_search_length_px, 2.0 * cfg.adaptive_max_px))
    if r <= base.point_radius_px and a <= base.line_search_length_px:
        return base
    return replace(
        base, point_radius_px=r, line_search_length_px=a, line_samples=max(base.line_samples, int(a) + 1)
    )


def make_measure_factory(
    config: PaperEvalConfig,
    noise: MeasurementNoise,
    rng: np.random.Generator,
    estimator: Callable[[], KeyframeEstimator | BatchGaussNewton | None] = lambda: None,
) -> Callable[[Pose], Callable[[Pose], Correspondences]]:
    """``factory(T_gt) -> measure``: heatmaps rendered once per keyframe from the true pose, searched per
    call.

    The first search of each keyframe uses :func:`adaptive_search` windows (from ``estimator()``'s prediction
    covariance), the re-associations ``config.search``.
    """
    cam = config.camera()
    T_bc = config.mount.T_body_cam
    skeleton = config.turbine.skeleton(config.search.s_tower, config.search.s_hub, config.search.s_blade)

    def factory(T_gt: Pose) -> Callable[[Pose], Correspondences]:
        proj = project_skeleton(cam, T_gt @ T_bc, skeleton)
        if noise.is_error_free:
            heat = render_heatmaps(proj, config.heatmap_sigma_px)
        else:
            true, false = corrupt_projection(proj, noise, rng)
            heat = render_heatmaps(true, config.heatmap_sigma_px)
            if false is not None:
                np.maximum(heat, render_heatmaps(false, config.heatmap_sigma_px), out=heat)
        calls = [0]

        def measure(T_world_body: Pose) -> Correspondences:
            sc = config.search
            if calls[0] == 0:
                est = estimator()
                sc = adaptive_search(sc, cam, est.prediction_covariance if est is not None else None, config)
            calls[0] += 1
            return find_correspondences(heat, cam, T_world_body @ T_bc, skeleton, sc)

        return measure

    return factory


def run_flight(
    config: PaperEvalConfig,
    gt: Sequence[Pose],
    sigma_translation_m: float,
    sigma_rotation_deg: float,
    seed: int,
    noise: MeasurementNoise,
    line_residual: LineResidual | None = None,
    solver: type[KeyframeEstimator] | type[BatchGaussNewton] = KeyframeEstimator,
) -> tuple[FlightMetrics, FlightTrajectories, list[KeyframeResult]]:
    """Simulate one flight of the sweep and score it (see the module docstring)."""
    rng = np.random.default_rng(
        [seed, int(round(sigma_translation_m * 1e6)), int(round(sigma_rotation_deg * 1e3))]
    )
    gps = progressive_error_poses(gt, sigma_translation_m, sigma_rotation_deg, rng)
    est = solver(
        config.camera(),
        config.mount.T_body_cam,
        _graph_config(config, sigma_translation_m, sigma_rotation_deg, line_residual, noise),
    )
    factory = make_measure_factory(config, noise, np.random.default_rng([seed, 7]), lambda: est)
    results = [
        est.add_keyframe(i * KEYFRAME_DT_USEC, g, factory(T))
        for i, (g, T) in enumerate(zip(gps, gt, strict=True))
    ]
    est.refine(max_iterations=10, tol=1e-8)
    final = est.estimates()
    final_poses = [final[i] for i in range(len(gt))]
    online = [r.T_world_body for r in results]

    def errs(poses: Sequence[Pose]) -> tuple[FloatArray, FloatArray]:
        d = np.array([p.distance_to(g) for p, g in zip(poses, gt, strict=True)])
        return d[:, 0], np.degrees(d[:, 1])

    it, ir = errs(gps)
    ot, orr = errs(online)
    ft, fr = errs(final_poses)
    solve = np.array([r.solve_time_s for r in results]) * 1e3
    meas = np.array([r.measure_time_s / max(r.associations, 1) for r in results]) * 1e3
    m = FlightMetrics(
        translation_noise_m=sigma_translation_m,
        rotation_noise_deg=sigma_rotation_deg,
        seed=seed,
        n_keyframes=len(gt),
        input_translation_m=float(it.mean()),
        input_rotation_deg=float(ir.mean()),
        online_translation_m=float(ot.mean()),
        online_rotation_deg=float(orr.mean()),
        final_translation_m=float(ft.mean()),
        final_rotation_deg=float(fr.mean()),
        max_online_translation_m=float(ot.max()),
        degenerate_fraction=float(np.mean([r.degenerate for r in results])),
        mean_points=float(np.mean([r.n_points for r in results])),
        mean_lines=float(np.mean([r.n_lines for r in results])),
        solve_ms_p50=float(np.percentile(solve, 50)),
        solve_ms_p99=float(np.percentile(solve, 99)),
        measure_ms_p50=float(np.percentile(meas, 50)),
    )
    traj = FlightTrajectories(
        np.array([p.t for p in gt]),
        np.array([p.t for p in gps]),
        np.array([p.t for p in online]),
        np.array([p.t for p in final_poses]),
    )
    return m, traj, results


# ---- sweeps ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CellSummary:
    """Means over the seeds of one grid cell."""

    translation_noise_m: float
    rotation_noise_deg: float
    seeds: int
    input_translation_m: float
    input_rotation_deg: float
    online_translation_m: float
    online_rotation_deg: float
    final_translation_m: float
    final_rotation_deg: float
    online_improvement: float  # input / online translation error
    final_improvement: float


@dataclass(frozen=True)
class SweepResult:
    name: str
    measurements: str
    line_residual: str
    noise: MeasurementNoise
    cells: tuple[CellSummary, ...]
    flights: tuple[FlightMetrics, ...]
    wall_s: float


def _summarise(flights: Sequence[FlightMetrics], t: float, r: float) -> CellSummary:
    f = [x for x in flights if x.translation_noise_m == t and x.rotation_noise_deg == r]

    def mean(name: str) -> float:
        return float(np.mean([getattr(x, name) for x in f]))

    it, ot, ft = mean("input_translation_m"), mean("online_translation_m"), mean("final_translation_m")
    return CellSummary(
        t,
        r,
        len(f),
        it,
        mean("input_rotation_deg"),
        ot,
        mean("online_rotation_deg"),
        ft,
        mean("final_rotation_deg"),
        it / max(ot, 1e-12),
        it / max(ft, 1e-12),
    )


def _flight_task(
    args: tuple[
        PaperEvalConfig, tuple[Pose, ...], float, float, int, MeasurementNoise, LineResidual | None, bool
    ],
) -> tuple[FlightMetrics, FlightTrajectories | None]:
    config, gt, t, r, s, noise, lr, keep = args
    m, traj, _ = run_flight(config, gt, t, r, s, noise, lr)
    return m, traj if keep else None


def run_sweep(
    config: PaperEvalConfig,
    gt: Sequence[Pose],
    name: str,
    noise: MeasurementNoise,
    line_residual: LineResidual | None = None,
    keep_example: tuple[float, float] | None = None,
    progress: Callable[[str], None] | None = None,
    cells: Sequence[tuple[float, float]] | None = None,
    jobs: int = 1,
    show_progress: bool = False,
) -> tuple[SweepResult, FlightTrajectories | None]:
    """Cells (default: the whole grid) x seeds; optionally keep one cell's first-seed trajectories (Fig. 8).

    ``jobs`` > 1 runs flights in that many worker processes (results are identical: every flight is seeded).
    ``show_progress``: a bar of the sweep's flights on a terminal (:func:`companion.progress.progress`).
    """
    t0 = time.perf_counter()
    grid = (
        list(cells)
        if cells is not None
        else [(t, r) for t in config.translation_noise_m for r in config.rotation_noise_deg]
    )
    gt_t = tuple(gt)
    tasks = [
        (config, gt_t, t, r, s, noise, line_residual, keep_example == (t, r) and s == 0)
        for t, r in grid
        for s in range(config.seeds)
    ]
    flights: list[FlightMetrics] = []
    example: FlightTrajectories | None = None

    def record(m: FlightMetrics, traj: FlightTrajectories | None) -> None:
        nonlocal example
        flights.append(m)
        if traj is not None:
            example = traj
        if progress is not None:
            progress(
                f"{name}: {m.translation_noise_m:.3f} m {m.rotation_noise_deg:4.1f} deg seed {m.seed}: input "
                f"{m.input_translation_m:7.3f} m {m.input_rotation_deg:6.2f} deg -> online "
                f"{m.online_translation_m:.4f} m {m.online_rotation_deg:.3f} deg, final "
                f"{m.final_translation_m:.4f} m {m.final_rotation_deg:.3f} deg"
            )

    if jobs > 1 and len(tasks) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
            for m, traj in progress_bar(pool.map(_flight_task, tasks), len(tasks), name, show_progress):
                record(m, traj)
    else:
        for task in progress_bar(tasks, len(tasks), name, show_progress):
            record(*_flight_task(task))
    summary = tuple(_summarise(flights, t, r) for t, r in grid)
    lr = line_residual or config.graph.line_residual
    meas = Measurements.ERROR_FREE if noise.is_error_free else Measurements.REALISTIC
    return SweepResult(
        name, meas.value, lr.value, noise, summary, tuple(flights), time.perf_counter() - t0
    ), example


@dataclass(frozen=True)
class SolverAgreement:
    """iSAM2 vs the paper's batch Gauss-Newton on one flight (same factors, same association loop)."""

    n_keyframes: int
    translation_noise_m: float
    rotation_noise_deg: float
    max_online_translation_diff_m: float
    max_online_rotation_diff_deg: float
    max_final_translation_diff_m: float  # final (smoothed) positions, keyframe by keyframe
    final_rotation_error_diff_deg: float  # difference of the two mean final rotation errors
    isam2_solve_ms_p50: float
    isam2_solve_ms_p99: float
    batch_solve_ms_p50: float
    batch_solve_ms_p99: float
    batch_solve_ms_last: float
    isam2_final_translation_m: float
    batch_final_translation_m: float


def compare_solvers(
    config: PaperEvalConfig, gt: Sequence[Pose], sigma_t: float, sigma_r: float
) -> SolverAgreement:
    gt = list(gt[: config.batch_keyframes])
    mi, ti, ri = run_flight(config, gt, sigma_t, sigma_r, 0, MeasurementNoise())
    mb, tb, rb = run_flight(config, gt, sigma_t, sigma_r, 0, MeasurementNoise(), solver=BatchGaussNewton)
    on = np.array([a.T_world_body.distance_to(b.T_world_body) for a, b in zip(ri, rb, strict=True)])
    si = np.array([r.solve_time_s for r in ri]) * 1e3
    sb = np.array([r.solve_time_s for r in rb]) * 1e3
    return SolverAgreement(
        n_keyframes=len(gt),
        translation_noise_m=sigma_t,
        rotation_noise_deg=sigma_r,
        max_online_translation_diff_m=float(on[:, 0].max()),
        max_online_rotation_diff_deg=float(np.degrees(on[:, 1].max())),
        max_final_translation_diff_m=float(np.linalg.norm(ti.final_ned_m - tb.final_ned_m, axis=1).max()),
        final_rotation_error_diff_deg=abs(mi.final_rotation_deg - mb.final_rotation_deg),
        isam2_solve_ms_p50=float(np.percentile(si, 50)),
        isam2_solve_ms_p99=float(np.percentile(si, 99)),
        batch_solve_ms_p50=float(np.percentile(sb, 50)),
        batch_solve_ms_p99=float(np.percentile(sb, 99)),
        batch_solve_ms_last=float(sb[-1]),
        isam2_final_translation_m=mi.final_translation_m,
        batch_final_translation_m=mb.final_translation_m,
    )


# ---- the whole evaluation -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Goals:
    error_free_max_translation_m: float = 0.05
    error_free_max_rotation_deg: float = 0.2
    realistic_min_improvement: float = 10.0


@dataclass(frozen=True)
class PaperEvalResult:
    config: dict[str, Any]
    n_keyframes: int
    path_length_m: float
    sweeps: tuple[SweepResult, ...]
    agreement: SolverAgreement | None
    goals: dict[str, Any]
    figures: tuple[str, ...]
    wall_s: float


def evaluate_goals(sweeps: Sequence[SweepResult], goals: Goals = Goals()) -> dict[str, Any]:
    """Per sweep: whether every cell meets the paper-eval goals (online and final estimates)."""
    out: dict[str, Any] = {"targets": asdict(goals)}
    for s in sweeps:
        if s.measurements == Measurements.ERROR_FREE.value:
            ok_on = [
                c.online_translation_m <= goals.error_free_max_translation_m
                and c.online_rotation_deg <= goals.error_free_max_rotation_deg
                for c in s.cells
            ]
            ok_fi = [
                c.final_translation_m <= goals.error_free_max_translation_m
                and c.final_rotation_deg <= goals.error_free_max_rotation_deg
                for c in s.cells
            ]
        else:
            ok_on = [c.online_improvement >= goals.realistic_min_improvement for c in s.cells]
            ok_fi = [c.final_improvement >= goals.realistic_min_improvement for c in s.cells]
        out[s.name] = {
            "online_all_cells": bool(all(ok_on)),
            "final_all_cells": bool(all(ok_fi)),
            "online_cells_met": f"{sum(ok_on)}/{len(ok_on)}",
            "final_cells_met": f"{sum(ok_fi)}/{len(ok_fi)}",
        }
    return out


def _jsonable(x: Any) -> Any:
    if isinstance(x, Enum):
        return x.value
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if hasattr(x, "__dataclass_fields__"):
        return {k: _jsonable(getattr(x, k)) for k in x.__dataclass_fields__}
    return x


def run_paper_eval(
    config: PaperEvalConfig,
    out_dir: Path | None = None,
    progress: Callable[[str], None] | None = None,
    jobs: int = 1,
    show_progress: bool = False,
) -> PaperEvalResult:
    """Run the sweeps (error-free, realistic, optionally the other line residual) and the solver comparison.

    ``progress`` gets a line per flight; ``show_progress`` draws a bar of each sweep's flights on a terminal.

    Writes ``paper_eval.json``, ``fig7_<sweep>.png`` and ``fig8_paths.png`` into ``out_dir`` when given.
    """
    t0 = time.perf_counter()
    gt = inspection_keyframes(config)
    length = float(np.sum(np.linalg.norm(np.diff([p.t for p in gt], axis=0), axis=1)))
    log.info("paper eval: %d keyframes, %.0f m", len(gt), length)
    mid = (
        config.translation_noise_m[len(config.translation_noise_m) // 2],
        config.rotation_noise_deg[len(config.rotation_noise_deg) // 2],
    )
    sweeps: list[SweepResult] = []
    base_lr = config.graph.line_residual
    bar = show_progress
    s, example = run_sweep(
        config, gt, "error_free", MeasurementNoise(), None, mid, progress, jobs=jobs, show_progress=bar
    )
    sweeps.append(s)
    s_real, example_real = run_sweep(
        config, gt, "realistic", config.realistic, None, mid, progress, jobs=jobs, show_progress=bar
    )
    sweeps.append(s_real)
    if config.compare_line_residuals:
        other = (
            LineResidual.POINT_TO_LINE
            if base_lr is LineResidual.POINT_TO_POINT
            else LineResidual.POINT_TO_POINT
        )
        ts, rs = config.translation_noise_m, config.rotation_noise_deg
        diag = [(ts[i], rs[i]) for i in range(min(len(ts), len(rs)))]  # the grid's diagonal
        sweeps.append(
            run_sweep(
                config, gt, f"error_free_{other.value}", MeasurementNoise(), other, None, progress, diag, jobs, bar
            )[0]
        )
    agreement = compare_solvers(config, gt, *mid) if config.batch_keyframes > 0 else None
    goals = evaluate_goals(sweeps)
    figures: list[str] = []
    result = PaperEvalResult(
        config=_jsonable(config),
        n_keyframes=len(gt),
        path_length_m=length,
        sweeps=tuple(sweeps),
        agreement=agreement,
        goals=goals,
        figures=(),
        wall_s=0.0,
    )
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        for sw in sweeps:
            figures.append(str(plot_fig7(sw, out_dir / f"fig7_{sw.name}.png")))
        if example is not None:
            figures.append(
                str(
                    plot_fig8(
                        example, out_dir / "fig8_paths.png", f"error-free, {mid[0]} m / {mid[1]} deg per node"
                    )
                )
            )
        if example_real is not None:
            figures.append(
                str(
                    plot_fig8(
                        example_real,
                        out_dir / "fig8_paths_realistic.png",
                        f"realistic noise, {mid[0]} m / {mid[1]} deg per node",
                    )
                )
            )
    result = replace(result, figures=tuple(figures), wall_s=time.perf_counter() - t0)
    if out_dir is not None:
        (out_dir / "paper_eval.json").write_text(json.dumps(_jsonable(result), indent=1))
    return result


# ---- figures ----------------------------------------------------------------------------------------------
def plot_fig7(sweep: SweepResult, path: Path) -> Path:
    """Pre/post-optimisation error vs per-node noise, in the style of the paper's Fig. 7."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ts = sorted({c.translation_noise_m for c in sweep.cells})
    rs = sorted({c.rotation_noise_deg for c in sweep.cells})
    cell = {(c.translation_noise_m, c.rotation_noise_deg): c for c in sweep.cells}
    fig, (ax_r, ax_t) = plt.subplots(2, 1, figsize=(7, 8))
    cmap = plt.get_cmap("viridis")
    for j, t in enumerate(ts):
        col = cmap(j / max(len(ts) - 1, 1))
        rr = [r for r in rs if (t, r) in cell]
        ax_r.plot(rr, [cell[(t, r)].input_rotation_deg for r in rr], "--", color=col, label=f"pre, {t} m")
        ax_r.plot(rr, [cell[(t, r)].final_rotation_deg for r in rr], "-o", color=col, label=f"post, {t} m")
    for j, r in enumerate(rs):
        col = cmap(j / max(len(rs) - 1, 1))
        tt = [t for t in ts if (t, r) in cell]
        ax_t.plot(tt, [cell[(t, r)].input_translation_m for t in tt], "--", color=col, label=f"pre, {r} deg")
        ax_t.plot(tt, [cell[(t, r)].final_translation_m for t in tt], "-o", color=col, label=f"post, {r} deg")
    ax_r.set(xlabel="rotation noise per node (deg)", ylabel="mean rotation error (deg)", yscale="log")
    ax_t.set(xlabel="translation noise per node (m)", ylabel="mean translation error (m)", yscale="log")
    ax_r.set_title(f"{sweep.name}: pre (dashed) / post (solid) optimisation")
    for ax in (ax_r, ax_t):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_fig8(traj: FlightTrajectories, path: Path, title: str) -> Path:
    """GT (blue), input (red) and optimised (green) paths in 3D, as the paper's Fig. 8 (NED shown z-up)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    for p, col, lab, lw, alpha in (
        (traj.gt_ned_m, "tab:blue", "ground truth", 3.5, 0.45),  # wide: the optimised path lies on it
        (traj.input_ned_m, "tab:red", "GPS/IMU input", 1.2, 1.0),
        (traj.final_ned_m, "tab:green", "optimised", 1.2, 1.0),
    ):
        ax.plot(p[:, 1], p[:, 0], -p[:, 2], color=col, label=lab, lw=lw, alpha=alpha)
    ax.set(xlabel="east (m)", ylabel="north (m)", zlabel="up (m)", title=title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = [
    "FlightMetrics",
    "MeasurementNoise",
    "PaperEvalConfig",
    "PaperEvalResult",
    "REALISTIC_NOISE",
    "compare_solvers",
    "corrupt_projection",
    "evaluate_goals",
    "inspection_keyframes",
    "progressive_error_poses",
    "quick_config",
    "run_flight",
    "run_paper_eval",
    "run_sweep",
]
