from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from companion.core.heatmaps import projected_from_landmarks, render_heatmaps
from companion.core.skeleton import LineClass, PointClass
from companion.perception.checkpoint import save_checkpoint
from companion.perception.evaluate import EvalConfig, evaluate_to_dir, landmark_errors, line_centre_errors
from companion.perception.model import SkeletonCNN, SkeletonCNNConfig

UV = np.array([[160.0, 230.0], [161.0, 80.0], [163.3, 76.6], [160.0, 10.0], [110.0, 100.0], [215.0, 101.0]])


def test_metrics_of_the_label_itself_are_perfect_and_shift_is_measured() -> None:
    proj = projected_from_landmarks(UV, np.ones(6, bool), 320, 240)
    label = render_heatmaps(proj, 5.0)
    errs = landmark_errors(label, proj, 0.3)
    assert max(max(v) for v in errs.values()) < 0.6
    assert len(errs[PointClass.TIP]) == 3
    lines = line_centre_errors(label, proj, EvalConfig())
    assert all(f for f in [x[1] for v in lines.values() for x in v])
    assert max(x[0] for v in lines.values() for x in v) <= 0.5
    shifted = np.roll(label, 4, axis=2)  # everything 4 px to the right
    e2 = landmark_errors(shifted, proj, 0.3)
    assert 3.4 < np.median(e2[PointClass.HUB]) < 4.6
    empty = np.zeros_like(label)
    assert all(np.isinf(v).all() for v in landmark_errors(empty, proj, 0.3).values() if v)
    assert not any(f for _, f in line_centre_errors(empty, proj, EvalConfig())[LineClass.TOWER])


def test_evaluate_to_dir_writes_json_and_figure(tiny_dataset: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    paths = []
    for use_prior in (True, False):
        cfg = SkeletonCNNConfig(
            use_prior=use_prior, widths=(8, 12, 16), depths=(1, 1, 1), input_width_px=64, input_height_px=48
        )
        p = tmp_path / f"m{int(use_prior)}.pt"
        save_checkpoint(p, SkeletonCNN(cfg), cfg, {})
        paths.append(p)
    res = evaluate_to_dir(paths[0], tmp_path / "ev", paths[1], data_dirs=(tiny_dataset,))
    s = res["sets"][f"synthetic:{tiny_dataset.name}"]
    assert s["with_prior"]["images"] == 12 and 0 < s["with_prior"]["mse"] < 1
    assert "prior_mse_improvement" in s and "pck@3" in s["no_prior"]["landmarks"]["all"]
    assert json.loads((tmp_path / "ev" / "metrics.json").read_text())["sets"]
    assert (tmp_path / "ev" / f"fig_{tiny_dataset.name}.png").stat().st_size > 1000


def test_cli_evaluate(tiny_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from companion.cli.main import main

    cfg = SkeletonCNNConfig(widths=(8, 12, 16), depths=(1, 1, 1), input_width_px=64, input_height_px=48)
    p = tmp_path / "m.pt"
    save_checkpoint(p, SkeletonCNN(cfg), cfg, {})
    assert main(["evaluate-cnn", "--model", str(p), "--data", str(tiny_dataset), "--out", str(tmp_path / "e")]) == 0
    assert "with_prior MSE" in capsys.readouterr().out
    assert main(["evaluate-cnn", "--model", str(p), "--data", str(tmp_path / "none"), "--out", str(tmp_path)]) == 1
    assert "does not exist" in capsys.readouterr().err
