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

What is measured is the app's memory, not the harness's: the flight record keeps no per-tick pose
(``run_offline(keep_poses=False)``: 3 kB a tick, 0.3 GB an hour of ground truth, telemetry and estimates held
for scoring was most of the RSS growth an earlier soak reported); each segment of simulated time keeps only its
counts and error sums (:class:`_Segments`). With ``trace_python`` the Python heap (``tracemalloc``, one frame) is
sampled with the RSS, which tells growth in Python objects from growth in native memory (GTSAM, OpenCV, torch).

The error model must stay what the scenario specifies over the whole soak: ``benign``'s position and heading
drift is an integrated random walk (it grows as ~t^1.5) scaled to ``position_drift_m`` at ``drift_reach_s``, the
scenario's 90 s; flown forth and back for longer it reached 10 m and 10 deg by 240 s (the processes' horizon),
four times the 2.5 m the companion is configured to expect, and tracking was lost for good ~3.5 min into an
earlier soak (the telemetry, not the app). So the soak sets ``drift_reach_s`` to its own duration: the drift
reaches the scenario's magnitude at the soak's end, and every profile's processes (the realistic ones are
stationary Gauss-Markov) are drawn over the whole soak instead of held beyond a horizon.

Writes ``OUT/soak.json`` at every RSS sample (``complete`` false until the run ends), so a soak killed still leaves
its measurements; SIGINT/SIGTERM end it at the next publish tick with the full report (``stopped_early``).
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import threading
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.perception import SHIPPED_MODEL
from sitl.companion_config import write_companion_config
from sitl.flight import TrajectorySamples
from sitl.offline import FlightRecord, PosedSample, run_offline
from sitl.scenario import load_scenario
from sitl.sim_camera import SimCamera, SimFrame

log = logging.getLogger(__name__)


class PingPongTrajectory:
    """``inner`` flown forth, back, forth ... over ``duration_usec``: lap ``k`` maps time ``t`` to the inner flight's
    ``t mod D`` (even laps) or ``D - t mod D`` (odd laps), with velocities and body rates negated on the odd ones
    (specific force is even in time). Everything else is the inner trajectory's. ``lap_usec``: ``D``, at most the
    inner flight's duration (default: it); :func:`soak_scenario` cuts it to whole camera frames, so that every lap's
    frames are at the first lap's times (:class:`_LapCamera`), less than a frame before the landed end."""

    def __init__(self, inner: Any, duration_usec: int, lap_usec: int | None = None) -> None:
        self._inner = inner
        self._lap = int(inner.duration_usec if lap_usec is None else min(lap_usec, inner.duration_usec))
        self._duration_usec = int(duration_usec)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    @property
    def duration_usec(self) -> int:
        return self._duration_usec

    @property
    def lap_usec(self) -> int:
        return self._lap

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


class _LapCamera(SimCamera):
    """The scenario's camera whose frames are rendered once, in the first lap, and read back after (a disk cache of
    raw RGB, ``cache_dir``): every lap of :class:`PingPongTrajectory` passes the same poses at the same frame times
    (its lap is whole frames), so the images are the ones a render would give. Rendering was two thirds of a soak's
    CPU; what the app is given is unchanged, and nothing of the cache stays in memory."""

    def __init__(self, scenario: Any, lap_usec: int, cache_dir: Path) -> None:
        super().__init__(scenario)
        self._lap = int(lap_usec)
        self._dir = cache_dir
        cache_dir.mkdir(parents=True, exist_ok=True)
        self.hits = self.renders = 0

    def frame_at(self, t_usec: int) -> SimFrame:
        lap, rem = divmod(int(t_usec), self._lap)
        tau = self._lap - rem if lap % 2 else rem
        path = self._dir / f"{tau}.npy"
        if path.exists():
            self.hits += 1
            T_world_cam = self.trajectory.pose_at(t_usec) @ self.T_body_cam
            blank = self.scenario.camera_blank_at(tau)
            return SimFrame(t_usec, np.load(path), T_world_cam, blank, self.skeleton_cam_m(T_world_cam))
        self.renders += 1
        f = super().frame_at(t_usec)
        tmp = path.with_suffix(".tmp.npy")
        np.save(tmp, f.rgb)
        tmp.replace(path)
        return f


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
    """RSS (and, with ``trace_python``, the Python heap) every ``every_s`` of wall time, with the simulated time
    reached; ``on_sample`` after each (the report written so far)."""

    def __init__(self, every_s: float, sim_s: Callable[[], float], trace_python: bool,
                 on_sample: Callable[[], None] | None = None) -> None:
        super().__init__(name="soak-rss", daemon=True)
        self.every_s = every_s
        self.samples: list[dict[str, float | None]] = []
        self._sim_s = sim_s
        self._trace = trace_python
        self._on_sample = on_sample
        self._halt = threading.Event()
        self._t0 = time.perf_counter()

    def sample(self) -> None:
        traced = tracemalloc.get_traced_memory()[0] / 2**20 if self._trace and tracemalloc.is_tracing() else None
        self.samples.append({"wall_s": time.perf_counter() - self._t0, "sim_s": self._sim_s(), "rss_mb": rss_mb(),
                             "python_heap_mb": traced, "load_1m": os.getloadavg()[0]})

    def run(self) -> None:
        while not self._halt.is_set():
            self.sample()
            if self._on_sample is not None:
                try:
                    self._on_sample()
                except Exception:  # never let the report's writing end the soak
                    log.exception("soak: report not written")
            self._halt.wait(self.every_s)

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5.0)
        self.sample()


