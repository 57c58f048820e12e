"""Run comparison (``companion compare``): the keyframes of two sessions matched by frame time, their
pose difference and errors (:func:`compare_runs`), ``compare.json`` and ``compare.png`` (:func:`write_comparison`)."""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.core.frames import rotation_angle_rad
from companion.errors import LogError
from companion.io.log_schema import KeyframeRecord
from companion.reporting.runs import (
    RunData,
    RunMetrics,
    Track,
    _json_safe,
    _mkdir,
    _n_corr,
    _plt,
    _save,
    error_series,
    load_run,
    run_metrics,
)

log = logging.getLogger(__name__)


# ---- comparison ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KeyframePair:
    """One keyframe of run A matched to one of run B (times in microseconds; NaN where unknown)."""

    time_a_usec: int
    time_b_usec: int
    position_diff_m: float
    rotation_diff_deg: float
    error_a_m: float
    error_b_m: float
    rotation_error_a_deg: float
    rotation_error_b_deg: float
    correspondences_a: int
    correspondences_b: int
    latency_a_ms: float
    latency_b_ms: float


@dataclass(frozen=True)
class Comparison:
    """Difference of two runs A and B (see :func:`compare_runs`)."""

    a: RunMetrics
    b: RunMetrics
    max_dt_usec: int
    pairs: tuple[KeyframePair, ...]
    only_a_usec: tuple[int, ...]
    only_b_usec: tuple[int, ...]
    published_common: int
    published_max_position_diff_m: float
    published_max_rotation_diff_deg: float
    t0_usec: int = 0
    notes: tuple[str, ...] = field(default_factory=tuple)

    def diff_stats(self) -> dict[str, float | None]:
        dp = np.array([p.position_diff_m for p in self.pairs])
        dr = np.array([p.rotation_diff_deg for p in self.pairs])
        dc = np.array([p.correspondences_b - p.correspondences_a for p in self.pairs], dtype=float)
        return {
            "position_diff_max_m": float(dp.max()) if len(dp) else None,
            "position_diff_rms_m": float(np.sqrt(np.mean(dp**2))) if len(dp) else None,
            "rotation_diff_max_deg": float(dr.max()) if len(dr) else None,
            "rotation_diff_rms_deg": float(np.sqrt(np.mean(dr**2))) if len(dr) else None,
            "correspondences_diff_mean": float(dc.mean()) if len(dc) else None,
        }

    def to_json(self) -> dict[str, Any]:
        return _json_safe({
            "a": asdict(self.a),
            "b": asdict(self.b),
            "max_dt_usec": self.max_dt_usec,
            "keyframes_matched": len(self.pairs),
            "keyframes_only_a_usec": list(self.only_a_usec),
            "keyframes_only_b_usec": list(self.only_b_usec),
            "difference": self.diff_stats(),
            "published_common": self.published_common,
            "published_max_position_diff_m": self.published_max_position_diff_m,
            "published_max_rotation_diff_deg": self.published_max_rotation_diff_deg,
            "pairs": [asdict(p) for p in self.pairs],
            "notes": list(self.notes),
        })

    def format(self) -> str:
        """A human-readable table (for the terminal)."""

        def f(v: float | int | None, spec: str = ".3f") -> str:
            return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)

        a, b = self.a, self.b
        d = self.diff_stats()
        rows = [
            ("keyframes", f(a.keyframes, "d"), f(b.keyframes, "d")),
            ("published estimates", f(a.published, "d"), f(b.published, "d")),
            ("keyframe error RMSE [m]", f(a.keyframe_error.get("position_rmse_m")),
             f(b.keyframe_error.get("position_rmse_m"))),
            ("keyframe error RMSE [deg]", f(a.keyframe_error.get("rotation_rmse_deg")),
             f(b.keyframe_error.get("rotation_rmse_deg"))),
            ("published error RMSE [m]", f(a.published_error.get("position_rmse_m")),
             f(b.published_error.get("position_rmse_m"))),
            ("telemetry error RMSE [m]", f(a.telemetry_error.get("position_rmse_m")),
             f(b.telemetry_error.get("position_rmse_m"))),
            ("correspondences / keyframe", f(a.correspondences_mean, ".1f"), f(b.correspondences_mean, ".1f")),
            ("keyframe latency p50 [ms]", f(a.latency_p50_ms, ".1f"), f(b.latency_p50_ms, ".1f")),
            ("keyframe latency p99 [ms]", f(a.latency_p99_ms, ".1f"), f(b.latency_p99_ms, ".1f")),
        ]
        for k in sorted(set(a.stage_mean_ms) | set(b.stage_mean_ms)):
            rows.append((f"  {k} mean [ms]", f(a.stage_mean_ms.get(k), ".1f"), f(b.stage_mean_ms.get(k), ".1f")))
        lines = [f"A: {a.path}", f"B: {b.path}", f"{'':30s}{'A':>12s}{'B':>12s}"]
        lines += [f"{name:30s}{x:>12s}{y:>12s}" for name, x, y in rows]
        lines.append(
            f"matched keyframes {len(self.pairs)} (|dt| <= {self.max_dt_usec / 1e3:.0f} ms), only in A "
            f"{len(self.only_a_usec)}, only in B {len(self.only_b_usec)}"
        )
        lines.append(
            f"B - A keyframe pose: position max {f(d['position_diff_max_m'], '.3g')} m, rms "
            f"{f(d['position_diff_rms_m'], '.3g')} m; rotation max {f(d['rotation_diff_max_deg'], '.3g')} deg; "
            f"correspondences {f(d['correspondences_diff_mean'], '+.2f')} per keyframe"
        )
        if self.published_common:
            lines.append(
                f"published at the same ticks: {self.published_common}, max difference "
                f"{f(self.published_max_position_diff_m, '.3g')} m / "
                f"{f(self.published_max_rotation_diff_deg, '.3g')} deg"
            )
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def match_times(ta: NDArray[np.int64], tb: NDArray[np.int64], max_dt_usec: int) -> list[tuple[int, int]]:
    """Index pairs (i, j) of mutually nearest times with ``|ta[i] - tb[j]| <= max_dt_usec`` (both sorted)."""
    if len(ta) == 0 or len(tb) == 0:
        return []

    def nearest(x: NDArray[np.int64], ref: NDArray[np.int64]) -> NDArray[np.int64]:
        j = np.clip(np.searchsorted(ref, x), 1, len(ref) - 1) if len(ref) > 1 else np.zeros(len(x), np.int64)
        if len(ref) == 1:
            return j
        left = np.abs(x - ref[j - 1]) <= np.abs(ref[j] - x)
        return np.where(left, j - 1, j)

    ja = nearest(ta, tb)
    ib = nearest(tb, ta)
    out = []
    for i, j in enumerate(ja):
        if ib[j] == i and abs(int(ta[i]) - int(tb[j])) <= max_dt_usec:
            out.append((i, int(j)))
    return out


