from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from companion.errors import ModelError, ValidationError
from companion.perception.checkpoint import save_checkpoint
from companion.perception.inference import Backend, SkeletonNet
from companion.perception.model import SkeletonCNN, SkeletonCNNConfig
from companion.perception.onnx_backend import check_agreement, export_onnx

CFG = SkeletonCNNConfig(input_width_px=64, input_height_px=48)


@pytest.fixture()
def ckpt(tmp_path: Path) -> Path:
    torch.manual_seed(1)
    m = SkeletonCNN(CFG)
    # non-trivial BN statistics so that folding them into the ONNX graph is exercised
    m.train()
    with torch.no_grad():
        for _ in range(3):
            m(torch.rand(4, 10, 48, 64))
    p = tmp_path / "m.pt"
    save_checkpoint(p, m, CFG, {})
    return p


def test_torch_onnx_agree(ckpt: Path, tmp_path: Path) -> None:
    onnx_path = export_onnx(ckpt, tmp_path / "m.onnx")
    assert check_agreement(ckpt, onnx_path) <= 1e-4
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)  # other size: resized to 64x48
    prior = rng.random((7, 48, 64), dtype=np.float32)
    a = SkeletonNet(ckpt, Backend.TORCH, threads=1)
    b = SkeletonNet(onnx_path, Backend.ONNX, threads=1)
    c = SkeletonNet(ckpt, Backend.ONNX, threads=1)  # exported in memory
    assert a.input_size == b.input_size == (64, 48)
    ha, hb, hc = a.infer(frame, prior), b.infer(frame, prior), c.infer(frame, prior)
    assert ha.shape == (7, 48, 64) and ha.dtype == np.float32
    assert ha.min() >= 0 and ha.max() <= 1
    assert np.abs(ha - hb).max() <= 1e-4 and np.abs(ha - hc).max() <= 1e-4


def test_inference_input_checks(ckpt: Path, tmp_path: Path) -> None:
    net = SkeletonNet(ckpt, Backend.TORCH, threads=1)
    frame = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(ValidationError, match="prior must be float32"):
        net.infer(frame, np.zeros((7, 24, 32), np.float32))
    with pytest.raises(ValidationError, match="uint8"):
        net.infer(frame.astype(np.float32), np.zeros((7, 48, 64), np.float32))  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="needs prior"):
        net.infer(frame, None)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"garbage")
    with pytest.raises(ModelError, match="not a loadable ONNX"):
        SkeletonNet(bad, Backend.ONNX)
    with pytest.raises(ModelError, match="does not exist"):
        SkeletonNet(tmp_path / "none.pt", Backend.TORCH)


def test_cli_export_and_bench(ckpt: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from companion.cli.main import main

    assert main(["export-onnx", "--model", str(ckpt), "--out", str(tmp_path / "cli.onnx")]) == 0
    assert "max |torch - onnx|" in capsys.readouterr().out
    out = tmp_path / "bench.json"
    assert main(["bench-cnn", "--model", str(ckpt), "--out", str(out), "--iterations", "5", "--warmup", "2"]) == 0
    res = json.loads(out.read_text())
    assert set(res["backends"]) == {"torch", "onnx"} and res["torch_over_onnx_p50"] > 0
    assert res["max_abs_diff_torch_onnx"] <= 1e-4
    assert main(["export-onnx", "--model", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "x.onnx")]) == 1
    assert "checkpoint file does not exist" in capsys.readouterr().err
