"""The ONNX export cache: a checkpoint is exported once, then its graph is read back by the checkpoint's hash;
a changed checkpoint or a damaged cache file is exported again, and the cached graph runs as the export does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from companion.perception import onnx_backend
from companion.perception.checkpoint import save_checkpoint
from companion.perception.inference import Backend, SkeletonNet
from companion.perception.model import SkeletonCNN, SkeletonCNNConfig

CFG = SkeletonCNNConfig(input_width_px=64, input_height_px=48)


def _ckpt(path: Path, seed: int) -> Path:
    torch.manual_seed(seed)
    save_checkpoint(path, SkeletonCNN(CFG), CFG, {})
    return path


def test_export_cached_by_checkpoint_hash(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cache = tmp_path / "cache"
    monkeypatch.setenv("TURBINE_LOC_CACHE_DIR", str(cache))
    ck = _ckpt(tmp_path / "m.pt", 1)
    exports: list[Path] = []
    real_export = onnx_backend.export_bytes

    def counting_export(c, export_key=None):  # type: ignore[no-untyped-def]
        exports.append(c.path)
        return real_export(c, export_key=export_key)

    monkeypatch.setattr(onnx_backend, "export_bytes", counting_export)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    prior = rng.random((7, 48, 64), dtype=np.float32)

    first = SkeletonNet(ck, Backend.ONNX, threads=1)  # exported, written to the cache
    assert len(exports) == 1 and len(list(cache.glob("*.onnx"))) == 1
    second = SkeletonNet(ck, Backend.ONNX, threads=1)  # read back: no export
    assert len(exports) == 1
    h1, h2 = first.infer(frame, prior), second.infer(frame, prior)
    assert np.array_equal(h1, h2)  # the same graph
    ref = SkeletonNet(ck, Backend.TORCH, threads=1).infer(frame, prior)
    assert np.abs(ref - h2).max() <= 1e-4

    # another checkpoint at the same path: another hash, exported again (never the stale graph)
    _ckpt(ck, 2)
    third = SkeletonNet(ck, Backend.ONNX, threads=1)
    assert len(exports) == 2 and len(list(cache.glob("*.onnx"))) == 2
    ref = SkeletonNet(ck, Backend.TORCH, threads=1).infer(frame, prior)
    assert np.abs(ref - third.infer(frame, prior)).max() <= 1e-4

    # a damaged cache file is exported again and replaced
    newest = max(cache.glob("*.onnx"), key=lambda f: f.stat().st_mtime)
    newest.write_bytes(b"garbage")
    SkeletonNet(ck, Backend.ONNX, threads=1)
    assert len(exports) == 3 and newest.read_bytes() != b"garbage"


def test_unwritable_cache_still_exports(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("TURBINE_LOC_CACHE_DIR", str(blocker / "onnx"))  # mkdir fails: a read-only or odd home
    ck = _ckpt(tmp_path / "m.pt", 3)
    net = SkeletonNet(ck, Backend.ONNX, threads=1)
    assert net.input_size == (64, 48)
