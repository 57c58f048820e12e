"""The inspection report (``companion report``): ``report.html`` (self-contained, figures embedded),
``summary.json`` and the figures (:func:`write_report`)."""

from __future__ import annotations

import base64
import html
import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import LogError
from companion.io import log_schema as ls
from companion.io.log_schema import AnnotationRecord, ImageRecord
from companion.io.mcap_read import iter_messages
from companion.reporting.runs import (
    _ROW_NAMES,
    BASELINE_DEFINITIONS,
    HEALTH_COLOURS,
    RunData,
    _json_safe,
    _mkdir,
    _n_corr,
    _percentile,
    _plt,
    _save,
    error_series,
    load_run,
    publish_rate_hz,
    run_metrics,
)

log = logging.getLogger(__name__)


# ---- the inspection report ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ReportResult:
    out_dir: Path
    html: Path
    summary_json: Path
    figures: Mapping[str, Path]
    summary: Mapping[str, Any]


def health_intervals(run: RunData) -> list[tuple[str, int, int, str]]:
    """(state, start_usec, end_usec, reason) from the health transitions to the end of the session."""
    h = run.health
    end = run.time_range_usec[1]
    out = []
    for i, r in enumerate(h):
        stop = h[i + 1].time_usec if i + 1 < len(h) else end
        out.append((r.state, r.time_usec, max(stop, r.time_usec), r.reason))
    return out


def summarise(run: RunData) -> dict[str, Any]:
    """The numbers of ``summary.json`` (see :func:`write_report`)."""
    m = run_metrics(run)
    t0, t1 = run.time_range_usec
    durations: dict[str, float] = {}
    for state, a, b, _ in health_intervals(run):
        durations[state] = durations.get(state, 0.0) + (b - a) / 1e6
    kfs = run.keyframes
    min_corr = int(run.config_section("health").get("min_correspondences", 6))
    session = run.metadata.get(ls.SESSION_METADATA_NAME, {})
    turbine = run.config_section("turbine")
    perception = run.config_section("perception")
    return _json_safe({
        "log": run.path,
        "app": session.get("app"),
        "created_unix_s": session.get("created_unix_s"),
        "turbine": turbine.get("name"),
        "perception": perception.get("mode"),
        "model": run.metadata.get("model", {}).get("path"),
        "start_usec": t0,
        "duration_s": (t1 - t0) / 1e6,
        "keyframes": len(kfs),
        "published_estimates": len(run.published),
        "publish_rate_hz": publish_rate_hz(run.published.time_usec),
        "reset_counter_max": int(run.reset_counters.max()) if len(run.reset_counters) else 0,
        "has_groundtruth": len(run.groundtruth) > 0,
        "error_vs_groundtruth": {
            "telemetry": m.telemetry_error,
            "telemetry_smoothed": m.telemetry_smoothed_error,
            "published": m.published_error,
            "optimised_keyframes": m.keyframe_error,
            "definitions": {
                **BASELINE_DEFINITIONS, "telemetry_source": run.telemetry_source,
                "published_source": ls.TOPIC_POSE_RECEIVED if len(run.received) else ls.TOPIC_POSE_PUBLISHED},
        } if len(run.groundtruth) else None,
        "published_position_std_m": {
            "median": _percentile(np.linalg.norm(run.published_pos_std_m, axis=1), 50)
            if len(run.published_pos_std_m) else None,
            "p95": _percentile(np.linalg.norm(run.published_pos_std_m, axis=1), 95)
            if len(run.published_pos_std_m) else None,
        },
        "keyframe_latency_ms": {
            "p50": m.latency_p50_ms,
            "p95": _percentile([k.latency_ms for k in kfs], 95),
            "p99": m.latency_p99_ms,
            "max": _percentile([k.latency_ms for k in kfs], 100),
        },
        "stage_mean_ms": m.stage_mean_ms,
        "correspondences_per_keyframe": {
            "mean": m.correspondences_mean,
            "points_mean": m.points_mean,
            "lines_mean": m.lines_mean,
            "min": min((_n_corr(k) for k in kfs), default=None),
            "below_min": sum(1 for k in kfs if _n_corr(k) < min_corr),
            "min_required": min_corr,
        },
        "health_seconds": durations,
        "health_events": [
            {"t_s": (h.time_usec - t0) / 1e6, "state": h.state, "quality_percent": h.quality_percent,
             "reason": h.reason} for h in run.health
        ],
    })


