"""Scaling benchmark of the pose graph: time per keyframe update vs flight length, iSAM2 / fixed-lag / batch
GN.

Synthetic flights (no rendering, so only the graph is timed): keyframes every 0.75 m on a climbing orbit
around a turbine at 35 m from the tower, the camera aimed at the tower/rotor; each keyframe's correspondences
are the true projections of the skeleton points and line samples (s^t=30, s^h=3, s^b=20) plus 0.5 px noise.
The GPS/IMU poses follow the error model the graph assumes (:class:`GpsErrorModel`, ``autopilot``): position
a random walk of 0.05 m per keyframe, heading a random walk of 0.1 deg per keyframe (gyro-integrated), roll and
pitch a bounded 0.2 deg wander (accelerometer-levelled, like ``sitl.gps_imu_error``). ``chain`` is the model of
the first version of this benchmark, 0.05 m / 1 deg of relative-motion error per keyframe on all three rotation
axes: its tilt random-walks by tens of degrees, which the graph's tilt factor then trusts, so the estimate
fights its own priors (metres off the ground truth) and iSAM2 relinearises every pose in its window at every
update: a stress case, not a flight. ``measure()`` is cheap
and its time is excluded: "update" = everything :meth:`~companion.core.graph.KeyframeEstimator.add_keyframe`
does besides it (factor building, 1 + ``reassociation_iterations`` solver updates, the marginal covariance).

Each (solver, flight length) runs in its own child process (``spawn``) so that its peak resident memory
(``ru_maxrss``) is its own; memory is reported as the peak and as the growth over the process after imports.
The batch Gauss-Newton solver (the paper's) re-solves the whole graph after every update, so its cost grows
with the flight: it is run on whole flights up to ``batch_full_max`` keyframes; for longer flights the graph
is built by iSAM2 and the batch solver then times the last ``batch_tail`` keyframes of the flight (same
factors, warm start from the iSAM2 solution), which is what each of its updates costs at that length.
"""

from __future__ import annotations

import gc
import json
import logging
import multiprocessing as mp
import os
import platform
import queue
import resource
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.camera import CameraIntrinsics, project_points
from companion.core.frames import CameraMount, Pose, look_at, so3_exp
from companion.core.graph import GraphConfig
from companion.core.search import Correspondences
from companion.core.skeleton import TurbineModel
from companion.errors import ConfigError

log = logging.getLogger(__name__)

SOLVERS = ("isam2", "fixed_lag", "batch")
_MOUNT = CameraMount()
_CAM = CameraIntrinsics.from_fov(320, 240, 90.0)


class GpsErrorModel(Enum):
    """How the synthetic GPS/IMU poses err (see the module docstring)."""

    AUTOPILOT = "autopilot"
    CHAIN = "chain"


@dataclass(frozen=True)
class BenchGraphConfig:
    sizes: tuple[int, ...] = (100, 1000, 3600)
    solvers: tuple[str, ...] = SOLVERS
    fixed_lag_keyframes: int = 50
    batch_full_max: int = 100
    batch_tail: int = 2
    seed: int = 0
    gps_error: GpsErrorModel = GpsErrorModel.AUTOPILOT
    graph: GraphConfig = field(default_factory=GraphConfig)

    def __post_init__(self) -> None:
        if not self.sizes or min(self.sizes) < 2:
            raise ConfigError(f"bench-graph sizes must be >= 2, got {self.sizes}")
        bad = [s for s in self.solvers if s not in SOLVERS]
        if bad:
            raise ConfigError(f"bench-graph: unknown solvers {bad}; choose from {SOLVERS}")
        if self.batch_tail < 1 or self.batch_full_max < 2 or self.fixed_lag_keyframes < 2:
            raise ConfigError("bench-graph: batch_tail >= 1, batch_full_max >= 2, fixed_lag_keyframes >= 2")


