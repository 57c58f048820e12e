"""Keyframe latency breakdown on a recorded session (issue 23's latency budget): a benchmark, not a test.

The frames of a session MCAP (a live ``sitl fly``'s or a vehicle's) and their frame-time telemetry go through
:meth:`LocalisationPipeline.process` in a worker thread, as the live keyframe loop hands them to the default
executor (``runner._keyframe_loop``), one at a time. Two pipelines run side by side in the same process on the
same frames, interleaved frame by frame so that both see the same machine load: the *baseline* (the recorded
config, or ``--config``) and the *candidate* (the baseline with ``--set SECTION.KEY=VALUE`` overrides; with none,
the same config twice: the ratios then show the benchmark's own noise). Each stage's p50 / p99 (prior render,
CNN, search, graph less search, pipeline total) in wall time, the worker thread's CPU time per keyframe and the
whole process's (``proc_cpu``: ONNX Runtime's other intra-op threads included; both far less load sensitive than
wall time), and candidate / baseline ratios; JSON with ``out``.

What it leaves out of the live loop: the publisher, health and the session recorder (no MCAP is written), the
MAVLink and camera threads; what the live loop adds on top (frame wait and transport) is the recorded latency
less the recorded pipeline total (``recorded``, from the session's own keyframe records).
"""

from __future__ import annotations

import dataclasses
import os
import time
import tomllib
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from companion.app.perception import make_perception
from companion.app.pipeline import KeyframeOutput, LocalisationPipeline
from companion.app.replay import _frames, _read_inputs, resolve_config
from companion.errors import ConfigError
from companion.io import log_schema as ls
from companion.io.config import AppConfig
from companion.io.mcap_read import read_session

STAGES = ("prior", "cnn", "search", "graph", "total", "cpu", "proc_cpu")


def apply_overrides(cfg: AppConfig, overrides: Sequence[str]) -> AppConfig:
    """``SECTION.KEY=VALUE`` (VALUE in TOML) replaced in the loaded config, e.g. ``perception.threads=1``: the
    key must exist and the value have its type (the loader's own range checks are not re-run)."""
    for item in overrides:
        key, sep, raw = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        sec = getattr(cfg, section, None)
        if sec is None or not dataclasses.is_dataclass(sec) or name not in {f.name for f in dataclasses.fields(sec)}:
            raise ConfigError(f"--set {item!r}: no key {name!r} in section [{section}]")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"--set {item!r}: VALUE is not TOML ({exc})") from exc
        old = getattr(sec, name)
        if isinstance(old, Path):
            value = Path(value)
        elif isinstance(old, float) and isinstance(value, int):
            value = float(value)
        elif isinstance(old, Enum) and isinstance(value, str):
            try:
                value = type(old)(value)
            except ValueError as exc:
                raise ConfigError(f"--set {item!r}: {exc}") from exc
        if old is not None and not isinstance(value, type(old)):
            raise ConfigError(f"--set {item!r}: [{section}] {name} is a {type(old).__name__}, got {value!r}")
        try:  # a key whose default is None has no type to check against: its section's own checks run here
            new_sec = dataclasses.replace(sec, **{name: value})  # type: ignore[type-var]
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"--set {item!r}: [{section}] {name}: {str(exc).splitlines()[0]}") from exc
        cfg = dataclasses.replace(cfg, **{section: new_sec})  # type: ignore[arg-type]
    return cfg


def _pct(xs: Sequence[float]) -> dict[str, float | None]:
    a = np.asarray([x for x in xs if np.isfinite(x)], dtype=np.float64)
    if not len(a):
        return {"p50": None, "p99": None, "mean": None}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean())}


def _stages(outs: Sequence[KeyframeOutput], proc_cpu_ms: Sequence[float]) -> dict[str, dict[str, float | None]]:
    t = [o.timings for o in outs]
    return {
        "prior": _pct([x.prior_ms for x in t]),
        "cnn": _pct([x.cnn_ms for x in t]),
        "search": _pct([x.search_ms for x in t]),
        "graph": _pct([x.graph_ms - x.search_ms for x in t]),  # the factor graph itself, its search taken out
        "total": _pct([x.total_ms for x in t]),
        "cpu": _pct([x.cpu_ms for x in t]),
        "proc_cpu": _pct(proc_cpu_ms),
    }


def _recorded(log: Path) -> dict[str, Any]:
    kfs = read_session(log, topics=[ls.TOPIC_KEYFRAME]).keyframes
    lat = [k.latency_ms for k in kfs]
    tot = [k.timings_ms.get("prior", np.nan) + k.timings_ms.get("cnn", np.nan) + k.timings_ms.get("graph", np.nan)
           for k in kfs]
    return {
        "keyframes": len(kfs),
        "latency_ms": _pct(lat),
        "prior_ms": _pct([k.timings_ms.get("prior", np.nan) for k in kfs]),
        "cnn_ms": _pct([k.timings_ms.get("cnn", np.nan) for k in kfs]),
        "graph_ms": _pct([k.timings_ms.get("graph", np.nan) for k in kfs]),
        "search_ms": _pct([k.timings_ms.get("search", np.nan) for k in kfs]),  # sessions from 2026-12-20 on
        "cpu_ms": _pct([k.timings_ms.get("cpu", np.nan) for k in kfs]),
        "wait_and_transport_ms": _pct([a - b for a, b in zip(lat, tot, strict=True)]),
    }


