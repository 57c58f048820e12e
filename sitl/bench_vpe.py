"""A/B of the vision-estimate send path beside a keyframe-like worker, in one process (issue 23,
results/latency/README.md).

Real MAVSDK (``MavsdkLink``, the gate on loopback UDP) against the mock autopilot in a child process. The event
loop sends VISION_POSITION_ESTIMATE at 30 Hz, in alternating blocks, either

- ``executor``: through ``MocapAsync`` (``loop.run_in_executor`` per estimate, the path before this change), or
- ``direct``: ``MavsdkLink.send_vision_position_estimate`` (the synchronous C call on the loop),

while a worker thread of the default executor runs the shipped CNN (ONNX Runtime, the app's session options)
back to back, as the keyframe loop does. Per block: the CNN's wall p50/p99, the process's CPU per second, the
send call's duration on the loop, and how many estimates the mock received. JSON to ``--out``.

    .venv/bin/python -m sitl.bench_vpe --blocks 6 --block-s 10 --out results/latency/latency_bench_vpe.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import threading
import time
from typing import Any

import numpy as np


def _autopilot(port: int, stop: Any, counts: Any) -> None:
    from companion.core.frames import GeodeticPoint
    from sitl.mock_autopilot import MockAutopilot, MockAutopilotConfig, circle_state

    ap = MockAutopilot(circle_state((5.0, -3.0, -30.0), radius_m=15.0, period_s=40.0, t0_usec=0),
                       MockAutopilotConfig(port=port, home=GeodeticPoint(54.1, 7.6, 12.5)))
    with ap:
        while not stop.wait(0.2):
            counts.value = len(ap.estimates())


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    from mavsdk.asyncio.plugins.mocap import MocapAsync
    from mavsdk.plugins.mocap import AngleBody, Covariance, PositionBody, VisionPositionEstimate

    from companion.io.mavsdk_link import LinkConfig, MavsdkLink
    from companion.perception import SHIPPED_MODEL
    from companion.perception.inference import Backend, SkeletonNet
    from sitl.mock_autopilot import free_udp_port

    port = free_udp_port()
    ctx = mp.get_context("spawn")
    stop, counts = ctx.Event(), ctx.Value("i", 0)
    proc = ctx.Process(target=_autopilot, args=(port, stop, counts), daemon=True)
    proc.start()
    net = SkeletonNet(SHIPPED_MODEL, Backend.ONNX, threads=args.threads)
    W, H = net.input_size
    rng = np.random.default_rng(0)
    x = net.prepare(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), rng.random((7, H, W), dtype=np.float32))
    for _ in range(5):
        net.run_prepared(x)
    loop = asyncio.get_running_loop()
    blocks: list[dict[str, Any]] = []
    async with MavsdkLink(LinkConfig(url=f"udpin://127.0.0.1:{port}", connect_timeout_s=15.0)) as link:
        mocap_async = MocapAsync(link._system)
        cnn_ms: list[float] = []
        running = [True]

        def worker_once() -> None:
            t = time.perf_counter()
            net.run_prepared(x)
            cnn_ms.append((time.perf_counter() - t) * 1e3)

        async def keyframes() -> None:
            while running[0]:
                await loop.run_in_executor(None, worker_once)
                await asyncio.sleep(0.25)

        kf = asyncio.create_task(keyframes())
        senders: dict[str, int] = {}
        gate_send = link.gate._send_from_mavsdk  # type: ignore[union-attr]

        def counting_send(data: bytes) -> None:  # which thread hands MAVSDK's bytes to the socket
            name = threading.current_thread().name
            senders[name] = senders.get(name, 0) + 1
            gate_send(data)

        gate = link.gate
        assert gate is not None  # the gate exists once the link is connected
        link._mavsdk._mavsdk.unsubscribe_raw_bytes_to_be_sent(gate._raw_handle)
        gate._raw_handle = link._mavsdk._mavsdk.subscribe_raw_bytes_to_be_sent(counting_send)
        for b in range(args.blocks):
            mode = ("executor", "direct")[b % 2] if args.first == "executor" else ("direct", "executor")[b % 2]
            cnn_ms.clear()
            send_ms: list[float] = []
            n0 = counts.value
            c0, t0, l0 = time.process_time(), time.perf_counter(), os.getloadavg()[0]
            period, nxt, n = 1.0 / 30.0, time.perf_counter(), 0
            while time.perf_counter() - t0 < args.block_s:
                ts = time.perf_counter()
                # the same message both ways; only the hand-over differs (the link's checks are common to both)
                msg = VisionPositionEstimate(link._outgoing_usec(int(time.monotonic() * 1e6)),
                                             PositionBody(1.0, 2.0, -3.0), AngleBody(0.0, 0.0, 0.1),
                                             Covariance([0.01] * 21), 0)
                if mode == "direct":
                    link._mocap.set_vision_position_estimate(msg)  # what send_vision_position_estimate now does
                else:
                    await mocap_async.set_vision_position_estimate(msg)  # MocapAsync: the executor hop
                send_ms.append((time.perf_counter() - ts) * 1e3)
                n += 1
                nxt += period
                await asyncio.sleep(max(0.0, nxt - time.perf_counter()))
            wall = time.perf_counter() - t0
            await asyncio.sleep(0.5)
            c = np.asarray(cnn_ms)
            s = np.asarray(send_ms)
            blocks.append({
                "mode": mode, "wall_s": wall, "sent": n, "received": counts.value - n0,
                "process_cpu_per_s": (time.process_time() - c0) / wall,
                "cnn_n": len(c), "cnn_p50_ms": float(np.percentile(c, 50)), "cnn_p99_ms": float(np.percentile(c, 99)),
                "send_p50_ms": float(np.percentile(s, 50)), "send_p99_ms": float(np.percentile(s, 99)),
                "send_max_ms": float(s.max()), "load_1min": [l0, os.getloadavg()[0]],
            })
            print(json.dumps(blocks[-1]))
        running[0] = False
        await kf
        mocap_async.destroy()
    stop.set()
    proc.join(5)
    summary: dict[str, Any] = {}
    for mode in ("executor", "direct"):
        bs = [b for b in blocks if b["mode"] == mode]
        summary[mode] = {k: float(np.mean([b[k] for b in bs])) for k in
                         ("process_cpu_per_s", "cnn_p50_ms", "cnn_p99_ms", "send_p50_ms", "send_p99_ms")}
    summary["direct_over_executor"] = {k: summary["direct"][k] / summary["executor"][k] for k in summary["direct"]}
    return {"benchmark": "vpe_send_path", "threads": args.threads, "blocks": blocks, "summary": summary,
            "gate_send_threads": senders,
            "cpu_count": os.cpu_count()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blocks", type=int, default=6)
    ap.add_argument("--block-s", type=float, default=10.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--first", choices=("executor", "direct"), default="executor")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    res = asyncio.run(_main(args))
    print(json.dumps(res["summary"], indent=1))
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
