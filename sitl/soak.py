"""``sitl soak``: a long offline flight in one process, watching memory and keyframe latency over time.

A benchmark, not a test. The scenario's inspection is flown forth and back (:class:`PingPongTrajectory`: each
lap the previous one in reverse, so the path stays continuous; every lap ends at rest on the ground, where the
flight begins and ends) for ``duration_s`` of simulated time, in one continuous session: one pipeline, graph,
correction filter and telemetry buffer for the whole hour, offline (:func:`sitl.offline.run_offline`, the same
pipeline as ``companion run``). Stretching the plan over an hour instead would fly it 40x slower, below what the
keyframe and health rules expect (a keyframe every ~0.75 m): tracking is then lost, and nothing is measured.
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
from sitl.flight import TrajectorySamples
from sitl.offline import run_offline
from sitl.scenario import load_scenario

log = logging.getLogger(__name__)


class PingPongTrajectory:
    """``inner`` flown forth, back, forth ... over ``duration_usec``: lap ``k`` maps time ``t`` to the inner flight's
    ``t mod D`` (even laps) or ``D - t mod D`` (odd laps), with velocities and body rates negated on the odd ones
    (specific force is even in time). Everything else is the inner trajectory's."""

    def __init__(self, inner: Any, duration_usec: int) -> None:
        self._inner = inner
        self._lap = int(inner.duration_usec)
        self._duration_usec = int(duration_usec)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    @property
    def duration_usec(self) -> int:
        return self._duration_usec

    def sample(self, time_usec: Any) -> TrajectorySamples:
        tu = np.asarray(time_usec, dtype=np.int64).reshape(-1)
        lap, rem = np.divmod(np.clip(tu, 0, self._duration_usec), self._lap)
        back = (lap % 2) == 1
        s = self._inner.sample(np.where(back, self._lap - rem, rem))
        sign = np.where(back, -1.0, 1.0)[:, None]
        inside = (tu >= 0) & (tu <= self._duration_usec)
        return TrajectorySamples(tu, s.pos_ned_m, s.vel_ned_m_s * sign, s.q_wxyz, s.ang_vel_frd_rad_s * sign,
                                 s.accel_frd_m_s2, s.armed & inside, s.in_air & inside)

    def state_at(self, time_usec: int) -> Any:
        return self.sample([int(time_usec)]).state(0)

    def pose_at(self, time_usec: int) -> Any:
        return self.state_at(time_usec).T_world_body

    def camera_pose_at(self, time_usec: int) -> Any:
        return self.pose_at(time_usec) @ self._inner.mount.T_body_cam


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
             model: Path = SHIPPED_MODEL, show_progress: bool = False) -> dict[str, Any]:
    from companion.io.config import load_config

    base = load_scenario(scenario)
    stretched = replace(base)  # a copy whose (cached) trajectory is the forth-and-back one
    stretched.__dict__["_trajectory"] = PingPongTrajectory(base.trajectory(), int(duration_s * 1e6))
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = write_companion_config(out_dir / "companion.toml", stretched, mavlink_url="udpin://127.0.0.1:14540",
                                      camera_url="tcp://127.0.0.1:5600", perception_mode=perception,
                                      model=model.resolve(), log_path=None)
    config = load_config(cfg_path)
    sampler = _Sampler(sample_s)
    sampler.start()
    t0 = time.perf_counter()
    try:
        rec, _ = run_offline(stretched, config, duration_s, show_progress=show_progress)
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