def bench_keyframes(
    log: Path,
    config: Path | None = None,
    overrides: Sequence[str] = (),
    max_frames: int | None = None,
    warmup_keyframes: int = 3,
) -> dict[str, Any]:
    """Run the benchmark (see the module docstring); returns a JSON-able dict (times in ms)."""
    base_cfg = resolve_config(log, config)
    cand_cfg = apply_overrides(base_cfg, overrides)
    inputs = _read_inputs(log)
    pipes = {}
    for name, cfg in (("baseline", base_cfg), ("candidate", cand_cfg)):
        perception = make_perception(cfg.perception, cfg.camera, cfg.turbine.skeleton())
        pipes[name] = LocalisationPipeline.from_config(cfg, perception)
    outs: dict[str, list[KeyframeOutput]] = {"baseline": [], "candidate": []}
    #: the process's CPU time per keyframe, every thread (ONNX Runtime's intra-op threads too): nothing else runs
    #: meanwhile (this thread waits on the result), so unlike ``cpu`` it counts the whole keyframe's CPU
    proc_cpu: dict[str, list[float]] = {"baseline": [], "candidate": []}
    frames = 0
    t0 = time.perf_counter()
    load = [os.getloadavg()[0]]
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="keyframe") as pool:
        for i, (_t, frame) in enumerate(_frames(log, inputs, pipes["baseline"].T_body_cam)):
            if frame is None:
                continue
            if max_frames is not None and frames >= max_frames:
                break
            frames += 1
            T_tel = inputs.frame_telemetry[frame.time_usec]
            order = ("baseline", "candidate") if i % 2 == 0 else ("candidate", "baseline")  # neither always first
            for name in order:
                c0 = time.process_time()
                out = pool.submit(pipes[name].process, frame, T_tel).result()
                if isinstance(out, KeyframeOutput):
                    outs[name].append(out)
                    proc_cpu[name].append((time.process_time() - c0) * 1e3)
            if frames % 200 == 0:
                load.append(os.getloadavg()[0])
    load.append(os.getloadavg()[0])
    res: dict[str, Any] = {
        "benchmark": "keyframe",
        "log": str(log),
        "config": str(base_cfg.source),
        "overrides": list(overrides),
        "frames": frames,
        "wall_s": time.perf_counter() - t0,
        "machine": {"cpu_count": os.cpu_count(), "load_avg_1min": load},
        "recorded": _recorded(log),
    }
    for name, o in outs.items():
        timed = o[warmup_keyframes:]
        res[name] = {"keyframes": len(o), "timed": len(timed),
                     "ms": _stages(timed, proc_cpu[name][warmup_keyframes:])}
    ratios: dict[str, dict[str, float | None]] = {}
    for st in STAGES:
        b, c = res["baseline"]["ms"][st], res["candidate"]["ms"][st]
        ratios[st] = {q: (c[q] / b[q] if b[q] and c[q] is not None else None) for q in ("p50", "p99")}
    res["candidate_over_baseline"] = ratios
    same = [np.allclose(a.T_world_body.t, b.T_world_body.t, atol=1e-6)
            for a, b in zip(outs["baseline"], outs["candidate"], strict=False)]
    res["candidate_keyframes_equal_baseline"] = bool(len(outs["baseline"]) == len(outs["candidate"]) and all(same))
    return res


def format_report(res: Mapping[str, Any]) -> str:
    """The table ``companion bench-cnn --session`` prints."""
    lines = [f"keyframe breakdown of {res['log']}: {res['frames']} frames, "
             f"{res['baseline']['timed']} timed keyframes each, load {res['machine']['load_avg_1min'][0]:.1f}-"
             f"{res['machine']['load_avg_1min'][-1]:.1f} on {res['machine']['cpu_count']} cores",
             f"  candidate: {', '.join(res['overrides']) or 'the baseline config again (noise floor)'}",
             f"  {'stage ms':10s} {'base p50':>9s} {'base p99':>9s} {'cand p50':>9s} {'cand p99':>9s} "
             f"{'p50 x':>6s} {'p99 x':>6s}"]
    for st in STAGES:
        b, c, r = res["baseline"]["ms"][st], res["candidate"]["ms"][st], res["candidate_over_baseline"][st]

        def f(v: float | None, w: int = 9, p: int = 1) -> str:
            return f"{'-':>{w}s}" if v is None else f"{v:{w}.{p}f}"

        name = {"cpu": "cpu (thr)", "proc_cpu": "cpu (all)"}.get(st, st)
        lines.append(f"  {name:10s} {f(b['p50'])} {f(b['p99'])} {f(c['p50'])} {f(c['p99'])} "
                     f"{f(r['p50'], 6, 2)} {f(r['p99'], 6, 2)}")
    rec = res["recorded"]
    lines.append(f"  recorded live: latency p50/p99 {rec['latency_ms']['p50']:.0f}/{rec['latency_ms']['p99']:.0f} ms, "
                 f"wait + transport p50 {rec['wait_and_transport_ms']['p50']:.1f} ms "
                 f"(cnn {rec['cnn_ms']['p50']:.1f}, graph {rec['graph_ms']['p50']:.1f} ms p50)")
    if rec.get("cpu_ms", {}).get("p50") is not None:  # recorded by sessions from 2026-12-20 on
        lines.append(f"  recorded live: search p50/p99 {rec['search_ms']['p50']:.1f}/{rec['search_ms']['p99']:.1f} ms, "
                     f"keyframe thread CPU p50/p99 {rec['cpu_ms']['p50']:.1f}/{rec['cpu_ms']['p99']:.1f} ms")
    if not res["candidate_keyframes_equal_baseline"] and not res["overrides"]:
        lines.append("  warning: the two identical pipelines disagreed (a nondeterministic stage?)")
    return "\n".join(lines)
