"""One ridge for a wide blade: on rendered close-ups (blade 10-60 px wide), the blade label is the projected pitch
axis, and the active search finds the label's ridge there.

The label goes the training way: the synth-data annotation (``coco_annotation``) written to disk, read back by
``load_coco`` and turned into heatmaps by ``SkeletonDataset`` (validation mode). Both blade geometries: the
classic one (chord centred on the axis) and the detailed one (pitch axis at 30 % of the chord outboard: the
silhouette's middle is then off the axis and the label must stay on the axis).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics
from companion.core.frames import Pose, so3_exp
from companion.core.search import SearchConfig, find_correspondences
from companion.perception.coco import load_coco
from companion.perception.dataset import SampleSpec, SkeletonDataset
from sitl.appearance import TurbineStyle, default_appearance
from sitl.closeup import axis_profiles, write_closeup_set
from sitl.synth_data import example_turbines

CAM = CameraIntrinsics.from_fov(320, 240, 70.0)
WIDTHS = (10.0, 20.0, 40.0, 60.0)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(((p - a) @ d) / float(d @ d), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * d), axis=1)


@pytest.mark.parametrize("style", [None, TurbineStyle()], ids=["classic", "detailed"])
def test_wide_blade_gives_one_label_ridge_on_the_projected_axis(tmp_path: Path, style: TurbineStyle | None) -> None:
    model = replace(example_turbines()["onshore"], rotor_phase_deg=20.0)
    app = replace(default_appearance(), style=style)
    ann, results, poses = write_closeup_set(tmp_path, model, CAM, WIDTHS, app, camera_effects=False)
    items = list(load_coco(ann).items)
    ds = SkeletonDataset([SampleSpec(it) for it in items], CAM.width_px, CAM.height_px, train=False)
    sk = model.skeleton()
    for k, (w, res, T) in enumerate(zip(WIDTHS, results, poses, strict=True)):
        _, _, label, _ = ds.sample_arrays(k)
        prof = axis_profiles(label[2], res.part_mask, CAM, T, model, blade=0, span_fracs=np.linspace(0.42, 0.58, 5),
                             half_length_px=0.5 * w + 20.0)
        assert len(prof.heat) >= 3, f"width {w}: too few axis points in the image"
        # The rendered blade is as wide as asked and contains the axis (the renderer's pitch axis is the label's).
        width, middle = prof.silhouette()
        assert np.all(np.abs(width - w) <= 0.2 * w + 2.0), f"width {w}: rendered blade widths {width}"
        assert np.all(np.abs(middle) < 0.5 * width - 1.0), f"width {w}: axis outside the blade ({middle}, {width})"
        # One ridge per profile, within 2 px of the projected axis.
        for r in prof.ridges(0.3):
            assert len(r) == 1, f"width {w}: {len(r)} label ridges across the blade at {r}"
            assert abs(float(r[0])) <= 2.0, f"width {w}: label ridge {r[0]:.2f} px off the axis"
        # The active search, started 4 px off, finds the label's ridge on the axis.
        T_off = Pose(T.R @ so3_exp([0.0, np.radians(4.0 / CAM.fx_px * 57.3), 0.0]), T.t)
        corr = find_correspondences(label, CAM, T_off, sk, SearchConfig(window_sigmas=None))
        on_blade = np.asarray(corr.line_index) == 2
        assert on_blade.sum() >= 3, f"width {w}: the search found {on_blade.sum()} blade samples"
        T_cw = T.inverse()
        ends = T_cw.apply(sk.points_ned_m[[2, 3]])
        near = 0.1
        if ends[0, 2] < near:  # hub behind the camera: clip the axis to the near plane
            ends[0] = ends[0] + (near - ends[0, 2]) / (ends[1, 2] - ends[0, 2]) * (ends[1] - ends[0])
        uv = ends[:, :2] / ends[:, 2:3] * np.array([CAM.fx_px, CAM.fy_px]) + np.array([CAM.cx_px, CAM.cy_px])
        d = _segment_distance(np.asarray(corr.line_uv_px)[on_blade], uv[0], uv[1])
        assert np.all(d <= 2.0), f"width {w}: search matches {d.max():.2f} px off the projected axis"
        if style is not None and w >= 40.0:
            # the detailed blade's silhouette is wider on the trailing-edge side: its middle is off the axis
            assert np.median(np.abs(middle)) >= 0.1 * w
