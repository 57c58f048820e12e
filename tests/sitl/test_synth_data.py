"""Synthetic dataset writer (COCO keypoints round trip) and the inspection-like view sampler."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics, project_points
from companion.core.frames import Pose
from companion.core.heatmaps import project_skeleton
from companion.errors import ValidationError
from sitl.synth_data import (
    COCO_CATEGORY,
    MIN_CLEARANCE_M,
    ViewKind,
    clearance_m,
    example_turbines,
    random_turbine,
    sample_inspection_view,
    sample_scene,
    sample_view,
    write_synthetic_dataset,
)

N, SEED, W, H = 8, 3, 160, 120


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic_dataset(tmp_path_factory.mktemp("synth"), N, seed=SEED, width=W, height=H, workers=1)


def test_dataset_files_and_coco_structure(dataset: Path) -> None:
    coco = json.loads(dataset.read_text())
    assert coco["categories"] == [COCO_CATEGORY]
    assert COCO_CATEGORY["keypoints"] == ["base", "top", "hub", "tip1", "tip2", "tip3"]
    assert COCO_CATEGORY["skeleton"] == [[1, 2], [2, 3], [3, 4], [3, 5], [3, 6]]
    assert len(coco["images"]) == N and len(coco["annotations"]) == N
    files = sorted(p.name for p in (dataset.parent / "images").iterdir())
    assert files == sorted(im["file_name"] for im in coco["images"])
    for im in coco["images"]:
        img = cv2.imread(str(dataset.parent / "images" / im["file_name"]))
        assert img is not None and img.shape == (H, W, 3)
        assert (im["width"], im["height"]) == (W, H)
    ids = {im["id"] for im in coco["images"]}
    for ann in coco["annotations"]:
        assert ann["image_id"] in ids and ann["category_id"] == 1 and ann["iscrowd"] == 0
        assert len(ann["keypoints"]) == 18
        assert ann["num_keypoints"] == sum(1 for v in ann["keypoints"][2::3] if v > 0)
        x, y, w, h = ann["bbox"]
        assert x >= 0 and y >= 0 and x + w <= W and y + h <= H
        assert 0 <= ann["area"] <= w * h
        ext = ann["turbine_loc"]
        assert len(ext["lines_uv"]) == 5
        assert np.asarray(ext["T_world_cam"]).shape == (4, 4)
        assert {"fx", "fy", "cx", "cy", "width", "height"} <= set(ext["intrinsics"])


def test_keypoint_flags_agree_with_the_image(dataset: Path) -> None:
    coco = json.loads(dataset.read_text())
    seen_flags: set[int] = set()
    for ann in coco["annotations"]:
        kp = np.asarray(ann["keypoints"], dtype=float).reshape(6, 3)
        for x, y, v in kp:
            seen_flags.add(int(v))
            assert v in (0, 1, 2)
            inside = 0.0 <= x <= W and 0.0 <= y <= H
            if v == 2:
                assert inside, "a visible keypoint must lie inside the image"
            if v == 0:
                assert x == 0.0 and y == 0.0
        for line in ann["turbine_loc"]["lines_uv"]:
            if line is not None:
                pts = np.asarray(line)
                assert pts.shape[0] >= 2 and pts.shape[1] == 2
                assert np.all(pts >= -1e-6) and np.all(pts[:, 0] <= W + 1e-6) and np.all(pts[:, 1] <= H + 1e-6)
        assert any(line is not None for line in ann["turbine_loc"]["lines_uv"]), "every image shows the turbine"
    assert 2 in seen_flags


def test_annotations_round_trip_to_the_scene(dataset: Path) -> None:
    """Keypoints and lines in the file are the scene's exact projection (COCO coordinates = uv_px + 0.5)."""
    coco = json.loads(dataset.read_text())
    for i, ann in enumerate(coco["annotations"]):
        scene = sample_scene(np.random.default_rng([SEED, i]), W, H)
        intr = ann["turbine_loc"]["intrinsics"]
        cam = CameraIntrinsics(
            intr["width"], intr["height"], intr["fx"], intr["fy"], intr["cx"], intr["cy"], tuple(intr["dist"])
        )
        assert cam == scene.cam
        T = Pose.from_matrix(ann["turbine_loc"]["T_world_cam"])
        assert T.is_close(scene.view.T_world_cam, 1e-9, 1e-9)
        sk = scene.turbines[0].skeleton()
        proj = project_points(cam, T.inverse(), sk.points_ned_m)
        kp = np.asarray(ann["keypoints"], dtype=float).reshape(6, 3)
        for j in range(6):
            if kp[j, 2] == 0:
                assert not proj.in_front[j]
            else:
                assert proj.in_front[j]
                assert np.allclose(kp[j, :2], proj.uv_px[j] + 0.5, atol=2e-3)
                assert (kp[j, 2] == 2) <= bool(proj.in_image[j])
        lines = project_skeleton(cam, T, sk).lines_uv_px
        for got, want in zip(ann["turbine_loc"]["lines_uv"], lines, strict=True):
            assert (got is None) == (want is None)
            if want is not None:
                assert np.allclose(np.asarray(got), want + 0.5, atol=2e-3)


