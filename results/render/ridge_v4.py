"""v4's blade channel on rendered blade close-ups (6-60 px wide), and the edge refinement there -> ridge_v4.json.

Run from the repository root: ``.venv/bin/python results/render/ridge_v4.py`` (about 10 s on one core).
"network": per geometry (classic: chord centred on the pitch axis; detailed: pitch axis at 30 % of the chord),
background (blade 1 up against the sky, blade 2 down against the ground) and prior (exact, 6 px off), per blade
width: the share of profiles across the blade with one / two or more / no ridge above 0.3, the strongest ridge's
median offset from the projected pitch axis (signed towards the silhouette middle) and the silhouette middle's
offset. "edges": the edge refinement (EdgeConfig defaults) started from the label's ridge (on the axis): how far
it moves the blade samples (towards the silhouette middle).
"""
import json
import os
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from companion.core.camera import CameraIntrinsics
from companion.core.edges import EdgeConfig, body_width_range_m, prepare_gray, refine_lines
from companion.core.frames import Pose, so3_exp
from companion.core.heatmaps import LABEL_SIGMA_PX, PRIOR_SIGMA_PX, project_skeleton, render_heatmaps
from companion.core.search import SearchConfig, find_correspondences
from companion.perception.inference import SkeletonNet
from sitl.appearance import TurbineStyle, default_appearance
from sitl.closeup import measure_ridges, write_closeup_set
from sitl.synth_data import example_turbines

path = Path("companion/data/models/skeleton_cnn_v4.pt")
if not path.exists():
    path = Path("models/skeleton_cnn_v4.pt")
net = SkeletonNet(path, threads=1)
W, H = net.input_size
cam = CameraIntrinsics.from_fov(W, H, 70.0)
widths = (6.0, 10.0, 15.0, 20.0, 30.0, 40.0, 50.0, 60.0)
out = {"model": str(path), "camera": "320x240, 70 deg", "turbine": "onshore example, blade 1 at 20 deg",
       "threshold": 0.3, "load_average_1min": os.getloadavg()[0], "cases": {}}
model = replace(example_turbines()["onshore"], rotor_phase_deg=20.0)
sk = model.skeleton()
GEOMETRIES = (("classic", None, 0), ("detailed", TurbineStyle(soiling=0.3), 0), ("classic", None, 1),
              ("detailed", TurbineStyle(soiling=0.3), 1))
for gname, style, blade in GEOMETRIES:
    for prior_name, off_px in (("exact_prior", 0.0), ("prior_6px_off", 6.0)):
        gname2 = gname + ("/blade_against_sky" if blade == 0 else "/blade_against_ground")
        app = replace(default_appearance(), style=style)
        with tempfile.TemporaryDirectory() as d:
            _, results, poses = write_closeup_set(d, model, cam, widths, app, blade=blade)
        heats = []
        for res, T in zip(results, poses, strict=True):
            T_p = Pose(T.R @ so3_exp([0.0, np.radians(off_px / cam.fx_px * 57.2958), 0.0]), T.t)
            prior = render_heatmaps(project_skeleton(cam, T_p, sk), PRIOR_SIGMA_PX)
            heats.append(net.infer(res.image_rgb, prior))
        out["cases"][f"{gname2}/{prior_name}"] = measure_ridges(heats, results, poses, widths, model, cam, blade=blade)
Path("results/render").mkdir(parents=True, exist_ok=True)

for k, rows in out["cases"].items():
    keys = ("blade_width_px", "one_ridge", "two_or_more", "none", "strongest_offset_px_median",
            "silhouette_middle_px_median")
    print(k, [tuple(r[q] for q in keys) for r in rows])

widths2 = (6.0, 10.0, 15.0, 20.0, 30.0, 40.0, 60.0)
edges = {}
for name, style in (("classic", None), ("detailed", TurbineStyle())):
    app = replace(default_appearance(), style=style)
    with tempfile.TemporaryDirectory() as d:
        _, results, poses = write_closeup_set(d, model, cam, widths2, app)
    rows = []
    for w, res, T in zip(widths2, results, poses, strict=True):
        label = render_heatmaps(project_skeleton(cam, T, sk), LABEL_SIGMA_PX)
        corr = find_correspondences(label, cam, T, sk, SearchConfig(window_sigmas=None))
        wr = body_width_range_m(model.appearance, sk.points_ned_m, corr.line_index, corr.line_world_ned_m)
        cfg = EdgeConfig()
        new, moved = refine_lines(prepare_gray(res.image_rgb, cfg), cam, cam, corr, T, wr, cfg)
        bl = (np.asarray(corr.line_index) == 2)
        sh = np.linalg.norm(np.asarray(new.line_uv_px) - np.asarray(corr.line_uv_px), axis=1)[bl & moved]
        rows.append({"blade_width_px": w, "blade_samples": int(bl.sum()), "refined": int((bl & moved).sum()),
                     "median_shift_off_axis_px": round(float(np.median(sh)), 2) if len(sh) else None})
    edges[name] = rows
    print("edges", name, rows)

out["edges"] = edges
Path("results/render/ridge_v4.json").write_text(json.dumps(out, indent=2))
