"""A/B of ONNX Runtime session options for the skeleton CNN, in one process (issue 23's latency budget).

Every variant is a session of the same exported graph (the shipped checkpoint's, ``export_bytes_cached``); the
baseline is the app's own session (:class:`~companion.perception.onnx_backend.OnnxSkeletonModel`). Variants run
interleaved run by run (rotating order) on the same prepared input, so all see the same machine load; per variant
the wall time p50 / p99 and the process CPU time per run (every thread: ONNX Runtime's intra-op pool included) and
both as ratios to the baseline. Optionally a busy Python thread beside (``--busy``): the live app's event loop and
recorder hold a core part of the time, and a 2-thread parallel region then waits for its slower thread.

    python -m companion.tools.bench_ort --runs 200 --out results/latency/latency_bench_ort.json [--busy]
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Variant:
    name: str
    intra_op_threads: int = 2
    graph_optimization: str = "ORT_ENABLE_ALL"
    execution_mode: str = "ORT_SEQUENTIAL"
    config: Mapping[str, str] = field(default_factory=lambda: {"session.intra_op.allow_spinning": "0"})


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("app"),  # OnnxSkeletonModel's options; always the baseline
    Variant("same"),  # the app's options again, in a session of its own: the noise floor of the ratios
    Variant("threads1", intra_op_threads=1),
    Variant("extended", graph_optimization="ORT_ENABLE_EXTENDED"),
    Variant("basic", graph_optimization="ORT_ENABLE_BASIC"),
    Variant("spin", config={"session.intra_op.allow_spinning": "1"}),
    Variant("threads1_spin", intra_op_threads=1, config={"session.intra_op.allow_spinning": "1"}),
    Variant("no_arena", config={"session.intra_op.allow_spinning": "0", "session.use_env_allocators": "0"}),
    Variant("dnz", config={"session.intra_op.allow_spinning": "0", "session.set_denormal_as_zero": "1"}),
)}


def _session(data: bytes, v: Variant) -> Callable[[np.ndarray], np.ndarray]:
    import onnxruntime as ort

    from companion.perception.onnx_backend import OnnxSkeletonModel

    if v.name == "app":
        m = OnnxSkeletonModel(data)
        return m.run
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = v.intra_op_threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = getattr(ort.GraphOptimizationLevel, v.graph_optimization)
    opts.execution_mode = getattr(ort.ExecutionMode, v.execution_mode)
    for k, val in v.config.items():
        opts.add_session_config_entry(k, val)
    s = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
    name = s.get_inputs()[0].name
    return lambda x: s.run(None, {name: x})[0]


def _busy(stop: threading.Event) -> None:  # a pure-Python loop holding the GIL and a core, as the event loop may
    while not stop.is_set():
        sum(i * i for i in range(2000))
        time.sleep(0.002)


def bench(variants: Sequence[str], runs: int = 200, warmup: int = 10, busy: bool = False) -> dict[str, Any]:
    from companion.perception import SHIPPED_MODEL
    from companion.perception.inference import Backend, SkeletonNet
    from companion.perception.onnx_backend import export_bytes_cached

    names = ["app", *[n for n in variants if n != "app"]]
    data = export_bytes_cached(SHIPPED_MODEL)
    fns = {n: _session(data, VARIANTS[n]) for n in names}
    net = SkeletonNet(SHIPPED_MODEL, Backend.ONNX)
    W, H = net.input_size
    rng = np.random.default_rng(0)
    x = net.prepare(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), rng.random((7, H, W), dtype=np.float32))
    ref = fns["app"](x)
    max_diff = {n: float(np.abs(f(x) - ref).max()) for n, f in fns.items()}
    for f in fns.values():
        for _ in range(warmup):
            f(x)
    stop = threading.Event()
    th = threading.Thread(target=_busy, args=(stop,), daemon=True) if busy else None
    if th is not None:
        th.start()
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    load = [os.getloadavg()[0]]
    try:
        for i in range(runs):
            k = i % len(names)
            for n in names[k:] + names[:k]:
                c0, t0 = time.process_time(), time.perf_counter()
                fns[n](x)
                wall[n].append((time.perf_counter() - t0) * 1e3)
                cpu[n].append((time.process_time() - c0) * 1e3)
    finally:
        stop.set()
    load.append(os.getloadavg()[0])

    def pct(a: list[float]) -> dict[str, float]:
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(np.mean(a))}

    res: dict[str, Any] = {"benchmark": "onnxruntime_session_options", "runs": runs, "busy_thread": busy,
                           "machine": {"cpu_count": os.cpu_count(), "load_avg_1min": load},
                           "variants": {}}
    b_w, b_c = pct(wall["app"]), pct(cpu["app"])
    for n in names:
        w, c = pct(wall[n]), pct(cpu[n])
        res["variants"][n] = {"options": {"intra_op_threads": VARIANTS[n].intra_op_threads,
                                          "graph_optimization": VARIANTS[n].graph_optimization,
                                          "config": dict(VARIANTS[n].config)},
                              "wall_ms": w, "cpu_ms": c, "max_abs_diff_vs_app": max_diff[n],
                              "wall_over_app": {q: w[q] / b_w[q] for q in ("p50", "p99")},
                              "cpu_over_app": {q: c[q] / b_c[q] for q in ("p50", "p99")}}
    return res


def format_report(res: Mapping[str, Any]) -> str:
    m = res["machine"]
    lines = [f"ONNX Runtime session options, {res['runs']} runs each, interleaved"
             f"{', busy thread beside' if res['busy_thread'] else ''}; load {m['load_avg_1min'][0]:.1f}-"
             f"{m['load_avg_1min'][-1]:.1f} on {m['cpu_count']} cores",
             f"  {'variant':14s} {'wall p50':>8s} {'p99':>7s} {'cpu p50':>8s} {'p99':>7s} {'wall x':>7s} {'p99 x':>6s} "
             f"{'cpu x':>6s} {'max diff':>9s}"]
    for n, v in res["variants"].items():
        w, c = v["wall_ms"], v["cpu_ms"]
        lines.append(f"  {n:14s} {w['p50']:8.1f} {w['p99']:7.1f} {c['p50']:8.1f} {c['p99']:7.1f} "
                     f"{v['wall_over_app']['p50']:7.2f} {v['wall_over_app']['p99']:6.2f} "
                     f"{v['cpu_over_app']['p50']:6.2f} "
                     f"{v['max_abs_diff_vs_app']:9.1e}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--busy", action="store_true", help="a busy Python thread beside the inference")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    res = bench(args.variants, args.runs, args.warmup, args.busy)
    print(format_report(res))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
