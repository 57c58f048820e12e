"""Benchmark heatmap rendering: all 7 label (sigma 5) and prior (sigma 20) channels at 320x240; JSON out."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--iterations", type=int, default=300, help="timed renders per heatmap kind")
    parser.add_argument("--width", type=int, default=320, help="heatmap width, px")
    parser.add_argument("--height", type=int, default=240, help="heatmap height, px")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")


def bench_heatmaps(iterations: int = 300, width: int = 320, height: int = 240) -> dict[str, object]:
    """Median/p99 ms per 7-channel stack over whole and close partial views, after a warm-up."""
    import time

    import numpy as np

    from companion.core.camera import CameraIntrinsics
    from companion.core.frames import look_at
    from companion.core.heatmaps import LABEL_SIGMA_PX, PRIOR_SIGMA_PX, project_skeleton, render_heatmaps
    from companion.core.skeleton import TurbineModel

    cam = CameraIntrinsics.from_fov(width, height, 70.0)
    sk = TurbineModel(nacelle_yaw_deg=180.0).skeleton()
    views = [
        look_at([-150.0, 20.0, -50.0], [0.0, 0.0, -55.0]),  # whole turbine
        look_at([-15.0, 3.0, -40.0], [0.0, 0.0, -40.0]),  # tower only
        look_at([-20.0, 0.0, -85.0], [0.0, 0.0, -80.0]),  # hub close-up
    ]
    projs = [project_skeleton(cam, T, sk) for T in views]
    out: dict[str, object] = {"width_px": width, "height_px": height, "iterations": iterations}
    for name, sigma in (("labels_sigma5", LABEL_SIGMA_PX), ("priors_sigma20", PRIOR_SIGMA_PX)):
        for p in projs:  # warm-up
            render_heatmaps(p, sigma)
        ms = []
        for i in range(iterations):
            t = time.perf_counter()
            render_heatmaps(projs[i % len(projs)], sigma)
            ms.append((time.perf_counter() - t) * 1e3)
        out[name] = {"p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99))}
    t = time.perf_counter()
    for i in range(iterations):
        project_skeleton(cam, views[i % len(views)], sk)
    out["projection_ms"] = (time.perf_counter() - t) / iterations * 1e3
    return out


def run(args: argparse.Namespace) -> int:
    res = bench_heatmaps(args.iterations, args.width, args.height)
    for k in ("labels_sigma5", "priors_sigma20"):
        v = res[k]
        assert isinstance(v, dict)
        print(f"{k:16s} p50 {v['p50_ms']:.2f} ms  p99 {v['p99_ms']:.2f} ms  (7 channels, {args.width}x{args.height})")
    print(f"{'projection':16s} {res['projection_ms']:.3f} ms")
    if args.out:
        args.out.write_text(json.dumps(res, indent=2))
    return 0
