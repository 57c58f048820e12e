"""Latency benchmark of the skeleton CNN: torch vs ONNX Runtime at the shipped resolution, batch 1.

Both backends run the same prepared input (frame resize and prior stacking excluded, measured separately
as ``prepare``) after a warm-up; p50 / p99 over ``iterations`` runs, and the torch/ONNX p50 ratio.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.perception.inference import Backend, SkeletonNet
from companion.perception.model import count_macs, count_parameters


@dataclass(frozen=True)
class BackendTiming:
    backend: str
    p50_ms: float
    p99_ms: float
    mean_ms: float
    iterations: int


def _time(fn: Callable[[], object], warmup: int, iterations: int) -> NDArray[np.float64]:
    for _ in range(warmup):
        fn()
    ts = np.empty(iterations)
    for i in range(iterations):
        t = time.perf_counter()
        fn()
        ts[i] = time.perf_counter() - t
    return ts * 1e3


def bench(model_path: Path, threads: int = 2, warmup: int = 10, iterations: int = 100, seed: int = 0) -> dict[str, Any]:
    """Run the benchmark; returns a JSON-able dict (timings in ms)."""
    import torch

    nets = {b: SkeletonNet(model_path, b, threads) for b in (Backend.TORCH, Backend.ONNX)}
    net = nets[Backend.TORCH]
    W, H = net.input_size
    rng = np.random.default_rng(seed)
    frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    prior = rng.random((7, H, W), dtype=np.float32)
    x = net.prepare(frame, prior)
    prep = _time(lambda: net.prepare(frame, prior), 3, 30)
    out: dict[str, Any] = {"model": str(model_path), "input_size": [W, H], "threads": threads}
    timings = {}
    for b, n in nets.items():
        ts = _time(partial(n.run_prepared, x), warmup, iterations)
        timings[b.value] = BackendTiming(
            b.value, float(np.percentile(ts, 50)), float(np.percentile(ts, 99)), float(ts.mean()), iterations
        )
    diff = float(np.abs(nets[Backend.TORCH].run_prepared(x) - nets[Backend.ONNX].run_prepared(x)).max())
    assert net._torch_model is not None
    out |= {
        "backends": {k: asdict(v) for k, v in timings.items()},
        "torch_over_onnx_p50": timings["torch"].p50_ms / timings["onnx"].p50_ms,
        "prepare_p50_ms": float(np.percentile(prep, 50)),
        "max_abs_diff_torch_onnx": diff,
        "params": count_parameters(net._torch_model),
        "gmacs": count_macs(net._torch_model) / 1e9,
        "goal_p50_ms": 25.0,
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "torch": torch.__version__,
            "load_avg_1min": os.getloadavg()[0],
        },
    }
    return out


def bench_to_json(model_path: Path, out: Path | None, **kw: Any) -> dict[str, Any]:
    res = bench(model_path, **kw)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2), encoding="utf-8")
    return res
