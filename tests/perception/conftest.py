"""Fixtures: a tiny hand-made synthetic dataset (companion.core projection + crude drawing) in COCO format.

Not training data: just enough images to exercise the loader, the training loop and the evaluation.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics
from companion.core.frames import look_at
from companion.core.heatmaps import project_skeleton
from companion.core.skeleton import LINES, TurbineModel
from companion.perception.coco import write_coco

W, H = 64, 48


def make_dataset(root: Path, n: int, seed: int, width: int = W, height: int = H) -> Path:
    """Write ``n`` crude turbine images + ``annotations.json`` (with exact lines) under ``root``."""
    rng = np.random.default_rng(seed)
    cam = CameraIntrinsics.from_fov(width, height, 70.0)
    (root / "images").mkdir(parents=True, exist_ok=True)
    items, lines = [], []
    for k in range(n):
        tm = TurbineModel(nacelle_yaw_deg=float(rng.uniform(-180, 180)), rotor_phase_deg=float(rng.uniform(0, 120)))
        sk = tm.skeleton()
        hub = sk.points_ned_m[2]
        yaw = np.radians(rng.uniform(-180, 180))
        dist = rng.uniform(150, 260)
        eye = hub + np.array([dist * np.cos(yaw), dist * np.sin(yaw), rng.uniform(-20, 40)])
        target = hub + np.array([0.0, 0.0, 35.0]) + rng.normal(0, 8, 3)
        proj = project_skeleton(cam, look_at(eye, target), sk)
        img = np.zeros((height, width, 3), np.uint8)
        top = rng.integers(90, 200, 3)
        img[:] = np.linspace(top, top * 0.6, height)[:, None, :].astype(np.uint8)
        img = np.clip(img.astype(int) + rng.integers(-8, 9, img.shape), 0, 255).astype(np.uint8)
        for seg, (i, _j) in zip(proj.lines_uv_px, LINES, strict=True):
            if seg is not None:
                pts = np.round(seg * 16).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(img, [pts], False, (235, 235, 240), 2 if i == 0 else 1, cv2.LINE_AA, 4)
        name = f"img_{k:03d}.png"
        cv2.imwrite(str(root / "images" / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        vis = np.where(proj.points_in_image, 2, np.where(np.isfinite(proj.points_uv_px[:, 0]), 1, 0)).astype(np.int8)
        items.append((name, width, height, np.nan_to_num(proj.points_uv_px), vis))
        lines.append(proj.lines_uv_px)
    write_coco(root / "annotations.json", items, lines)
    return root


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("tiny_synth"), 12, seed=1)
