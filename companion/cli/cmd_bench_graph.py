"""Benchmark the pose graph: time per keyframe update vs flight length (iSAM2, fixed-lag, batch GN), JSON
out."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = __doc__.splitlines()[0] if __doc__ else ""


def _sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--sizes must be comma-separated integers, got {text!r}") from exc
    if not sizes or min(sizes) < 2:
        raise argparse.ArgumentTypeError(f"--sizes must be integers >= 2, got {text!r}")
    return sizes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", type=_sizes, default=(100, 1000, 3600), help="flight lengths in keyframes")
    parser.add_argument("--out", type=Path, help="write the results as JSON to this file")
    parser.add_argument("--solvers", default="isam2,fixed_lag,batch", help="comma-separated subset")
    parser.add_argument(
        "--fixed-lag", type=int, default=50, help="fixed-lag window in keyframes (default 50)"
    )
    parser.add_argument(
        "--batch-full-max", type=int, default=100, help="run batch GN on whole flights up to this length"
    )
    parser.add_argument(
        "--batch-tail", type=int, default=2, help="longer flights: time batch GN on their last N keyframes"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic flights and their GPS/IMU error")
    parser.add_argument(
        "--gps-error",
        choices=("autopilot", "chain"),
        default="autopilot",
        help="synthetic GPS/IMU error: the model the graph assumes (default), or the 1 deg/keyframe stress chain",
    )


def run(args: argparse.Namespace) -> int:
    from companion.tools.bench_graph import BenchGraphConfig, BenchRun, GpsErrorModel, run_bench_graph

    cfg = BenchGraphConfig(
        sizes=args.sizes,
        solvers=tuple(s.strip() for s in args.solvers.split(",") if s.strip()),
        fixed_lag_keyframes=args.fixed_lag,
        batch_full_max=args.batch_full_max,
        batch_tail=args.batch_tail,
        seed=args.seed,
        gps_error=GpsErrorModel(args.gps_error),
    )
    print(
        f"{'solver':10s} {'keyframes':>9s} {'timed':>6s} {'p50 ms':>8s} {'p99 ms':>8s} {'cpu p50':>8s} "
        f"{'cpu p99':>8s} {'peak MiB':>9s}"
    )

    def show(r: BenchRun) -> None:
        tail = " (last keyframes only)" if r.mode == "tail" else ""
        print(
            f"{r.solver:10s} {r.size:9d} {r.timed_keyframes:6d} {r.p50_ms:8.2f} {r.p99_ms:8.2f} "
            f"{r.cpu_p50_ms:8.2f} {r.cpu_p99_ms:8.2f} {r.peak_rss_mib:9.1f}{tail}",
            flush=True,
        )

    report = run_bench_graph(cfg, args.out, progress=show)
    for k, v in report["ratios"].items():
        print(f"  {k}: {v:.2f}")
    g = report["goal"]
    if "isam2_p99_ms_at_largest" in g:
        print(
            f"  iSAM2 p99 at {max(cfg.sizes)} keyframes: {g['isam2_p99_ms_at_largest']:.2f} ms wall, "
            f"{g['isam2_cpu_p99_ms_at_largest']:.2f} ms CPU (target 10 ms)"
        )
    if args.out:
        print(f"  wrote {args.out}")
    return 0
