"""Detection errors of the shipped CNN against the projected truth, per channel, for an error budget.

``python -m sitl.error_budget [--scenario NAME] [--every-s 1.5] [--offset-px 4] [--json OUT]``

On frames of a scenario's flight (the true world: its ``benign`` profile, so the companion's turbine is the true
one), the network is given the prior a locked estimator would give it (the skeleton projected through the TRUE
pose) and the pipeline's own association (search, occlusion, edge refinement: :class:`LocalisationPipeline`'s
``measure``) is run AT the true pose: every residual ``measured - projected`` is then a detection error alone.

Reported per channel (points: base/top/hub/tip, 2-D px; lines: tower/nacelle/blade, signed px along the search
normal), in heatmap pixels: RMS, the part that is a per-keyframe bias of each line (the mean over a line's samples,
which the graph cannot average away across that line's samples) and the rest (noise along the line); their
dependence on range and on the blades' apparent width. The *prior pull*: the prior moved by ``offset_px`` in
u and in v, and how far the detections follow (1 = they sit on the prior, 0 = the image alone decides).
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.app.perception import make_perception
from companion.app.pipeline import LocalisationPipeline
from companion.core.edges import ambiguous_samples, body_width_range_m, prepare_gray, refine_lines
from companion.core.heatmaps import PRIOR_SIGMA_PX, project_skeleton, render_heatmaps
from companion.core.occlusion import occluded_line_samples
from companion.core.search import Correspondences, Occlusion, find_correspondences
from companion.core.skeleton import LINE_CLASSES, POINT_CLASSES
from companion.io.config import load_config
from companion.io.frame_source import Frame
from sitl.companion_config import write_companion_config
from sitl.scenario import load_scenario
from sitl.sim_camera import SimCamera


def measure_at(pipe: LocalisationPipeline, frame: Frame, heat: np.ndarray, T_world_cam: Any) -> Correspondences:
    """The pipeline's association at ``T_world_cam`` (as ``LocalisationPipeline.process``'s ``measure``)."""
    c = find_correspondences(heat, pipe.cam_hm, T_world_cam, pipe.skeleton, pipe.search)
    if pipe.search.occlusion is not Occlusion.KEEP and c.n_lines:
        covered = occluded_line_samples(
            pipe.cam_hm, T_world_cam, pipe.skeleton.points_ned_m, pipe.turbine.appearance, c.line_index,
            c.line_world_ned_m, pipe.search.occlusion_margin_px, pipe.search.min_depth_m,
            nearer_too=pipe.search.occlusion is Occlusion.BOTH,
        )
        if covered.any():
            c = c.subset(np.ones(c.n_points, dtype=bool), ~covered)
    if pipe.edges.enabled and c.n_lines:
        gray = prepare_gray(frame.rgb, pipe.edges)
        pts = pipe.skeleton.points_ned_m
        widths = body_width_range_m(pipe.turbine.appearance, pts, c.line_index, c.line_world_ned_m)
        amb = ambiguous_samples(pipe.cam, T_world_cam, pts, c.line_index, c.line_world_ned_m,
                                pipe._body_max_width_m, pipe.edges.margin_px)
        widths[amb] = np.nan
        c, _ = refine_lines(gray, pipe.cam, pipe.cam_hm, c, T_world_cam, widths, pipe.edges)
    return c


def _sample_rows(t_usec: int, T_world_cam: Any, pipe: LocalisationPipeline, c: Correspondences, kind: str
                 ) -> list[list[float]]:
    """Per line sample: [t_s, refined?, line, depth_m, apparent blade chord px (heatmap), signed residual px, score]."""
    if c.n_lines == 0:
        return []
    z = T_world_cam.inverse().apply(c.line_world_ned_m)[:, 2]
    a = pipe.turbine.appearance
    hub = pipe.skeleton.points_ned_m[2]
    r_m = np.linalg.norm(c.line_world_ned_m - hub, axis=1) / max(pipe.turbine.blade_length_m, 1e-9)
    chord = a.blade_root_chord_m + (a.blade_tip_chord_m - a.blade_root_chord_m) * np.clip(r_m, 0, 1)
    w = pipe.cam_hm.fx_px * chord / z
    res = np.sum((c.line_uv_px - c.line_pred_uv_px) * c.line_normal_px, axis=1)
    k = 1.0 if kind == "refined" else 0.0
    return [[t_usec / 1e6, k, int(c.line_index[i]), float(z[i]), float(w[i]), float(res[i]), float(c.line_score[i])]
            for i in range(c.n_lines)]


def _shift(h: np.ndarray, du: int, dv: int) -> np.ndarray:
    out = np.zeros_like(h)
    H, W = h.shape[1:]
    out[:, max(dv, 0):H + min(dv, 0), max(du, 0):W + min(du, 0)] = h[:, max(-dv, 0):H - max(dv, 0),
                                                                      max(-du, 0):W - max(du, 0)]
    return out


def run(scenario_name: str, every_s: float, offset_px: int, out_dir: Path, cache: list | None = None
        ) -> dict[str, Any]:
    """The statistics above; ``cache``: appended (t_usec, T_world_cam 4x4, rgb, heatmaps) per keyframe."""
    sc = load_scenario(scenario_name, errors="benign")
    cfg = load_config(write_companion_config(out_dir / "companion.toml", sc, mavlink_url="udpin://127.0.0.1:14540",
                                             camera_url="tcp://127.0.0.1:0"))
    perception = make_perception(cfg.perception, cfg.camera, cfg.turbine.skeleton())
    pipe = LocalisationPipeline.from_config(cfg, perception)
    cam = SimCamera(sc)
    f_hm = pipe.cam_hm.fx_px
    chord_mid = 0.5 * (sc.turbine.appearance.blade_root_chord_m + sc.turbine.appearance.blade_tip_chord_m)
    raw_line: defaultdict[str, list[float]] = defaultdict(list)
    ref_line: defaultdict[str, list[float]] = defaultdict(list)
    pts: defaultdict[str, list[list[float]]] = defaultdict(list)
    per_line_bias: defaultdict[str, list[float]] = defaultdict(list)
    per_line_noise: defaultdict[str, list[float]] = defaultdict(list)
    pull_pt: defaultdict[str, list[float]] = defaultdict(list)
    pull_ln: defaultdict[str, list[float]] = defaultdict(list)
    rows: list[dict[str, Any]] = []
    samples: list[list[float]] = []
    t_us = int(2e6)
    while t_us <= sc.duration_usec:
        f = cam.frame_at(t_us)
        t_us += int(every_s * 1e6)
        if f.blank or sc.in_view_gap(f.t_usec):
            continue
        T = f.T_world_cam
        frame = Frame(f.t_usec, 0, f.rgb, None, f.meta())
        proj = project_skeleton(pipe.cam_hm, T, pipe.skeleton)
        if proj.visible_fraction() == 0:
            continue
        prior = render_heatmaps(proj, PRIOR_SIGMA_PX)
        heat = perception.heatmaps(frame, prior)
        if cache is not None:
            cache.append((f.t_usec, T.as_matrix(), f.rgb, heat))
        c = measure_at(pipe, frame, heat, T)
        craw = find_correspondences(heat, pipe.cam_hm, T, pipe.skeleton, pipe.search)
        hub_z = float(T.inverse().apply(pipe.skeleton.points_ned_m[2:3])[0, 2])
        blade_w = f_hm * chord_mid / hub_z
        row: dict[str, Any] = {"t_s": f.t_usec / 1e6, "hub_range_m": hub_z, "blade_width_hm_px": blade_w}
        for i in range(c.n_points):
            name = POINT_CLASSES[int(c.point_index[i])].name.lower()
            pts[name].append((c.point_uv_px[i] - c.point_pred_uv_px[i]).tolist())
        samples.extend(_sample_rows(f.t_usec, T, pipe, craw, "raw"))
        samples.extend(_sample_rows(f.t_usec, T, pipe, c, "refined"))
        for cc, store in ((craw, raw_line), (c, ref_line)):
            r = np.sum((cc.line_uv_px - cc.line_pred_uv_px) * cc.line_normal_px, axis=1)
            for li in range(5):
                m = cc.line_index == li
                if not m.any():
                    continue
                name = LINE_CLASSES[li].name.lower()
                store[name].extend(r[m].tolist())
                if store is ref_line:
                    row[f"line{li}_mean_px"] = float(r[m].mean())
                    row[f"line{li}_n"] = int(m.sum())
                    if m.sum() >= 3:
                        per_line_bias[name].append(float(r[m].mean()))
                        per_line_noise[name].extend((r[m] - r[m].mean()).tolist())
        # the prior pull: the prior moved by offset_px in u, then in v; detections at the true pose again
        for du, dv in ((offset_px, 0), (0, offset_px)):
            h2 = perception.heatmaps(frame, _shift(prior, du, dv))
            c2 = find_correspondences(h2, pipe.cam_hm, T, pipe.skeleton, pipe.search)
            d = np.array([du, dv], float)
            for i in range(craw.n_points):
                j = np.nonzero(c2.point_index == craw.point_index[i])[0]
                if len(j):
                    name = POINT_CLASSES[int(craw.point_index[i])].name.lower()
                    pull_pt[name].append(float((c2.point_uv_px[j[0]] - craw.point_uv_px[i]) @ d / offset_px**2))
            key0 = {tuple(np.round(w, 6)): k for k, w in enumerate(craw.line_world_ned_m)}
            for k2, w in enumerate(c2.line_world_ned_m):
                k = key0.get(tuple(np.round(w, 6)))
                if k is None:
                    continue
                n = craw.line_normal_px[k]
                dn = float(d @ n)
                if abs(dn) < 0.5 * offset_px:
                    continue
                name = LINE_CLASSES[int(craw.line_index[k])].name.lower()
                pull_ln[name].append(float((c2.line_uv_px[k2] - craw.line_uv_px[k]) @ n / dn))
        rows.append(row)

    def stats2(v: list) -> dict[str, float]:
        a = np.asarray(v, float).reshape(-1, 2)
        return {"n": len(a), "rms_px": float(np.sqrt(np.mean(np.sum(a**2, 1)))), "bias_u_px": float(a[:, 0].mean()),
                "bias_v_px": float(a[:, 1].mean()), "median_px": float(np.median(np.linalg.norm(a, axis=1)))}

    def stats1(v: list) -> dict[str, float]:
        a = np.asarray(v, float)
        return {"n": len(a), "rms_px": float(np.sqrt(np.mean(a**2))), "mean_px": float(a.mean()),
                "median_abs_px": float(np.median(np.abs(a))), "p90_abs_px": float(np.percentile(np.abs(a), 90))}

    res: dict[str, Any] = {
        "scenario": scenario_name, "keyframes": len(rows), "heatmap_px": list(perception.size_px),
        "points": {k: stats2(v) for k, v in pts.items()},
        "lines_raw": {k: stats1(v) for k, v in raw_line.items()},
        "lines_refined": {k: stats1(v) for k, v in ref_line.items()},
        "line_bias_rms_px": {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in per_line_bias.items()},
        "line_noise_rms_px": {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in per_line_noise.items()},
        "prior_pull_points": {k: float(np.median(v)) for k, v in pull_pt.items()},
        "prior_pull_lines": {k: float(np.median(v)) for k, v in pull_ln.items()},
        "rows": rows,
        "samples": samples,
    }
    return res


def keyframe_fit_errors(pipe: LocalisationPipeline, cache: list, prior_m: float = 1.0, prior_deg: float = 3.0
                        ) -> NDArray[np.float64]:
    """(K, 2) position (m) and rotation (deg) error of each cached keyframe's image-only pose: its correspondences
    (``pipe.search``, at the true pose) fitted over 6 DoF from the truth with the graph's default weights (point and
    line sigmas, a line's effective samples, Huber at 1.345 sigmas) and a weak prior (``prior_m``, ``prior_deg``)
    that keeps degenerate views (the tower alone) bounded: the pose error the detections alone give a keyframe."""
    from scipy.optimize import least_squares

    from companion.core.camera import project_camera_points
    from companion.core.frames import Pose, so3_exp
    from companion.core.graph.config import GraphConfig

    g = GraphConfig()
    out = []
    for _, M, rgb, heat in cache:
        T = Pose.from_matrix(M)
        c = measure_at(pipe, Frame(0, 0, rgb, None, {}), np.asarray(heat, np.float32), T)
        if c.n_points + c.n_lines < 8:
            continue
        sl = np.full(c.n_lines, g.line_sigma_px)
        for li in range(5):
            m = c.line_index == li
            if g.line_effective_samples is not None and m.sum() > g.line_effective_samples:
                sl[m] *= np.sqrt(m.sum() / g.line_effective_samples)

        def res(x: NDArray[np.float64], c: Correspondences = c, T: Pose = T, sl: NDArray[np.float64] = sl
                ) -> NDArray[np.float64]:
            Tcw = Pose(T.R @ so3_exp(x[:3]), T.t + x[3:]).inverse()
            r = [np.r_[x[:3] / np.radians(prior_deg), x[3:] / prior_m]]
            if c.n_points:
                p = project_camera_points(pipe.cam_hm, Tcw.apply(c.point_world_ned_m), 0.1).uv_px
                r.append(((p - c.point_uv_px) / g.point_sigma_px).ravel())
            if c.n_lines:
                p = project_camera_points(pipe.cam_hm, Tcw.apply(c.line_world_ned_m), 0.1).uv_px
                r.append(np.sum((p - c.line_uv_px) * c.line_normal_px, axis=1) / sl)
            return np.nan_to_num(np.concatenate(r), nan=100.0)  # behind the camera: far off, not free

        x = least_squares(res, np.zeros(6), loss="huber", f_scale=1.345, x_scale=[0.01] * 3 + [0.1] * 3,
                          max_nfev=200).x
        out.append((float(np.linalg.norm(x[3:])), float(np.degrees(np.linalg.norm(x[:3])))))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="onshore_default")
    ap.add_argument("--every-s", type=float, default=1.5)
    ap.add_argument("--offset-px", type=int, default=4)
    ap.add_argument("--json", type=Path, default=Path("runs/error_budget.json"))
    ap.add_argument("--variant", action="append", default=[], metavar="SEARCH_KEY=VALUE",
                    help="also the keyframe fit with this [search] setting (repeatable; e.g. line_threshold=0.85)")
    a = ap.parse_args()
    a.json.parent.mkdir(parents=True, exist_ok=True)
    cache: list = []
    res = run(a.scenario, a.every_s, a.offset_px, a.json.parent, cache)
    np.savez_compressed(a.json.with_suffix(".npz"), t_usec=np.array([c[0] for c in cache]),
                        T=np.stack([c[1] for c in cache]), rgb=np.stack([c[2] for c in cache]),
                        heat=np.stack([c[3] for c in cache]).astype(np.float16))
    cfg = load_config(a.json.parent / "companion.toml")
    pipe = LocalisationPipeline.from_config(cfg, make_perception(cfg.perception, cfg.camera, cfg.turbine.skeleton()))
    fits: dict[str, Any] = {}
    for label in ["default", *a.variant]:
        if label != "default":
            key, _, val = label.partition("=")
            pipe.search = replace(cfg.search, **{key: type(getattr(cfg.search, key))(val)})
        e = keyframe_fit_errors(pipe, cache)
        fits[label] = {"keyframes": len(e), "pos_rms_m": float(np.sqrt(np.mean(e[:, 0] ** 2))),
                       "pos_median_m": float(np.median(e[:, 0])), "pos_p90_m": float(np.percentile(e[:, 0], 90)),
                       "rot_rms_deg": float(np.sqrt(np.mean(e[:, 1] ** 2)))}
    res["keyframe_fit"] = fits
    a.json.write_text(json.dumps(res, indent=1))
    print(json.dumps({k: v for k, v in res.items() if k != "rows"}, indent=1))


if __name__ == "__main__":
    main()