def _figure_path3d(run: RunData, path: Path) -> Path:
    plt = _plt()
    fig = plt.figure(figsize=(13, 6))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    tracks = (
        (run.groundtruth, "ground truth", "k", "-"),
        (run.telemetry, "telemetry (GPS/IMU)", "tab:red", "-"),
        (run.published, "published", "tab:green", "-"),
        (run.optimised, "optimised keyframes", "tab:blue", "o"),
    )
    skel = run.skeleton_points_m
    if skel is not None:
        for n, (i, j) in enumerate(run.skeleton_lines):
            xs, ys, zs = skel[[i, j], 1], skel[[i, j], 0], -skel[[i, j], 2]
            kw = {"label": "turbine"} if n == 0 else {}
            ax.plot(xs, ys, zs, color="0.55", lw=3, **kw)
            ax2.plot(xs, ys, color="0.55", lw=3, **kw)
    pts_all = [skel] if skel is not None else []
    for tr, label, colour, style in tracks:
        if not len(tr):
            continue
        p = tr.pos_ned_m
        pts_all.append(p)
        if style == "o":
            ax.scatter(p[:, 1], p[:, 0], -p[:, 2], color=colour, s=10, label=label)
            ax2.scatter(p[:, 1], p[:, 0], color=colour, s=10, label=label)
        else:
            ax.plot(p[:, 1], p[:, 0], -p[:, 2], color=colour, lw=1.0, label=label)
            ax2.plot(p[:, 1], p[:, 0], color=colour, lw=1.0, label=label)
    if pts_all:  # equal scale on all axes so the turbine looks like one
        allp = np.concatenate(pts_all)
        c = 0.5 * (allp.min(axis=0) + allp.max(axis=0))
        r = 0.5 * float(np.max(allp.max(axis=0) - allp.min(axis=0))) + 1.0
        ax.set_xlim(c[1] - r, c[1] + r)
        ax.set_ylim(c[0] - r, c[0] + r)
        ax.set_zlim(-c[2] - r, -c[2] + r)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("up [m]")
    ax.set_title("flight path around the turbine (3D)")
    ax.legend(loc="upper left", fontsize=8)
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.set_xlabel("east [m]")
    ax2.set_ylabel("north [m]")
    ax2.set_title("seen from above")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _figure_error(run: RunData, path: Path) -> Path:
    plt = _plt()
    t0 = run.t0_usec
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(11, 6), sharex=True)
    if len(run.groundtruth):
        for tr, label, colour, style in ((run.telemetry, "telemetry", "tab:red", "-"),
                                         (run.published, "published", "tab:green", "-"),
                                         (run.optimised, "optimised keyframes", "tab:blue", "o")):
            e = error_series(run.groundtruth, tr)
            if not len(e.time_usec):
                continue
            ts = (e.time_usec - t0) / 1e6
            kw: dict[str, Any] = {"ms": 3, "ls": "none", "marker": "o"} if style == "o" else {"lw": 0.9}
            ax1.plot(ts, e.position_m, color=colour, label=label, **kw)
            ax2.plot(ts, e.rotation_deg, color=colour, label=label, **kw)
        ax1.set_ylabel("position error [m]")
        ax2.set_ylabel("rotation error [deg]")
        ax1.set_title("error against ground truth")
    else:
        ts = (run.published_cov_time_usec - t0) / 1e6
        if len(ts):
            for k, (axis, colour) in enumerate(zip("NED", ("tab:blue", "tab:orange", "tab:green"), strict=True)):
                ax1.plot(ts, run.published_pos_std_m[:, k], color=colour, lw=0.9, label=f"sigma {axis}")
            ax2.plot(ts, run.reset_counters, "k-", lw=0.9, label="reset counter")
        ax1.set_ylabel("published position std [m]")
        ax2.set_ylabel("reset counter")
        from matplotlib.ticker import MaxNLocator

        ax2.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax1.set_title("no ground truth: published covariance over time")
    _shade_health(ax1, run)
    _shade_health(ax2, run)
    ax2.set_xlabel("time [s]")
    for a in (ax1, ax2):
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return _save(fig, path)