@dataclass(frozen=True)
class BenchRun:
    """Timing of one solver on one flight length (milliseconds; memory in MiB)."""

    solver: str
    size: int
    timed_keyframes: int
    mode: str  # "full" or "tail"
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float
    mean_ms: float
    cpu_p50_ms: float
    cpu_p99_ms: float
    total_s: float
    peak_rss_mib: float
    rss_growth_mib: float
    #: Python garbage collections during the timed keyframes (all generations) and the longest one (ms). The
    #: harness leaves the collector as it is (no gc.freeze(), default thresholds), as the estimator does.
    gc_collections: int = 0
    gc_max_pause_ms: float = 0.0


# ---- synthetic flight ---------------------------------------------------------------------------------
def synthetic_flight(
    n: int, seed: int = 0, gps_error: GpsErrorModel = GpsErrorModel.AUTOPILOT
) -> tuple[list[Pose], list[Pose], list[Callable[[Pose], Correspondences]]]:
    """(ground truth, GPS/IMU poses, measure functions) of an ``n``-keyframe orbiting flight (see module
    doc)."""
    turbine = TurbineModel()
    skeleton = turbine.skeleton(s_tower=30, s_hub=3, s_blade=20)
    rng = np.random.default_rng(seed)
    radius, step = 35.0, 0.75
    gt: list[Pose] = []
    for i in range(n):
        s = i * step
        ang = s / radius
        alt = 20.0 + 50.0 * (0.5 - 0.5 * np.cos(2 * np.pi * s / 600.0))
        eye = np.array([radius * np.cos(ang), radius * np.sin(ang), -alt])
        target = np.array([0.0, 0.0, -min(alt + 10.0, 75.0)])
        gt.append(look_at(eye, target) @ _MOUNT.T_body_cam.inverse())
    if gps_error is GpsErrorModel.CHAIN:
        gps = [gt[0]]
        for i in range(1, n):
            err = Pose(
                so3_exp(rng.normal(0.0, np.radians(1.0) / np.sqrt(3), 3)), rng.normal(0.0, 0.05 / np.sqrt(3), 3)
            )
            gps.append(gps[-1] @ (gt[i - 1].inverse() @ gt[i]) @ err)
    else:
        gps = _autopilot_poses(gt, rng)
    measures = [_projection_measure(T, skeleton, rng) for T in gt]
    return gt, gps, measures


def _autopilot_poses(gt: list[Pose], rng: np.random.Generator) -> list[Pose]:
    """GPS/IMU poses ``(R_err R, t + drift)``: drift and heading random walks, bounded tilt (world frame)."""
    n = len(gt)
    drift = np.cumsum(rng.normal(0.0, 0.05 / np.sqrt(3), (n, 3)), axis=0)
    yaw = np.cumsum(rng.normal(0.0, np.radians(0.1), n))
    a, tilt_sigma = 0.95, np.radians(0.2)  # AR(1): stationary 0.2 deg, ~0.06 deg per keyframe
    tilt = np.zeros((n, 2))
    tilt[0] = rng.normal(0.0, tilt_sigma, 2)
    for i in range(1, n):
        tilt[i] = a * tilt[i - 1] + np.sqrt(1.0 - a * a) * rng.normal(0.0, tilt_sigma, 2)
    drift -= drift[0]
    yaw -= yaw[0]
    tilt -= tilt[0]  # the first keyframe (the prior) exact, as in the chain model
    out = []
    for i, T in enumerate(gt):
        R_err = so3_exp(np.array([0.0, 0.0, yaw[i]])) @ so3_exp(np.array([tilt[i, 0], tilt[i, 1], 0.0]))
        out.append(Pose(R_err @ T.R, T.t + drift[i]))
    return out


