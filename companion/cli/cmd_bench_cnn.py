"""Benchmark skeleton CNN latency (p50/p99), torch vs ONNX Runtime, batch 1 at the model resolution."""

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


def run(args: argparse.Namespace) -> int:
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