def test_dataset_mixes_views_and_turbines(dataset: Path) -> None:
    coco = json.loads(dataset.read_text())
    kinds = {ann["turbine_loc"]["view"] for ann in coco["annotations"]}
    assert kinds == {"whole", "partial"}
    scenes = [sample_scene(np.random.default_rng([SEED, i]), W, H) for i in range(40)]
    names = {s.turbines[0].name.split("-")[0] for s in scenes}
    assert {"onshore", "offshore", "random"} <= names
    for s in scenes:
        t = s.turbines[0]
        if t.name.startswith("random"):
            assert 60.0 <= t.tower_height_m <= 130.0 and 35.0 <= t.blade_length_m <= 85.0


@pytest.mark.slow
def test_workers_do_not_change_the_dataset(tmp_path: Path, dataset: Path) -> None:
    path = write_synthetic_dataset(tmp_path, 4, seed=SEED, width=W, height=H, workers=2)
    par = json.loads(path.read_text())
    one = json.loads(dataset.read_text())
    assert par["annotations"] == one["annotations"][:4]
    for im in par["images"]:
        a = cv2.imread(str(tmp_path / "images" / im["file_name"]))
        b = cv2.imread(str(dataset.parent / "images" / im["file_name"]))
        assert np.array_equal(a, b)


def test_sampled_views_keep_clear_and_see_their_target() -> None:
    rng = np.random.default_rng(11)
    cam = CameraIntrinsics.from_fov(320, 240, 70.0)
    models = [*example_turbines().values(), random_turbine(rng)]
    dists = {ViewKind.WHOLE: [], ViewKind.PARTIAL: []}  # type: dict[ViewKind, list[float]]
    for k in range(120):
        model = models[k % 3]
        vs = sample_view(rng, model, cam)
        eye = vs.T_world_cam.t
        assert clearance_m(model, eye) >= MIN_CLEARANCE_M
        assert eye[2] <= model.base_ned_m[2] - 2.0  # above the ground
        assert project_points(cam, vs.T_world_cam.inverse(), np.asarray(vs.target_ned_m)[None]).in_image[0]
        dists[vs.kind].append(vs.distance_m)
    assert min(dists[ViewKind.PARTIAL]) < 12.0 and max(dists[ViewKind.WHOLE]) > 200.0
    assert np.median(dists[ViewKind.WHOLE]) > 3 * np.median(dists[ViewKind.PARTIAL])


def test_inspection_views_fly_the_plan_clear_of_the_turbine_and_see_it() -> None:
    from companion.core.heatmaps import project_skeleton

    rng = np.random.default_rng(5)
    cam = CameraIntrinsics.from_fov(320, 240, 90.0)
    models = [*example_turbines().values(), random_turbine(rng)]
    seen, dists = 0, []
    for k in range(60):
        model = models[k % 3]
        vs = sample_inspection_view(rng, model)
        assert vs.kind is ViewKind.INSPECTION
        eye = vs.T_world_cam.t
        assert clearance_m(model, eye) >= 3.0  # the plan keeps its standoff (>= 10 m) from the rotor
        assert eye[2] <= model.base_ned_m[2] + 0.1  # not under the ground (take-off starts on it)
        seen += project_skeleton(cam, vs.T_world_cam, model.skeleton()).visible_fraction() > 0.0
        dists.append(vs.distance_m)
    assert seen >= 55  # an inspection looks at the turbine (take-off and landing may look past it)
    assert min(dists) < 25.0 and max(dists) > 40.0  # close blade passes and the approach


def test_inspection_fraction_mixes_in_inspection_views(tmp_path: Path) -> None:
    path = write_synthetic_dataset(tmp_path, 6, seed=SEED, width=W, height=H, inspection_fraction=1.0)
    coco = json.loads(path.read_text())
    assert {a["turbine_loc"]["view"] for a in coco["annotations"]} == {"inspection"}
    assert coco["info"]["inspection_fraction"] == 1.0
    with pytest.raises(ValidationError, match="inspection_fraction must be within"):
        write_synthetic_dataset(tmp_path, 1, inspection_fraction=1.5)