class _KeyframeLog:
    """One tab-separated line per keyframe from ``from_s`` of simulated time: why it was good or not for health
    (correspondences, position covariance trace, fit, the graph's and the correction filter's gates), the state
    health went to, and its errors against the scoring truth (optimised pose, GPS/IMU pose): the cheap way to see
    what a long flight does at one time (``sitl soak --keyframe-log-from``)."""

    COLUMNS = ("t_s", "lap_t_s", "points", "lines", "trace_m2", "fit_px", "image_rejected", "gate", "d2", "health",
               "reason", "err_opt_m", "err_telemetry_m")

    def __init__(self, path: Path, from_s: float, truth: Any, lap_usec: int) -> None:
        self._f = path.open("w")
        self._f.write("\t".join(self.COLUMNS) + "\n")
        self._from_usec = int(from_s * 1e6)
        self._truth = truth
        self._lap = int(lap_usec)

    def __call__(self, out: Any, verdict: Any) -> None:
        t = int(out.time_usec)
        if t < self._from_usec:
            return
        lap, rem = divmod(t, self._lap)
        T = self._truth.pose_at(t)
        e_opt = float(np.linalg.norm(out.T_world_body.t - T.t))
        e_tel = float(np.linalg.norm(out.T_world_body_telemetry.t - T.t))
        h = verdict.health
        row = (f"{t / 1e6:.3f}", f"{(self._lap - rem if lap % 2 else rem) / 1e6:.3f}", str(out.n_points),
               str(out.n_lines), f"{float(np.trace(out.covariance_6x6[:3, :3])):.3f}", f"{out.fit_rms_px:.2f}",
               str(int(out.image_rejected)), verdict.gate.outcome.value, f"{verdict.gate.mahalanobis_sq:.1f}",
               h.state.name, h.reason, f"{e_opt:.2f}", f"{e_tel:.2f}")
        self._f.write("\t".join(row) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


class _SoakStoppedError(Exception):
    """Raised from the publish tick to end a soak early (SIGINT/SIGTERM): the report covers what was flown."""


class _Segments:
    """Per segment of simulated time: publish ticks, estimates sent, and their error against the scoring truth
    (every ``error_every``-th estimate, to keep the cost small)."""

    def __init__(self, truth: Any, duration_s: float, segments: int, error_every: int = 10) -> None:
        self._truth = truth
        self._len_usec = max(1, int(duration_s * 1e6 / max(1, segments)))
        self._n = max(1, segments)
        self.ticks = [0] * self._n
        self.sent = [0] * self._n
        self._err2 = [0.0] * self._n
        self._errs = [0] * self._n
        self._every = error_every
        self.now_usec = 0
        #: set (by SIGINT/SIGTERM) to end the soak at the next publish tick, with its report
        self.stop = threading.Event()

    def __call__(self, t_usec: int, est: PosedSample | None) -> None:
        if self.stop.is_set():
            raise _SoakStoppedError
        self.now_usec = t_usec
        i = min(self._n - 1, t_usec // self._len_usec)
        self.ticks[i] += 1
        if est is None:
            return
        self.sent[i] += 1
        if self.sent[i] % self._every == 0:
            e = float(np.linalg.norm(est.T_world_body.t - self._truth.pose_at(est.t_usec).t))
            self._err2[i] += e * e
            self._errs[i] += 1

    def table(self) -> list[dict[str, Any]]:
        return [{"sim_s": [i * self._len_usec / 1e6, (i + 1) * self._len_usec / 1e6], "ticks": self.ticks[i],
                 "sent_fraction": self.sent[i] / self.ticks[i] if self.ticks[i] else None,
                 "translation_rmse_m": math.sqrt(self._err2[i] / self._errs[i]) if self._errs[i] else None}
                for i in range(self._n) if self.ticks[i]]


def _slope_mb_per_h(samples: list[dict[str, float | None]], key: str = "rss_mb",
                    axis: str = "wall_s") -> float | None:
    """Least-squares slope of ``key`` (MB) per hour of ``axis`` over the second half of the run."""
    pts = [(float(s[axis]), float(s[key])) for s in samples  # type: ignore[arg-type]
           if s.get(key) is not None and s.get(axis) is not None]
    half = [(t, m) for t, m in pts if t >= pts[-1][0] / 2] if pts else []
    if len(half) < 3 or half[-1][0] - half[0][0] <= 0:
        return None
    t = np.array([p[0] for p in half]) / 3600.0
    m = np.array([p[1] for p in half])
    return float(np.polyfit(t, m, 1)[0])


def soak_scenario(scenario: str, duration_s: float, errors: str | None = None) -> Any:
    """The scenario flown forth and back for ``duration_s``, its error model's processes drawn over the whole soak
    and its drifts scaled so that their *largest* magnitude over the soak is the scenario's (module docstring)."""
    base = load_scenario(scenario, errors)
    e = replace(base.errors, drift_reach_s=float(duration_s))
    peaks: dict[str, Any] = _peak_scaled_drifts(replace(base, errors=e), duration_s)
    stretched = replace(base, errors=replace(e, **peaks))
    inner = base.trajectory()
    frame_dt = int(1e6 / base.camera.fps)  # run_offline's frame period
    lap = (inner.duration_usec // frame_dt) * frame_dt
    stretched.__dict__["_trajectory"] = PingPongTrajectory(inner, int(duration_s * 1e6), lap)  # the cached property
    return stretched


def _peak_scaled_drifts(stretched: Any, duration_s: float) -> dict[str, float]:
    """The drift magnitudes that make each drift's peak over the soak the scenario's magnitude.

    The error model scales an integrated random walk so that its magnitude *at* ``drift_reach_s`` is the configured
    one; between 0 and then it is free, and over an hour it wanders further than at its end: the default scenario's
    heading drift, 2.5 deg at 3,600 s, was 8.1 deg at 1,600 s and 12.7 deg at 2,500 s, beyond the correction
    filter's plausibility bound (``max_correction_rotation_deg`` 8): from 1,590 s on every keyframe was refused as
    implausible though its pose was 0.1 m from the truth, and a soak went LOST at 1,626 s and never reacquired (a
    harness defect: a 90 s flight's walk peaks at its end, and the scenario's figure is its largest error). The
    processes are linear in their magnitude, so each is rescaled by magnitude / peak (never up)."""
    c = stretched.errors
    model = stretched.error_model()
    t_usec = np.arange(0.0, duration_s + 0.5, 0.5) * 1e6
    err = model.errors_at(t_usec)
    att = model._att(t_usec / 1e6)[0]  # the attitude drift as a world rotation vector (north, east, down = yaw)
    peaks = {
        "position_drift_m": float(np.max(np.linalg.norm(err.drift_ned_m, axis=1))),
        "heading_drift_deg": float(np.degrees(np.max(np.abs(err.heading_drift_rad)))),
        "tilt_drift_deg": float(np.degrees(np.max(np.linalg.norm(att[:, :2], axis=1)))),
    }
    out = {}
    for name, peak in peaks.items():
        magnitude = float(getattr(c, name))
        if magnitude > 0.0 and peak > magnitude:
            out[name] = magnitude * magnitude / peak
    return out


def soak_lap_usec(stretched: Any) -> int:
    """The lap of a :func:`soak_scenario` (whole camera frames)."""
    return int(stretched.trajectory().lap_usec)


def run_soak(scenario: str = "onshore_default", duration_s: float = 3600.0, perception: str = "cnn",
             out_dir: Path = Path("runs/soak"), sample_s: float = 10.0, segments: int = 10,
             model: Path = SHIPPED_MODEL, errors: str | None = None, trace_python: bool = False,
             show_progress: bool = False, companion_set: tuple[str, ...] = (), start_s: float = 0.0,
             keyframe_log_from_s: float | None = None) -> dict[str, Any]:
    """The soak (module docstring). ``start_s``: begin the flight there, a fresh app meeting the soak's flight under
    way (:func:`sitl.offline.run_offline`'s ``start_s``: what a time of the soak looks like without flying up to it);
    ``keyframe_log_from_s``: from then on one line per keyframe in ``OUT/keyframes.tsv`` (:class:`_KeyframeLog`)."""
    from companion.io.config import load_config
    from sitl.companion_config import parse_companion_set

    extra = parse_companion_set(companion_set)
    stretched = soak_scenario(scenario, duration_s, errors)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = write_companion_config(out_dir / "companion.toml", stretched, mavlink_url="udpin://127.0.0.1:14540",
                                      camera_url="tcp://127.0.0.1:5600", perception_mode=perception,
                                      model=model.resolve(), log_path=None, extra=extra)
    config = load_config(cfg_path)
    segs = _Segments(stretched.scoring_trajectory(), duration_s, segments)
    head = {"scenario": stretched.name, "errors": errors or "the scenario's", "simulated_s": float(duration_s),
            "start_s": float(start_s),
            "perception": perception, "segments": segments, "python_heap_traced": trace_python,
            "drift_reach_s": stretched.errors.drift_reach_s, "companion_set": list(companion_set)}
    path = out_dir / "soak.json"
    if trace_python and not tracemalloc.is_tracing():
        tracemalloc.start(1)
    rec = FlightRecord()  # filled as the flight runs: the reports written meanwhile read it
    t0 = time.perf_counter()

    def write(complete: bool = False) -> None:
        report = _report(head, sampler.samples, segs, rec, time.perf_counter() - t0, complete)
        path.write_text(json.dumps(report, indent=2))

    def stop(signum: int, _frame: object) -> None:
        log.warning("soak: signal %d: ending at the next publish tick, with the report", signum)
        segs.stop.set()

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    sampler = _Sampler(sample_s, lambda: segs.now_usec / 1e6, trace_python, write)
    sampler.start()
    kf_log = None if keyframe_log_from_s is None else _KeyframeLog(
        out_dir / "keyframes.tsv", keyframe_log_from_s, stretched.scoring_trajectory(), soak_lap_usec(stretched))
    try:
        camera = _LapCamera(stretched, soak_lap_usec(stretched), out_dir / "frames")
        run_offline(stretched, config, duration_s, show_progress=show_progress, on_tick=segs, keep_poses=False,
                    camera=camera, record=rec, start_s=start_s or None, on_keyframe=kf_log)
        head["stopped_early"] = False
    except _SoakStoppedError:
        head["stopped_early"] = True
    finally:
        sampler.stop()
        if kf_log is not None:
            kf_log.close()
        for s, h in previous.items():
            signal.signal(s, h)
    report = _report(head, sampler.samples, segs, rec, time.perf_counter() - t0, True)
    path.write_text(json.dumps(report, indent=2))
    return report


def _report(head: dict[str, Any], rss: list[dict[str, float | None]], segs: _Segments, rec: Any,
            wall: float | None, complete: bool = True) -> dict[str, Any]:
    """soak.json: ``complete`` at the end of the run (or of a soak stopped early, ``stopped_early``); before,
    what the samples and the record (``rec``, filled as the flight runs) show so far."""
    rss = list(rss)
    out: dict[str, Any] = {**head, "complete": bool(complete and rec is not None), "wall_s": wall,
                           "simulated_s_reached": segs.now_usec / 1e6}
    if rec is not None:
        lat = np.asarray(list(rec.keyframe_latency_ms), dtype=np.float64)
        cpu = np.asarray(list(rec.keyframe_cpu_ms)[:lat.size], dtype=np.float64)
        n = int(head.get("segments", 10))
        k = max(1, min(n, lat.size))
        groups = [g for g in np.array_split(lat, k) if g.size] if lat.size else []
        cgroups = [g for g in np.array_split(cpu, k) if g.size] if cpu.size == lat.size and lat.size else []
        seg = [{"keyframes": int(g.size), "p50_ms": float(np.percentile(g, 50)),
                "p99_ms": float(np.percentile(g, 99))} for g in groups]
        for s, c in zip(seg, cgroups, strict=False):  # CPU time: the latency the machine's load cannot inflate
            s["cpu_p50_ms"], s["cpu_p99_ms"] = float(np.percentile(c, 50)), float(np.percentile(c, 99))
        lost = [e for e in list(rec.health_events) if "-> LOST" in e]
        out.update({
            "frames": rec.frames, "keyframes": rec.keyframes, "publish_ticks": rec.publish_ticks,
            "estimates": rec.estimates_sent, "estimates_guarded": rec.estimates_guarded,
            "sent_fraction": rec.estimates_sent / rec.publish_ticks if rec.publish_ticks else None,
            "health_events": len(rec.health_events), "lost_events": lost[:20],
            "keyframe_latency_segments": seg,
            "latency_p50_last_over_first": (seg[-1]["p50_ms"] / seg[0]["p50_ms"]) if len(seg) > 1 else None,
            "cpu_p50_last_over_first": (seg[-1]["cpu_p50_ms"] / seg[0]["cpu_p50_ms"])
            if len(seg) > 1 and "cpu_p50_ms" in seg[-1] else None,
        })
    out["rss_mb"] = {
        "first": rss[0]["rss_mb"] if rss else None, "last": rss[-1]["rss_mb"] if rss else None,
        "max": max(float(s["rss_mb"] or 0.0) for s in rss) if rss else None,
        "slope_second_half_mb_per_h": _slope_mb_per_h(rss),
        "slope_second_half_mb_per_sim_h": _slope_mb_per_h(rss, axis="sim_s"),
        "python_heap_slope_second_half_mb_per_sim_h": _slope_mb_per_h(rss, "python_heap_mb", "sim_s"),
    }
    out["segments_by_sim_time"] = segs.table()
    out["rss_samples"] = rss
    return out


def format_soak(r: dict[str, Any]) -> str:
    def f(v: Any, spec: str = ".1f") -> str:
        return "n/a" if v is None else format(v, spec)

    m = r["rss_mb"]
    lost = len(r.get("lost_events", []))
    lines = [
        f"soak: {r['scenario']}, {r['simulated_s_reached']:.0f} s simulated"
        f"{' (stopped early, of ' + format(r['simulated_s'], '.0f') + ')' if r.get('stopped_early') else ''}"
        f" in {f(r['wall_s'], '.0f')} s wall, perception "
        f"{r['perception']}: {r.get('frames')} frames, {r.get('keyframes')} keyframes, {r.get('estimates')} estimates "
        f"(sent on {f(100 * (r.get('sent_fraction') or 0.0), '.0f')} % of ticks), LOST {lost}x",
        f"RSS first/last/max {f(m['first'])}/{f(m['last'])}/{f(m['max'])} MB, second-half slope "
        f"{f(m['slope_second_half_mb_per_h'])} MB/h wall, {f(m['slope_second_half_mb_per_sim_h'])} MB/h simulated"
        + (f" (Python heap {f(m['python_heap_slope_second_half_mb_per_sim_h'])} MB/h simulated)"
           if r.get("python_heap_traced") else ""),
        "keyframe latency by segment (p50/p99 ms): "
        + ", ".join(f"{s['p50_ms']:.0f}/{s['p99_ms']:.0f}" for s in r.get("keyframe_latency_segments", [])),
        "keyframe CPU time by segment (p50/p99 ms): "
        + ", ".join(f"{s['cpu_p50_ms']:.0f}/{s['cpu_p99_ms']:.0f}" for s in r.get("keyframe_latency_segments", [])
                    if "cpu_p50_ms" in s),
        f"latency p50 last/first segment: {f(r.get('latency_p50_last_over_first'), '.2f')} (CPU time "
        f"{f(r.get('cpu_p50_last_over_first'), '.2f')})",
        "by simulated time (sent %, translation RMSE m): "
        + ", ".join(f"{100 * (s['sent_fraction'] or 0):.0f}/{f(s['translation_rmse_m'], '.2f')}"
                    for s in r.get("segments_by_sim_time", [])),
    ]
    return "\n".join(lines)
