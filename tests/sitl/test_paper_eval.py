"""The paper's simulated evaluation: progressive error, corrupted measurements, a short sweep end to end,
CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.core.heatmaps import project_skeleton
from sitl.paper_eval import (
    MeasurementNoise,
    PaperEvalConfig,
    corrupt_projection,
    evaluate_goals,
    inspection_keyframes,
    progressive_error_poses,
    quick_config,
    run_flight,
    run_paper_eval,
)


@pytest.fixture(scope="module")
def keyframes() -> list:
    return inspection_keyframes(PaperEvalConfig())


def test_inspection_keyframes_cover_tower_blades_and_hub(keyframes: list) -> None:
    pos = np.array([p.t for p in keyframes])
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert len(keyframes) > 300
    assert np.median(steps) == pytest.approx(0.75, abs=0.01) and steps.max() < 1.0
    alt = -pos[:, 2]
    assert alt.min() < 15.0 and alt.max() > 100.0  # from the foot of the tower climb to the upper blade tip
    # The camera faces the structure: the tower axis is within the horizontal field of view during the climb.
    cfg = PaperEvalConfig()
    T_wc = keyframes[20] @ cfg.mount.T_body_cam
    tower_dir = np.array(cfg.turbine.base_ned_m) + [0.0, 0.0, -(alt[20])] - T_wc.t
    assert (T_wc.R.T @ tower_dir)[2] > 0.0


def test_progressive_error_is_per_node_relative_noise_accumulated(keyframes: list) -> None:
    gt = keyframes[:300]
    rng = np.random.default_rng(0)
    assert all(
        a.is_close(b, 1e-9, 1e-9) for a, b in zip(progressive_error_poses(gt, 0.0, 0.0, rng), gt, strict=True)
    )
    gps = progressive_error_poses(gt, 0.05, 2.0, rng)
    assert gps[0].is_close(gt[0], 0.0, 0.0)
    rel_err = [
        ((gt[i - 1].inverse() @ gt[i]).inverse() @ (gps[i - 1].inverse() @ gps[i])).distance_to(
            Pose_identity()
        )
        for i in range(1, len(gt))
    ]
    d = np.array(rel_err)
    # Each relative motion is wrong by one draw: |e| ~ 0.05 * sqrt(3) m (chi, 3 dof), angle ~ |N(0, 2 deg)|.
    assert np.mean(d[:, 0]) == pytest.approx(0.05 * 1.596, rel=0.15)
    assert np.degrees(np.mean(d[:, 1])) == pytest.approx(2.0 * np.sqrt(2 / np.pi), rel=0.15)
    abs_err = np.array([a.distance_to(b)[0] for a, b in zip(gps, gt, strict=True)])
    assert abs_err[-50:].mean() > 3.0 * abs_err[:50].mean()  # grows through the flight


def Pose_identity():  # noqa: N802 - local helper
    from companion.core.frames import Pose

    return Pose()


def test_corrupted_measurements_jitter_miss_and_add_false_detections(keyframes: list) -> None:
    cfg = PaperEvalConfig()
    proj = project_skeleton(cfg.camera(), keyframes[250] @ cfg.mount.T_body_cam, cfg.turbine.skeleton())
    rng = np.random.default_rng(1)
    clean, none = corrupt_projection(proj, MeasurementNoise(), rng)
    assert none is None and np.array_equal(clean.points_in_image, proj.points_in_image)
    gone, _ = corrupt_projection(proj, MeasurementNoise(miss_probability=0.999999), rng)
    assert not gone.points_in_image.any() and all(seg is None for seg in gone.lines_uv_px)
    noisy, false = corrupt_projection(proj, MeasurementNoise(jitter_px=2.0, false_points_per_frame=50.0), rng)
    vis = proj.points_in_image & noisy.points_in_image
    shift = np.linalg.norm(noisy.points_uv_px[vis] - proj.points_uv_px[vis], axis=1)
    assert vis.any() and 0.0 < shift.mean() < 8.0
    assert false is not None and false.points_in_image.sum() == 6


def test_short_flight_error_free_corrects_the_drift(keyframes: list) -> None:
    cfg = replace(quick_config(), max_keyframes=60)
    gt = inspection_keyframes(cfg)
    m, traj, res = run_flight(cfg, gt, 0.03, 3.0, 0, MeasurementNoise())
    assert m.n_keyframes == 60 and traj.gt_ned_m.shape == (60, 3)
    assert m.input_translation_m > 0.5
    assert m.online_translation_m < m.input_translation_m / 5.0
    assert m.final_translation_m < m.input_translation_m / 5.0
    assert m.final_rotation_deg < m.input_rotation_deg / 5.0
    assert all(np.all(np.isfinite(r.covariance_6x6)) for r in res)


def test_sub_pixel_weights_keep_the_track_at_ten_degrees_per_node_only_with_the_first_association_floor() -> None:
    # Error-free heatmaps are weighted at the search's sub-pixel precision (0.05 px). The first association of
    # each keyframe, made at a GPS/IMU prediction up to ~20 deg off, is floored at the paper's 1 px: without
    # the floor its partly wrong correspondences pull the fit away and the track is lost (shown here without
    # the single-instance-first fit, which alone also keeps this track).
    base = PaperEvalConfig()
    cfg = replace(base, max_keyframes=100, graph=replace(base.graph, single_instance_first=False))
    gt = inspection_keyframes(cfg)
    m, _, _ = run_flight(cfg, gt, 0.03, 10.0, 0, MeasurementNoise())
    assert m.input_translation_m > 10.0
    assert m.final_translation_m < 0.05 and m.final_rotation_deg < 0.1
    no_floor = replace(cfg, graph=replace(cfg.graph, prediction_sigma_px=None))
    lost, _, _ = run_flight(no_floor, gt, 0.03, 10.0, 0, MeasurementNoise())
    assert lost.final_translation_m > 1.0


def test_single_instance_landmarks_first_keep_blades_apart_at_twenty_degrees_off() -> None:
    # Seed 2 at 10 deg/node: keyframe 15 is predicted 22 deg off, where proximity puts blade 1 and its tip on
    # blade 2. Fitting the tower and the base first (one of each on a turbine) and then associating everything
    # keeps the track; associating all classes at the prediction loses it.
    cfg = replace(PaperEvalConfig(), max_keyframes=30)
    gt = inspection_keyframes(cfg)
    m, _, _ = run_flight(cfg, gt, 0.1, 10.0, 2, MeasurementNoise())
    assert m.final_translation_m < 0.15 and m.final_rotation_deg < 0.2
    proximity = replace(cfg, graph=replace(cfg.graph, single_instance_first=False))
    lost, _, _ = run_flight(proximity, gt, 0.1, 10.0, 2, MeasurementNoise())
    assert lost.final_translation_m > 1.0


@pytest.mark.slow
def test_paper_eval_writes_json_and_figures(tmp_path: Path) -> None:
    cfg = replace(
        quick_config(),
        translation_noise_m=(0.01, 0.05),
        rotation_noise_deg=(1.0,),
        max_keyframes=30,
        batch_keyframes=12,
        compare_line_residuals=True,
    )
    res = run_paper_eval(cfg, tmp_path)
    data = json.loads((tmp_path / "paper_eval.json").read_text())
    assert [s["name"] for s in data["sweeps"]] == ["error_free", "realistic", "error_free_point_to_point"]
    assert len(data["sweeps"][0]["cells"]) == 2 and data["n_keyframes"] == 30
    assert data["agreement"]["n_keyframes"] == 12
    assert data["agreement"]["max_online_translation_diff_m"] < 0.05
    for f in res.figures:
        assert Path(f).stat().st_size > 10_000
    assert {Path(f).name for f in res.figures} >= {
        "fig7_error_free.png",
        "fig7_realistic.png",
        "fig8_paths.png",
    }
    assert set(data["goals"]) >= {"targets", "error_free", "realistic"}


def test_goal_evaluation_uses_every_cell() -> None:
    from sitl.paper_eval import CellSummary, SweepResult

    good = CellSummary(0.01, 1.0, 1, 5.0, 5.0, 0.01, 0.1, 0.01, 0.1, 500.0, 500.0)
    bad = replace(
        good,
        final_translation_m=0.2,
        online_translation_m=0.2,
        online_improvement=25.0,
        final_improvement=25.0,
    )
    sw = SweepResult("error_free", "error_free", "point_to_line", MeasurementNoise(), (good, bad), (), 0.0)
    g = evaluate_goals([sw])
    assert g["error_free"]["final_all_cells"] is False and g["error_free"]["final_cells_met"] == "1/2"
    sw2 = replace(sw, name="realistic", measurements="realistic")
    assert evaluate_goals([sw2])["realistic"]["online_all_cells"] is True


def test_cli_quick_run(tmp_path: Path) -> None:
    from sitl.cli import main

    rc = main(
        [
            "paper-eval", "--quick", "--out", str(tmp_path), "--max-keyframes", "20",
            "--batch-keyframes", "0",
            "--translation-noise", "0.02", "--rotation-noise", "1",
        ]
    )  # fmt: skip
    assert rc == 0
    data = json.loads((tmp_path / "paper_eval.json").read_text())
    assert data["agreement"] is None and len(data["sweeps"]) == 2
