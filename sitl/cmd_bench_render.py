"""Benchmark the synthetic camera: images/s on one core at 320x240 and 640x480 (JSON out).

Example: ``sitl bench-render --out out/bench_render.json``. Speed goal: >= 50 images/s at 320x240.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

# One core: set before numpy / OpenCV load their thread pools (the dispatcher imports this module first).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=None, help="write the results to this JSON file")
    parser.add_argument("--scenes", type=int, default=60, help="sampled scenes per size (default 60)")
    parser.add_argument("--repeats", type=int, default=2, help="passes over the scenes (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    parser.add_argument(
        "--detailed", action="store_true", help="also render the same scenes with the detailed turbine style"
    )
    parser.add_argument(
        "--close-fraction", type=float, default=0.0, help="share of close-range (5-20 m) views (default 0)"
    )
    parser.add_argument("--sizes", default="320x240,640x480", help="image sizes, WxH comma-separated")


def run(args: argparse.Namespace) -> int:
    import json

    from companion.errors import ValidationError
    from sitl.gallery import benchmark_render

    try:
        sizes = tuple((int(a), int(b)) for a, b in (t.lower().split("x") for t in args.sizes.split(",")))
    except ValueError:
        raise ValidationError(f"--sizes must look like 320x240,640x480, got {args.sizes!r}") from None
    res = benchmark_render(sizes=sizes, n_scenes=args.scenes, repeats=args.repeats, seed=args.seed,
                           detailed=args.detailed, close_fraction=args.close_fraction)
    for size, entry in res["results"].items():
        full, geo = entry["full"], entry["render_only"]
        print(
            f"{size}: {full['images_per_s']:.1f} images/s full ({full['mean_ms']:.1f} ms, p90 {full['p90_ms']:.1f};"
            f" CPU time {full['cpu_images_per_s']:.1f}/s), {geo['images_per_s']:.1f} images/s without camera effects"
        )
    print(f"(one core; load average {res['load_average_1min']} on {res['cpu_count']} CPUs)")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2), encoding="utf-8")
        print(f"-> {args.out}")
    return 0