def _projection_measure(
    T_gt: Pose, skeleton: Any, rng: np.random.Generator
) -> Callable[[Pose], Correspondences]:
    T_cam_world = (T_gt @ _MOUNT.T_body_cam).inverse()
    pts = skeleton.points_ned_m
    ls, li, _ = skeleton.line_samples()
    pp, pl = project_points(_CAM, T_cam_world, pts), project_points(_CAM, T_cam_world, ls)
    okp, okl = pp.in_image, pl.in_image
    up = pp.uv_px[okp] + rng.normal(0.0, 0.5, (int(okp.sum()), 2))
    ul = pl.uv_px[okl] + rng.normal(0.0, 0.5, (int(okl.sum()), 2))
    ends = skeleton.line_endpoints_ned_m
    d = ((ends[:, 1] - ends[:, 0]) @ T_cam_world.R.T)[li[okl]]
    pc = T_cam_world.apply(ls[okl])
    z = pc[:, 2:3]
    tan = (d[:, :2] * z - pc[:, :2] * d[:, 2:3]) / z**2
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    normals = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
    c = Correspondences(
        np.nonzero(okp)[0], pts[okp], pp.uv_px[okp], up, np.ones(int(okp.sum())),
        li[okl], ls[okl], pl.uv_px[okl], ul, normals, np.ones(int(okl.sum())),
    )  # fmt: skip

    def measure(_: Pose) -> Correspondences:
        return c

    return measure


# ---- one run (child process) ---------------------------------------------------------------------------
def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _current_rss_mib() -> float:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:  # pragma: no cover - non-Linux
        return _rss_mib()


