"""Benchmark active search: time per keyframe (all points + all line samples) at 320x240, JSON out.

Heatmaps are rendered from a known camera pose around a default turbine; the search starts from a
perturbed pose (GPS/IMU-like error) as in flight. Several views are cycled; a warm-up runs first.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

HELP = "Benchmark active search: time per keyframe (all points + all line samples) at 320x240, JSON out."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, help="write the results as JSON to this file")
    parser.add_argument("--iterations", type=int, default=500, help="timed searches (default 500)")
    parser.add_argument("--warmup", type=int, default=50, help="untimed searches first (default 50)")
    parser.add_argument("--width", type=int, default=320, help="heatmap width, px")
    parser.add_argument("--height", type=int, default=240, help="heatmap height, px")
    parser.add_argument("--seed", type=int, default=0, help="seed of the perturbed prior poses")


def bench_search(
    iterations: int = 500, warmup: int = 50, width_px: int = 320, height_px: int = 240, seed: int = 0
) -> dict[str, object]:
    """Run the benchmark and return its results (times in milliseconds)."""
    from companion.core.camera import CameraIntrinsics
    from companion.core.frames import look_at
    from companion.core.heatmaps import perturb_pose, project_skeleton, render_heatmaps
    from companion.core.search import SearchConfig, find_correspondences
    from companion.core.skeleton import TurbineModel
    from companion.errors import ValidationError

    if iterations < 1 or warmup < 0:
        raise ValidationError(f"iterations must be >= 1 and warmup >= 0, got {iterations}, {warmup}")
    rng = np.random.default_rng(seed)
    cam = CameraIntrinsics.from_fov(width_px, height_px, 70.0)
    turbine = TurbineModel(nacelle_yaw_deg=180.0, rotor_phase_deg=25.0)
    config = SearchConfig()
    skeleton = turbine.skeleton(config.s_tower, config.s_hub, config.s_blade)
    cases = []
    for k in range(8):  # views from 80 to 190 m, different bearings and heights
        ang = np.radians(-40.0 + 11.0 * k)
        dist = 80.0 + 15.0 * k
        eye = [-dist * np.cos(ang), dist * np.sin(ang), -40.0 - 3.0 * k]
        T = look_at(eye, [0.0, 0.0, -55.0])
        heat = render_heatmaps(project_skeleton(cam, T, skeleton))
        cases.append((heat, perturb_pose(T, rng, 1.0, 1.0)))
    for i in range(warmup):
        heat, Tp = cases[i % len(cases)]
        find_correspondences(heat, cam, Tp, skeleton, config)
    times_ms = np.empty(iterations)
    n_pts, n_lines = [], []
    for i in range(iterations):
        heat, Tp = cases[i % len(cases)]
        t0 = time.perf_counter_ns()
        c = find_correspondences(heat, cam, Tp, skeleton, config)
        times_ms[i] = (time.perf_counter_ns() - t0) * 1e-6
        n_pts.append(c.n_points)
        n_lines.append(c.n_lines)
    return {
        "benchmark": "search",
        "width_px": width_px,
        "height_px": height_px,
        "iterations": iterations,
        "warmup": warmup,
        "views": len(cases),
        "line_samples_searched": int(len(skeleton.line_samples()[0])),
        "config": asdict(config),
        "mean_points_found": float(np.mean(n_pts)),
        "mean_line_matches_found": float(np.mean(n_lines)),
        "p50_ms": float(np.percentile(times_ms, 50)),
        "p99_ms": float(np.percentile(times_ms, 99)),
        "mean_ms": float(times_ms.mean()),
        "min_ms": float(times_ms.min()),
        "python": platform.python_version(),
        "machine": platform.machine(),
    }


def run(args: argparse.Namespace) -> int:
    result = bench_search(args.iterations, args.warmup, args.width, args.height, args.seed)
    print(
        f"search {result['width_px']}x{result['height_px']}: p50 {result['p50_ms']:.3f} ms, "
        f"p99 {result['p99_ms']:.3f} ms per keyframe ({result['iterations']} runs, "
        f"{result['mean_points_found']:.1f} points + {result['mean_line_matches_found']:.1f} line matches)"
    )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {args.out}")
    return 0