def compare_runs(
    a_path: str | os.PathLike[str], b_path: str | os.PathLike[str], max_dt_s: float = 0.05
) -> Comparison:
    """Compare two sessions (e.g. a flight and its replay, or two configs on one log).

    Keyframes are matched by frame time (mutually nearest within ``max_dt_s``); their optimised poses are
    differenced, and each is scored against its own run's ground truth when present."""
    ra, rb = load_run(a_path), load_run(b_path)
    max_dt = round(max_dt_s * 1e6)
    ka = [k for k in ra.keyframes if k.T_world_body_optimised is not None]
    kb = [k for k in rb.keyframes if k.T_world_body_optimised is not None]
    ta = np.array([k.time_usec for k in ka], dtype=np.int64)
    tb = np.array([k.time_usec for k in kb], dtype=np.int64)
    pairs_idx = match_times(ta, tb, max_dt)

    def gt_err(run: RunData, k: KeyframeRecord) -> tuple[float, float]:
        assert k.T_world_body_optimised is not None
        tr = Track.of([k.time_usec], [k.T_world_body_optimised])
        e = error_series(run.groundtruth, tr)
        return (float(e.position_m[0]), float(e.rotation_deg[0])) if len(e.time_usec) else (math.nan, math.nan)

    pairs = []
    for i, j in pairs_idx:
        x, y = ka[i], kb[j]
        assert x.T_world_body_optimised is not None and y.T_world_body_optimised is not None
        dp, dr = x.T_world_body_optimised.distance_to(y.T_world_body_optimised)
        ea, eb = gt_err(ra, x), gt_err(rb, y)
        pairs.append(KeyframePair(x.time_usec, y.time_usec, dp, math.degrees(dr), ea[0], eb[0], ea[1], eb[1],
                                  _n_corr(x), _n_corr(y), x.latency_ms, y.latency_ms))
    matched_a = {i for i, _ in pairs_idx}
    matched_b = {j for _, j in pairs_idx}
    # published estimates at identical tick times (a replay keeps the recorded ticks)
    pa = {int(t): i for i, t in enumerate(ra.published.time_usec)}
    common = [(pa[int(t)], j) for j, t in enumerate(rb.published.time_usec) if int(t) in pa]
    pdp = [float(np.linalg.norm(ra.published.pos_ned_m[i] - rb.published.pos_ned_m[j])) for i, j in common]
    pdr = [math.degrees(rotation_angle_rad(ra.published.R[i], rb.published.R[j])) for i, j in common]
    notes = []
    if not pairs:
        notes.append("no keyframes matched in time: are these runs of the same flight?")
    if len(ra.groundtruth) == 0 or len(rb.groundtruth) == 0:
        notes.append("ground truth missing in " + " and ".join(
            n for n, r in (("A", ra), ("B", rb)) if len(r.groundtruth) == 0) + ": no errors for it")
    return Comparison(
        a=run_metrics(ra),
        b=run_metrics(rb),
        max_dt_usec=max_dt,
        pairs=tuple(pairs),
        only_a_usec=tuple(int(ta[i]) for i in range(len(ta)) if i not in matched_a),
        only_b_usec=tuple(int(tb[j]) for j in range(len(tb)) if j not in matched_b),
        published_common=len(common),
        published_max_position_diff_m=max(pdp, default=math.nan),
        published_max_rotation_diff_deg=max(pdr, default=math.nan),
        t0_usec=min(ra.t0_usec, rb.t0_usec),
        notes=tuple(notes),
    )


