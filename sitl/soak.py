"""``sitl soak``: a long offline flight in one process, watching memory and keyframe latency over time.

A benchmark, not a test. The scenario's inspection is flown over ``duration_s`` of simulated time (the plan
stretched, one continuous session: one pipeline, graph, filter and buffer for the whole hour, as on a drone
that inspects for an hour), offline (:func:`sitl.offline.run_offline`, the same pipeline as ``companion run``).
A thread samples the process's resident memory (``VmRSS`` of ``/proc/self/status``) every ``sample_s`` of
wall time; keyframe latencies are split into ``segments`` consecutive groups of keyframes. "Flat" is judged from
the second half of the run (start-up, imports and first allocations excluded): the RSS slope in MB per hour of
wall time, and the last segment's latency p50 against the first's.

Writes ``OUT/soak.json``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.perception import SHIPPED_MODEL
from sitl.companion_config import write_companion_config
from sitl.offline import run_offline
from sitl.scenario import load_scenario

log = logging.getLogger(__name__)


def rss_mb() -> float:
    """Resident set size of this process (MB, from /proc/self/status; NaN where there is none)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


class _Sampler(threading.Thread):
    def __init__(self, every_s: float) -> None:
        super().__init__(name="soak-rss", daemon=True)
        self.every_s = every_s
        self.samples: list[tuple[float, float]] = []
        self._halt = threading.Event()
        self._t0 = time.perf_counter()

    def run(self) -> None:
        while not self._halt.is_set():
            self.samples.append((time.perf_counter() - self._t0, rss_mb()))
            self._halt.wait(self.every_s)

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5.0)
        self.samples.append((time.perf_counter() - self._t0, rss_mb()))


def _slope_mb_per_h(samples: list[tuple[float, float]]) -> float | None:
    half = [(t, m) for t, m in samples if t >= samples[-1][0] / 2] if samples else []
    if len(half) < 3 or half[-1][0] - half[0][0] <= 0:
        return None
    t = np.array([s[0] for s in half]) / 3600.0
    m = np.array([s[1] for s in half])
    return float(np.polyfit(t, m, 1)[0])


def run_soak(scenario: str = "onshore_default", duration_s: float = 3600.0, perception: str = "cnn",
             out_dir: Path = Path("runs/soak"), sample_s: float = 10.0, segments: int = 10,
             model: Path = SHIPPED_MODEL) -> dict[str, Any]:
    from companion.io.config import load_config

    base = load_scenario(scenario)
    stretched = replace(base, flight=replace(base.flight, duration_s=float(duration_s), view_gaps=()), view_gaps=())
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = write_companion_config(out_dir / "companion.toml", stretched, mavlink_url="udpin://127.0.0.1:14540",
                                      camera_url="tcp://127.0.0.1:5600", perception_mode=perception,
                                      model=model.resolve(), log_path=None)
    config = load_config(cfg_path)
    sampler = _Sampler(sample_s)
    sampler.start()
    t0 = time.perf_counter()
    try:
        rec, _ = run_offline(stretched, config, duration_s)
    finally:
        sampler.stop()
    wall = time.perf_counter() - t0
    lat = np.asarray(rec.keyframe_latency_ms, dtype=np.float64)
    groups = [g for g in np.array_split(lat, max(1, min(segments, lat.size))) if g.size] if lat.size else []
    seg = [{"keyframes": int(g.size), "p50_ms": float(np.percentile(g, 50)), "p99_ms": float(np.percentile(g, 99))}
           for g in groups]
    rss = sampler.samples
    report: dict[str, Any] = {
        "scenario": base.name,
        "simulated_s": float(duration_s),
        "wall_s": wall,
        "perception": perception,
        "frames": rec.frames,
        "keyframes": rec.keyframes,
        "estimates": len(rec.estimates),
        "rss_mb": {"first": rss[0][1] if rss else None, "last": rss[-1][1] if rss else None,
                   "max": max(m for _, m in rss) if rss else None,
                   "slope_second_half_mb_per_h": _slope_mb_per_h(rss)},
        "rss_samples": [{"wall_s": t, "rss_mb": m} for t, m in rss],
        "keyframe_latency_segments": seg,
        "latency_p50_last_over_first": (seg[-1]["p50_ms"] / seg[0]["p50_ms"]) if len(seg) > 1 else None,
    }
    (out_dir / "soak.json").write_text(json.dumps(report, indent=2))
    return report


def format_soak(r: dict[str, Any]) -> str:
    def f(v: Any, spec: str = ".1f") -> str:
        return "n/a" if v is None else format(v, spec)

    m = r["rss_mb"]
    lines = [
        f"soak: {r['scenario']}, {r['simulated_s']:.0f} s simulated in {r['wall_s']:.0f} s wall, perception "
        f"{r['perception']}: {r['frames']} frames, {r['keyframes']} keyframes, {r['estimates']} estimates",
        f"RSS first/last/max {f(m['first'])}/{f(m['last'])}/{f(m['max'])} MB, second-half slope "
        f"{f(m['slope_second_half_mb_per_h'])} MB/h",
        "keyframe latency by segment (p50/p99 ms): "
        + ", ".join(f"{s['p50_ms']:.0f}/{s['p99_ms']:.0f}" for s in r["keyframe_latency_segments"]),
        f"latency p50 last/first segment: {f(r['latency_p50_last_over_first'], '.2f')}",
    ]
    return "\n".join(lines)