def _shade_health(ax: Any, run: RunData) -> None:
    for state, a, b, _ in health_intervals(run):
        if state in ("LOST", "DEGRADED"):
            ax.axvspan((a - run.t0_usec) / 1e6, (b - run.t0_usec) / 1e6, color=HEALTH_COLOURS[state], alpha=0.12,
                       lw=0)


def _figure_health(run: RunData, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 2.6))
    t0 = run.t0_usec
    seen: set[str] = set()
    for state, a, b, _ in health_intervals(run):
        colour = HEALTH_COLOURS.get(state, "#cccccc")
        ax.barh(0, (b - a) / 1e6, left=(a - t0) / 1e6, height=0.6, color=colour,
                label=None if state in seen else state.lower().replace("_", " "))
        seen.add(state)
    ax2 = ax.twinx()
    if run.health:
        ts = [(h.time_usec - t0) / 1e6 for h in run.health] + [(run.time_range_usec[1] - t0) / 1e6]
        q = [h.quality_percent for h in run.health] + [run.health[-1].quality_percent]
        ax2.step(ts, q, "k-", where="post", lw=1.0)
    ax2.set_ylim(0, 105)
    ax2.set_ylabel("quality [%]")
    ax.set_yticks([])
    ax.set_xlim(0, max((run.time_range_usec[1] - t0) / 1e6, 1e-3))
    ax.set_xlabel("time [s]")
    ax.set_title("localisation health", loc="right")
    if seen:
        ax.legend(fontsize=8, loc="lower left", ncol=5, bbox_to_anchor=(0.0, 1.02), frameon=False)
    else:
        ax.text(0.5, 0.5, "no health records", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    return _save(fig, path)


def _figure_latency(run: RunData, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    lat = np.array([k.latency_ms for k in run.keyframes], dtype=np.float64)
    lat = lat[np.isfinite(lat)]
    if len(lat):
        ax.hist(lat, bins=min(40, max(5, len(lat) // 2)), color="tab:blue", alpha=0.85)
        for q, style in ((50, "--"), (99, ":")):
            v = float(np.percentile(lat, q))
            ax.axvline(v, color="k", ls=style, lw=1.0, label=f"p{q} {v:.0f} ms")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no keyframes", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("frame-to-estimate latency [ms]")
    ax.set_ylabel("keyframes")
    ax.set_title("keyframe latency")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _figure_detections(run: RunData, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 3.5))
    kfs = run.keyframes
    if kfs:
        ts = np.array([(k.time_usec - run.t0_usec) / 1e6 for k in kfs])
        pts = np.array([k.counts.get("points", 0) for k in kfs])
        lines = np.array([k.counts.get("lines", 0) for k in kfs])
        w = 0.6 * float(np.median(np.diff(ts))) if len(ts) > 1 else 0.2
        ax.bar(ts, lines, width=w, color="tab:orange", label="line samples")
        ax.bar(ts, pts, width=w, bottom=lines, color="tab:blue", label="points")
        ax.axhline(int(run.config_section("health").get("min_correspondences", 6)), color="tab:red", ls="--",
                   lw=1.0, label="minimum for a good keyframe")
        ax.legend(fontsize=8, loc="upper right")
    else:
        ax.text(0.5, 0.5, "no keyframes", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("correspondences")
    ax.set_title("detections per keyframe")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _save(fig, path)


def _figure_gallery(run: RunData, path: Path, n: int = 4) -> Path | None:
    """A few keyframes (evenly spread) with their correspondences on the camera frame."""
    kfs = run.keyframes
    if not kfs:
        return None
    pick = sorted({kfs[int(round(i))].time_usec for i in np.linspace(0, len(kfs) - 1, min(n, len(kfs)))})
    want = set(pick)
    images: dict[int, ImageRecord] = {}
    ann: dict[int, AnnotationRecord] = {}
    for rec in iter_messages(run.path, [ls.TOPIC_CAMERA_IMAGE, ls.TOPIC_SEARCH_ANNOTATIONS]):
        if rec.time_usec in want:
            if isinstance(rec, ImageRecord) and rec.time_usec not in images:
                images[rec.time_usec] = rec
            elif isinstance(rec, AnnotationRecord):
                ann[rec.time_usec] = rec
    pick = [t for t in pick if t in images]
    if not pick:
        return None
    cam_w = run.config_section("camera").get("width_px")
    plt = _plt()
    cols = min(2, len(pick))
    rows = (len(pick) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6.0 * cols, 4.6 * rows), squeeze=False)
    by_time = {k.time_usec: k for k in kfs}
    for ax in axes.ravel():
        ax.axis("off")
    for ax, t in zip(axes.ravel(), pick, strict=False):
        rgb = images[t].decode_rgb()
        s = rgb.shape[1] / float(cam_w) if cam_w else 1.0
        ax.imshow(rgb)
        a = ann.get(t)
        if a is not None and len(a.measured_uv_px):
            pr, me = a.predicted_uv_px * s, a.measured_uv_px * s
            for p, q in zip(pr, me, strict=True):
                ax.plot([p[0], q[0]], [p[1], q[1]], color="yellow", lw=0.8)
            ax.scatter(pr[:, 0], pr[:, 1], s=8, color="#3399ff", label="predicted")
            ax.scatter(me[:, 0], me[:, 1], s=8, color="#22ff44", label="measured")
        k = by_time[t]
        ax.set_title(f"keyframe {k.index} at {(t - run.t0_usec) / 1e6:.1f} s: {k.counts.get('points', 0)} points, "
                     f"{k.counts.get('lines', 0)} line samples", fontsize=9)
    fig.tight_layout()
    return _save(fig, path, dpi=80)


_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.15em; margin-top: 1.6em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; font-size: 0.92em; } td, th { padding: 3px 10px; text-align: left; }
tr:nth-child(even) { background: #f5f5f5; } .num { text-align: right; font-variant-numeric: tabular-nums; }
img { max-width: 100%; } .muted { color: #777; font-size: 0.88em; }
"""


def _fmt(v: Any, spec: str = ".2f", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{format(v, spec)}{unit}"


def _html(summary: Mapping[str, Any], figures: Mapping[str, Path], titles: Mapping[str, str]) -> str:
    e = html.escape
    s = summary
    rows = [
        ("Turbine", e(str(s.get("turbine") or "n/a"))),
        ("Recorded by", e(str(s.get("app") or "n/a"))),
        ("Duration", _fmt(s.get("duration_s"), ".1f", " s")),
        ("Perception", e(str(s.get("perception") or "n/a"))),
        ("Keyframes", str(s.get("keyframes"))),
        ("Estimates published", f"{s.get('published_estimates')} at {_fmt(s.get('publish_rate_hz'), '.1f', ' Hz')}"),
        ("Re-initialisations (reset counter)", str(s.get("reset_counter_max"))),
        ("Keyframe latency p50 / p99", f"{_fmt(s['keyframe_latency_ms']['p50'], '.0f')} / "
                                       f"{_fmt(s['keyframe_latency_ms']['p99'], '.0f')} ms"),
        ("Correspondences per keyframe (mean / min)",
         f"{_fmt(s['correspondences_per_keyframe']['mean'], '.1f')} / "
         f"{_fmt(s['correspondences_per_keyframe']['min'], 'd')}"),
        ("Keyframes below the minimum", str(s["correspondences_per_keyframe"]["below_min"])),
    ]
    err = s.get("error_vs_groundtruth")
    if err:
        for name in ("telemetry", "telemetry_smoothed", "published", "optimised_keyframes"):
            st = err.get(name) or {}
            if not st.get("n"):
                continue
            label = _ROW_NAMES.get(name, name.replace("_", " "))
            rows.append((f"Error vs ground truth, {label} (RMSE / max)",
                         f"{_fmt(st.get('position_rmse_m'), '.3f')} / {_fmt(st.get('position_max_m'), '.3f')} m, "
                         f"{_fmt(st.get('rotation_rmse_deg'), '.2f')} deg RMSE"))
    else:
        ps = s.get("published_position_std_m") or {}
        rows.append(("Published position std (median / p95)",
                     f"{_fmt(ps.get('median'), '.3f')} / {_fmt(ps.get('p95'), '.3f')} m"))
    hs = s.get("health_seconds") or {}
    rows.append(("Time per health state", ", ".join(f"{k.lower().replace('_', ' ')} {v:.1f} s"
                                                    for k, v in hs.items()) or "n/a"))
    table = "\n".join(f"<tr><td>{k}</td><td class='num'>{v}</td></tr>" for k, v in rows)
    events = "\n".join(
        f"<tr><td class='num'>{ev['t_s']:.2f} s</td><td>{e(str(ev['state']))}</td>"
        f"<td class='num'>{_fmt(ev['quality_percent'], '.0f')} %</td><td>{e(str(ev['reason']))}</td></tr>"
        for ev in s.get("health_events", [])
    ) or "<tr><td colspan='4'>none recorded</td></tr>"
    sections = []
    for key, p in figures.items():
        data = base64.b64encode(p.read_bytes()).decode("ascii")
        sections.append(f"<h2>{e(titles.get(key, key))}</h2>\n<img alt='{e(key)}' src='data:image/png;base64,{data}'>"
                        f"\n<p class='muted'>also saved as {e(p.name)}</p>")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>turbine-loc inspection report</title>
<style>{_CSS}</style></head><body>
<h1>Inspection flight report</h1>
<p class="muted">{e(str(s.get('log')))}</p>
<h2>Summary</h2>
<table>{table}</table>
<h2>Health events</h2>
<table><tr><th>time</th><th>state</th><th>quality</th><th>reason</th></tr>{events}</table>
{''.join(sections)}
<p class="muted">Times are seconds since the start of the log. Positions in the autopilot's local NED frame
(plotted east / north / up). Generated by turbine-loc <code>companion report</code>.</p>
</body></html>
"""


_TITLES = {
    "path3d": "Flight path around the turbine",
    "error": "Error over time",
    "health": "Health timeline",
    "latency": "Keyframe latency",
    "detections": "Detections per keyframe",
    "keyframes": "Keyframes with their correspondences",
}


def write_report(
    log_path: str | os.PathLike[str], out_dir: str | os.PathLike[str], extra: Sequence[str | os.PathLike[str]] = ()
) -> ReportResult:
    """Write ``report.html``, ``summary.json`` and the figures (PNG) for one session into ``out_dir``; ``extra``:
    files beside it on its clock (a live ``sitl fly``'s ``truth.mcap``: raw telemetry, the estimates as received)."""
    run = load_run(log_path, extra)
    d = Path(out_dir)
    _mkdir(d)
    figs: dict[str, Path] = {
        "path3d": _figure_path3d(run, d / "path3d.png"),
        "error": _figure_error(run, d / ("error.png" if len(run.groundtruth) else "covariance.png")),
        "health": _figure_health(run, d / "health.png"),
        "latency": _figure_latency(run, d / "latency.png"),
        "detections": _figure_detections(run, d / "detections.png"),
    }
    gallery = _figure_gallery(run, d / "keyframes.png")
    if gallery is not None:
        figs["keyframes"] = gallery
    titles = dict(_TITLES)
    if not len(run.groundtruth):
        titles["error"] = "Published covariance over time (no ground truth in this log)"
    summary = summarise(run)
    summary["figures"] = {k: p.name for k, p in figs.items()}
    sj, hp = d / "summary.json", d / "report.html"
    try:
        sj.write_text(json.dumps(summary, indent=2))
        hp.write_text(_html(summary, figs, titles), encoding="utf-8")
    except OSError as exc:
        raise LogError(f"{d}: cannot write the report: {exc.strerror}") from None
    return ReportResult(out_dir=d, html=hp, summary_json=sj, figures=figs, summary=summary)
