"""The committed weights load with weights_only, match the documented interface, and agree with ONNX."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.core.heatmaps import CHANNEL_NAMES
from companion.perception.checkpoint import load_checkpoint
from companion.perception.inference import Backend, SkeletonNet

MODELS = Path(__file__).resolve().parents[2] / "models"
V1 = MODELS / "skeleton_cnn_v1.pt"
V1_NP = MODELS / "skeleton_cnn_v1_noprior.pt"
V4 = MODELS / "skeleton_cnn_v4.pt"  # the default model

pytestmark = pytest.mark.skipif(not V1.is_file(), reason="shipped model not present")


def test_shipped_models_interface() -> None:
    ck = load_checkpoint(V1, expect_use_prior=True)
    assert (ck.config.input_width_px, ck.config.input_height_px) == (320, 240)
    assert ck.metadata["output_channels"] == list(CHANNEL_NAMES)
    assert ck.metadata["input_channels"][3:] == [f"prior_{c}" for c in CHANNEL_NAMES]
    assert ck.metadata["metrics"]["best_val_mse"] < 0.01
    assert V1.stat().st_size < 8_000_000
    np_ck = load_checkpoint(V1_NP, expect_use_prior=False)
    assert np_ck.config.widths == ck.config.widths and np_ck.config.depths == ck.config.depths


def test_shipped_model_torch_onnx_agree() -> None:
    rng = np.random.default_rng(3)
    frame = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    prior = rng.random((7, 240, 320), dtype=np.float32)
    a = SkeletonNet(V1, Backend.TORCH, threads=2).infer(frame, prior)
    b = SkeletonNet(V1, Backend.ONNX, threads=2).infer(frame, prior)
    assert a.shape == (7, 240, 320) and a.min() >= 0.0 and a.max() <= 1.0
    assert float(np.abs(a - b).max()) <= 1e-4


def test_default_model_is_v4_with_the_prior_fused_at_quarter_resolution() -> None:
    from companion.app.perception import DEFAULT_MODEL

    assert V4.resolve() == DEFAULT_MODEL  # models/skeleton_cnn_v4.pt links to the package data the wheel ships
    assert DEFAULT_MODEL.is_relative_to(Path(__file__).resolve().parents[2] / "companion")
    ck = load_checkpoint(V4, expect_use_prior=True)
    assert (ck.config.input_width_px, ck.config.input_height_px) == (320, 240)
    assert ck.config.prior_level == 2
    assert ck.metadata["output_channels"] == list(CHANNEL_NAMES)
    assert ck.metadata["data"]["init_from"]["path"] == "models/candidates/skeleton_cnn_v3.pt"
    assert V4.stat().st_size < 8_000_000
    rng = np.random.default_rng(4)
    frame = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    prior = rng.random((7, 240, 320), dtype=np.float32)
    a = SkeletonNet(V4, Backend.TORCH, threads=2).infer(frame, prior)
    b = SkeletonNet(V4, Backend.ONNX, threads=2).infer(frame, prior)
    assert a.shape == (7, 240, 320) and float(np.abs(a - b).max()) <= 1e-4