def run_one(solver: str, size: int, config: BenchGraphConfig) -> BenchRun:
    """Time one solver on one synthetic flight (call in a fresh process for a meaningful peak memory)."""
    import dataclasses

    import gtsam  # noqa: F401  (import cost and baseline memory before the measurement)

    from companion.core.graph import BatchGaussNewton, KeyframeEstimator

    gt, gps, measures = synthetic_flight(size, config.seed, config.gps_error)
    base_rss = _current_rss_mib()
    cfg = config.graph
    wall: list[float] = []
    cpu: list[float] = []

    def timed(est: Any, i: int) -> None:
        gc.callbacks.append(on_gc)
        c0 = time.process_time()
        r = est.add_keyframe(i * 500_000, gps[i], measures[i])
        c1 = time.process_time()
        gc.callbacks.remove(on_gc)
        wall.append(r.solve_time_s)
        cpu.append(max(c1 - c0 - r.measure_time_s, 0.0))

    gc_pauses: list[float] = []
    gc_start = [0.0]

    def on_gc(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            gc_start[0] = time.perf_counter()
        else:
            gc_pauses.append(time.perf_counter() - gc_start[0])

    t0 = time.perf_counter()
    mode = "full"
    if solver == "batch" and size > config.batch_full_max:
        mode = "tail"
        est: Any = KeyframeEstimator(_CAM, _MOUNT.T_body_cam, cfg)
        n_build = size - config.batch_tail
        for i in range(n_build):
            est.add_keyframe(i * 500_000, gps[i], measures[i])
        batch = BatchGaussNewton.from_estimator(est)
        t0 = time.perf_counter()
        for i in range(n_build, size):
            timed(batch, i)
    else:
        if solver == "isam2":
            est = KeyframeEstimator(_CAM, _MOUNT.T_body_cam, cfg)
        elif solver == "fixed_lag":
            est = KeyframeEstimator(
                _CAM,
                _MOUNT.T_body_cam,
                dataclasses.replace(cfg, fixed_lag_keyframes=config.fixed_lag_keyframes),
            )
        else:
            est = BatchGaussNewton(_CAM, _MOUNT.T_body_cam, cfg)
        for i in range(size):
            timed(est, i)
    total = time.perf_counter() - t0
    w, c = np.array(wall) * 1e3, np.array(cpu) * 1e3
    return BenchRun(
        solver=solver,
        size=size,
        timed_keyframes=len(w),
        mode=mode,
        p50_ms=float(np.percentile(w, 50)),
        p90_ms=float(np.percentile(w, 90)),
        p99_ms=float(np.percentile(w, 99)),
        max_ms=float(w.max()),
        mean_ms=float(w.mean()),
        cpu_p50_ms=float(np.percentile(c, 50)),
        cpu_p99_ms=float(np.percentile(c, 99)),
        total_s=total,
        peak_rss_mib=_rss_mib(),
        rss_growth_mib=max(_rss_mib() - base_rss, 0.0),
        gc_collections=len(gc_pauses),
        gc_max_pause_ms=max(gc_pauses, default=0.0) * 1e3,
    )


def _child(solver: str, size: int, config: BenchGraphConfig, out_q: Any) -> None:
    try:
        out_q.put(("ok", asdict(run_one(solver, size, config))))
    except BaseException as exc:  # report to the parent rather than die silently
        out_q.put(("error", f"{type(exc).__name__}: {exc}"))


def run_in_child(solver: str, size: int, config: BenchGraphConfig) -> BenchRun:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    p = ctx.Process(target=_child, args=(solver, size, config, q))
    p.start()
    status, payload = "error", "child process exited without a result"
    while True:
        try:
            status, payload = q.get(timeout=1.0)
            break
        except queue.Empty:
            if not p.is_alive():
                break
    p.join()
    if status != "ok" or not isinstance(payload, dict):
        raise ConfigError(f"bench-graph {solver} at {size} keyframes failed: {payload}")
    return BenchRun(**payload)


# ---- the benchmark --------------------------------------------------------------------------------------
def run_bench_graph(
    config: BenchGraphConfig, out: Path | None = None, progress: Callable[[BenchRun], None] | None = None
) -> dict[str, Any]:
    """All (solver, size) runs, each in a child process; returns (and optionally writes) the JSON report."""
    runs: list[BenchRun] = []
    t0 = time.perf_counter()
    for size in config.sizes:
        for solver in config.solvers:
            r = run_in_child(solver, size, config)
            runs.append(r)
            if progress is not None:
                progress(r)
    by = {(r.solver, r.size): r for r in runs}
    smallest, largest = min(config.sizes), max(config.sizes)
    ratios: dict[str, Any] = {}
    for s in config.solvers:
        if (s, smallest) in by and (s, largest) in by:
            ratios[f"{s}_p50_{largest}_over_{smallest}"] = by[(s, largest)].p50_ms / by[(s, smallest)].p50_ms
            ratios[f"{s}_p99_{largest}_over_{smallest}"] = by[(s, largest)].p99_ms / by[(s, smallest)].p99_ms
    for size in config.sizes:
        if ("batch", size) in by and ("isam2", size) in by:
            ratios[f"batch_over_isam2_p50_at_{size}"] = (
                by[("batch", size)].p50_ms / by[("isam2", size)].p50_ms
            )
    goal: dict[str, Any] = {"isam2_p99_ms_target": 10.0}
    if ("isam2", largest) in by:
        goal["isam2_p99_ms_at_largest"] = by[("isam2", largest)].p99_ms
        goal["isam2_cpu_p99_ms_at_largest"] = by[("isam2", largest)].cpu_p99_ms
        goal["met_wall"] = by[("isam2", largest)].p99_ms <= 10.0
        goal["met_cpu"] = by[("isam2", largest)].cpu_p99_ms <= 10.0
    report = {
        "benchmark": "bench-graph",
        "description": (__doc__ or "").strip().splitlines()[0],
        "config": {
            "sizes": list(config.sizes),
            "solvers": list(config.solvers),
            "fixed_lag_keyframes": config.fixed_lag_keyframes,
            "batch_full_max": config.batch_full_max,
            "batch_tail": config.batch_tail,
            "seed": config.seed,
            "gps_error": config.gps_error.value,
            "gc": "untouched: no gc.freeze() or threshold change in the harness or the estimator",
            "graph": {k: (v.value if hasattr(v, "value") else v) for k, v in asdict(config.graph).items()},
        },
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_avg_1m_at_end": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        },
        "runs": [asdict(r) for r in runs],
        "ratios": ratios,
        "goal": goal,
        "wall_s": time.perf_counter() - t0,
    }
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=1))
    return report