def write_comparison(cmp: Comparison, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """``compare.json`` and ``compare.png`` (per-keyframe difference, errors, correspondences, latency)."""
    d = Path(out_dir)
    _mkdir(d)
    js = d / "compare.json"
    try:
        js.write_text(json.dumps(cmp.to_json(), indent=2))
    except OSError as exc:
        raise LogError(f"{js}: cannot write: {exc.strerror}") from None
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5))
    t = np.array([p.time_a_usec - cmp.t0_usec for p in cmp.pairs], dtype=np.float64) / 1e6
    ax = axes[0, 0]
    if len(t):
        ax.semilogy(t, np.maximum([p.position_diff_m for p in cmp.pairs], 1e-16), "b.-", lw=0.8,
                    label="position [m]")
        ax.semilogy(t, np.maximum([p.rotation_diff_deg for p in cmp.pairs], 1e-16), "m.-", lw=0.8,
                    label="rotation [deg]")
        ax.legend(fontsize=8)
    ax.set_title("B - A: optimised keyframe pose difference (0 drawn at 1e-16)")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    ax = axes[0, 1]
    ea = np.array([p.error_a_m for p in cmp.pairs])
    eb = np.array([p.error_b_m for p in cmp.pairs])
    if len(t) and (np.any(np.isfinite(ea)) or np.any(np.isfinite(eb))):
        ax.plot(t, ea, "b.-", lw=0.8, label="A")
        ax.plot(t, eb, "r.--", lw=0.8, label="B")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no ground truth", ha="center", va="center", transform=ax.transAxes)
    ax.set_title("keyframe position error vs ground truth [m]")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    ax = axes[1, 0]
    if len(t):
        ax.plot(t, [p.correspondences_a for p in cmp.pairs], "b.-", lw=0.8, label="A")
        ax.plot(t, [p.correspondences_b for p in cmp.pairs], "r.--", lw=0.8, label="B")
        ax.legend(fontsize=8)
    ax.set_title("correspondences per keyframe")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    ax = axes[1, 1]
    la = np.array([p.latency_a_ms for p in cmp.pairs])
    lb = np.array([p.latency_b_ms for p in cmp.pairs])
    la, lb = la[np.isfinite(la)], lb[np.isfinite(lb)]
    if len(la) or len(lb):
        both = np.concatenate([la, lb])
        bins = np.linspace(float(both.min()) - 1.0, float(both.max()) + 1.0, 30)
        ax.hist([la, lb], bins=bins, label=["A", "B"], color=["tab:blue", "tab:red"], alpha=0.8)
        ax.legend(fontsize=8)
    ax.set_title("keyframe latency [ms]")
    ax.grid(alpha=0.3)
    fig.suptitle(f"A: {Path(cmp.a.path).name}   B: {Path(cmp.b.path).name}", fontsize=10)
    fig.tight_layout()
    png = _save(fig, d / "compare.png")
    return {"json": js, "png": png}
