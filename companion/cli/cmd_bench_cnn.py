"""Benchmark skeleton CNN latency (p50/p99), torch vs ONNX Runtime, batch 1 at the model resolution.

With ``--session LOG.mcap``: the whole keyframe's latency breakdown on a recorded session instead
(:mod:`companion.app.bench_keyframe`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from companion.perception import SHIPPED_MODEL

HELP = __doc__.splitlines()[0] if __doc__ else ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, default=SHIPPED_MODEL, help="checkpoint (default: the shipped model)")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    parser.add_argument("--threads", type=int, default=2, help="intra-op threads of both backends")
    parser.add_argument("--iterations", type=int, default=100, help="timed inferences per backend")
    parser.add_argument("--warmup", type=int, default=10, help="untimed inferences first")
    parser.add_argument("--session", type=Path, default=None,
                        help="instead: the whole keyframe's latency breakdown (prior, CNN, search, graph) on this "
                             "recorded session's frames, baseline config against --set (companion.app.bench_keyframe)")
    parser.add_argument("--config", type=Path, default=None,
                        help="with --session: the baseline config (default: the recorded run's)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="with --session: the candidate's override of the baseline (repeatable, TOML value)")
    parser.add_argument("--frames", type=int, default=None, help="with --session: only the first N frames")


def run(args: argparse.Namespace) -> int:
    if args.session is not None:
        return _run_session(args)
    from companion.perception.bench import bench_to_json

    r = bench_to_json(args.model, args.out, threads=args.threads, warmup=args.warmup, iterations=args.iterations)
    W, H = r["input_size"]
    print(f"skeleton CNN {W}x{H}, {r['params']} params, {r['gmacs']:.2f} GMAC, {r['threads']} threads")
    for name, t in r["backends"].items():
        print(f"  {name:6s} p50 {t['p50_ms']:6.1f} ms   p99 {t['p99_ms']:6.1f} ms")
    print(
        f"  torch/onnx p50 ratio {r['torch_over_onnx_p50']:.2f}; input prep {r['prepare_p50_ms']:.2f} ms; "
        f"max |torch-onnx| {r['max_abs_diff_torch_onnx']:.1e}"
    )
    return 0


def _run_session(args: argparse.Namespace) -> int:
    import json

    from companion.app.bench_keyframe import bench_keyframes, format_report

    r = bench_keyframes(args.session, args.config, args.set, args.frames)
    print(format_report(r))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(r, indent=2), encoding="utf-8")
    return 0
