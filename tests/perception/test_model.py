from __future__ import annotations

import pytest
import torch

from companion.errors import ModelError, ValidationError
from companion.perception.model import SkeletonCNN, SkeletonCNNConfig, count_macs, count_parameters


@pytest.mark.parametrize("use_prior", [True, False])
def test_shapes_and_range(use_prior: bool) -> None:
    cfg = SkeletonCNNConfig(use_prior=use_prior, input_width_px=64, input_height_px=48)
    m = SkeletonCNN(cfg).eval()
    x = torch.rand(2, cfg.in_channels, 48, 64) * 3 - 1
    with torch.inference_mode():
        y = m(x)
    assert y.shape == (2, 7, 48, 64)
    assert y.dtype == torch.float32
    assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    assert cfg.in_channels == (10 if use_prior else 3)


def test_default_model_is_small() -> None:
    m = SkeletonCNN()
    assert m.config.input_width_px == 320 and m.config.input_height_px == 240
    assert count_parameters(m) < 1_000_000
    assert 0.1e9 < count_macs(m) < 3e9


def test_wrong_input_is_refused_clearly() -> None:
    m = SkeletonCNN(SkeletonCNNConfig(input_width_px=64, input_height_px=48))
    with pytest.raises(ValidationError, match=r"\(B, 10, H, W\)"):
        m(torch.rand(1, 3, 48, 64))
    with pytest.raises(ValidationError, match="float32"):
        m(torch.rand(1, 10, 48, 64, dtype=torch.float64))
    with pytest.raises(ValidationError, match="multiples of 16"):
        m(torch.rand(1, 10, 50, 64))
    no_prior = SkeletonCNN(SkeletonCNNConfig(use_prior=False, input_width_px=64, input_height_px=48))
    with pytest.raises(ValidationError, match="RGB only"):
        no_prior(torch.rand(1, 10, 48, 64))


def test_config_validation_and_round_trip() -> None:
    with pytest.raises(ValidationError):
        SkeletonCNNConfig(input_width_px=100)
    with pytest.raises(ValidationError):
        SkeletonCNNConfig(widths=(8, 16), depths=(1,))
    c = SkeletonCNNConfig(use_prior=False, widths=(8, 16, 24), depths=(1, 2, 2), input_width_px=64, input_height_px=48)
    assert SkeletonCNNConfig.from_dict(c.to_dict()) == c
    bad = c.to_dict() | {"architecture": "resnet"}
    with pytest.raises(ModelError, match="architecture"):
        SkeletonCNNConfig.from_dict(bad)


def test_prior_level_feeds_the_prior_at_a_coarser_level_only() -> None:
    cfg = SkeletonCNNConfig(widths=(8, 12, 16, 24), depths=(1, 1, 1, 1), input_width_px=64, input_height_px=48)
    late = SkeletonCNNConfig(**{**cfg.to_dict(), "prior_level": 2})  # type: ignore[arg-type]
    assert SkeletonCNNConfig.from_dict(late.to_dict()) == late and late != cfg
    old = cfg.to_dict()
    old.pop("prior_level")  # checkpoints from before the option: the prior at the input
    assert SkeletonCNNConfig.from_dict(old).prior_level == 0
    with pytest.raises(ValidationError, match="prior_level"):
        SkeletonCNNConfig(prior_level=5)
    torch.manual_seed(0)
    net = SkeletonCNN(late).eval()
    x = torch.rand(1, 10, 48, 64)
    # Swapping two prior pixels inside one 4x4 block changes nothing (the prior enters at 1/4 resolution) ...
    y = x.clone()
    y[:, 3:, 8, 8], y[:, 3:, 11, 10] = x[:, 3:, 11, 10], x[:, 3:, 8, 8]
    # ... moving prior mass to another block does, and so does the image at full resolution.
    z = x.clone()
    z[:, 3:, 8, 8], z[:, 3:, 12, 8] = x[:, 3:, 12, 8], x[:, 3:, 8, 8]
    with torch.inference_mode():
        out, same, other = net(x), net(y), net(z)
    assert torch.allclose(out, same, atol=1e-6)
    assert not torch.allclose(out, other, atol=1e-6)
    early = SkeletonCNN(cfg).eval()
    with torch.inference_mode():
        assert not torch.allclose(early(x), early(y), atol=1e-6)  # the paper's input fusion sees every pixel
