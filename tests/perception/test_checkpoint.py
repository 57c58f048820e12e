from __future__ import annotations

from pathlib import Path

import pytest
import torch

from companion.errors import ModelError
from companion.perception.checkpoint import FORMAT, load_checkpoint, save_checkpoint
from companion.perception.model import SkeletonCNN, SkeletonCNNConfig

CFG = SkeletonCNNConfig(widths=(8, 12, 16), depths=(1, 1, 1), input_width_px=64, input_height_px=48)


def _saved(tmp_path: Path) -> tuple[Path, SkeletonCNN]:
    torch.manual_seed(0)
    m = SkeletonCNN(CFG)
    p = tmp_path / "m.pt"
    save_checkpoint(p, m, CFG, {"metrics": {"mse": 0.001}, "data": "unit test"})
    return p, m


def test_round_trip(tmp_path: Path) -> None:
    p, m = _saved(tmp_path)
    ck = load_checkpoint(p)
    assert ck.config == CFG
    assert ck.metadata["metrics"]["mse"] == 0.001
    assert ck.metadata["input_width_px"] == 64 and ck.metadata["output_channels"][0] == "line_tower"
    x = torch.rand(1, 10, 48, 64)
    m.eval()
    with torch.inference_mode():
        torch.testing.assert_close(ck.model(x), m(x))
    assert not ck.model.training
    # a plain weights-only load works too: nothing but tensors, dicts, strings and numbers inside
    raw = torch.load(p, weights_only=True)
    assert raw["format"] == FORMAT


def test_refuses_foreign_and_malformed(tmp_path: Path) -> None:
    p, m = _saved(tmp_path)
    with pytest.raises(ModelError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"this is not a checkpoint")
    with pytest.raises(ModelError, match="not a loadable torch checkpoint|not a weights-only checkpoint"):
        load_checkpoint(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save(m.state_dict(), foreign)  # a bare state dict from someone else's script
    with pytest.raises(ModelError, match="not a turbine-loc skeleton CNN checkpoint"):
        load_checkpoint(foreign)
    obj = torch.load(p, weights_only=True)
    obj["model_config"]["architecture"] = "yolo"
    torch.save(obj, tmp_path / "arch.pt")
    with pytest.raises(ModelError, match="architecture is 'yolo'"):
        load_checkpoint(tmp_path / "arch.pt")
    obj = torch.load(p, weights_only=True)
    obj["model_config"]["widths"] = [8, 16, 16]  # config says one net, weights are another
    torch.save(obj, tmp_path / "mismatch.pt")
    with pytest.raises(ModelError, match="weights do not match the architecture"):
        load_checkpoint(tmp_path / "mismatch.pt")

    class Evil:
        def __reduce__(self) -> tuple[object, tuple[str]]:
            return (print, ("pwned",))

    torch.save({"format": FORMAT, "x": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(ModelError, match="weights-only") as ei:
        load_checkpoint(tmp_path / "evil.pt")
    # The one line says what matters, whole: refused, and why loading it fully would be dangerous.
    assert "\n" not in str(ei.value) and "could execute code" in str(ei.value) and "not loaded" in str(ei.value)
    with pytest.raises(ModelError, match="without priors"):
        load_checkpoint(p, expect_use_prior=False)
