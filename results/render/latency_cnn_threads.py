"""ONNX CNN latency: intra-op threads 1 vs 2, alone and beside a busy Python thread -> latency_cnn_threads.json.

The busy thread (numpy and pure-Python bursts) stands in for the app's event loop work in the same process
(telemetry intake, publisher, frame decoding, MCAP logging). Blocks of both settings are interleaved in one
process, so both see the same machine load. Run from the repository root:
``.venv/bin/python results/render/latency_cnn_threads.py results/render/latency_cnn_threads.json``.
"""

import json
import os
import sys
import threading
import time

import numpy as np

from companion.core.heatmaps import N_CHANNELS
from companion.perception.inference import Backend, SkeletonNet

path = "companion/data/models/skeleton_cnn_v4.pt"
nets = {t: SkeletonNet(path, Backend.ONNX, t) for t in (1, 2)}
W, H = nets[1].input_size
rng = np.random.default_rng(0)
rgb = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
prior = rng.random((N_CHANNELS, H, W), dtype=np.float32)
x = nets[1].prepare(rgb, prior)
stop = threading.Event()


def busy() -> None:
    a = rng.random((240, 320)).astype(np.float32)
    while not stop.is_set():
        for _ in range(200):
            a = a * 1.0001 + 0.1
        s = 0
        for i in range(20000):
            s += i


res: dict[str, list[float]] = {f"t{t}_{m}": [] for t in (1, 2) for m in ("alone", "busy")}
for n in nets.values():
    for _ in range(10):
        n.run_prepared(x)
for _block in range(6):
    for mode in ("alone", "busy"):
        th = None
        if mode == "busy":
            stop.clear()
            th = threading.Thread(target=busy, daemon=True)
            th.start()
            time.sleep(0.05)
        for t, n in nets.items():
            for _ in range(15):
                t0 = time.perf_counter()
                n.run_prepared(x)
                res[f"t{t}_{mode}"].append((time.perf_counter() - t0) * 1e3)
        if th is not None:
            stop.set()
            th.join()
tp = []
for _ in range(30):
    t0 = time.perf_counter()
    nets[2].prepare(rgb, prior)
    tp.append((time.perf_counter() - t0) * 1e3)
out: dict[str, object] = {
    k: {"p50_ms": round(float(np.percentile(v, 50)), 2), "p90_ms": round(float(np.percentile(v, 90)), 2), "n": len(v)}
    for k, v in res.items()
}
out["prepare_640x480_p50_ms"] = round(float(np.median(tp)), 2)
out["load_average_1min"] = os.getloadavg()[0]
print(json.dumps(out, indent=1))
with open(sys.argv[1], "w", encoding="utf-8") as f:
    json.dump(out, f, indent=1)
