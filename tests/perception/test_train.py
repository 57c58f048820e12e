from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from companion.errors import ValidationError
from companion.perception.checkpoint import load_checkpoint
from companion.perception.coco import load_coco
from companion.perception.dataset import AugmentConfig, SampleSpec, SkeletonDataset
from companion.perception.model import SkeletonCNNConfig
from companion.perception.train import LrSchedule, TrainConfig, train

SMALL = SkeletonCNNConfig(widths=(8, 12, 16, 24, 32), input_width_px=64, input_height_px=48)


def _cfg(data: Path, out: Path, **kw: object) -> TrainConfig:
    base: dict[str, object] = dict(
        data_dirs=(data,),
        out_dir=out,
        epochs=6,
        lr=3e-3,
        batch_size=4,
        seed=3,
        crop=None,
        model=SMALL,
        val_fraction=0.25,
        workers=0,
        progress=False,
        patience=50,
    )
    return TrainConfig(**(base | kw))  # type: ignore[arg-type]


def test_dataset_samples_are_consistent_and_seeded(tiny_dataset: Path) -> None:
    items = list(load_coco(tiny_dataset).items)
    ds = SkeletonDataset([SampleSpec(it) for it in items], 64, 48, use_prior=True, train=True, crop=(32, 32), seed=1)
    x, y = ds[0]
    assert x.shape == (10, 32, 32) and y.shape == (7, 32, 32)
    assert x.dtype == torch.float32 and float(x.min()) >= 0 and float(x.max()) <= 1
    x2, y2 = ds[0]
    assert torch.equal(x, x2) and torch.equal(y, y2)
    ds.set_epoch(1)
    assert not torch.equal(ds[0][0], x)
    # the augmented label follows the augmented image: label mass sits on bright (drawn) pixels
    ds_full = SkeletonDataset([SampleSpec(it) for it in items], 64, 48, train=True, seed=2)
    rgb, prior, label, _ = ds_full.sample_arrays(0)
    lines = label[:3].max(axis=0)
    bright = rgb.mean(axis=2)
    assert bright[lines > 0.9].mean() > bright[lines < 0.05].mean() + 0.1
    assert prior.shape == (7, 48, 64) and not np.array_equal(prior, label)


def test_prior_error_options_change_training_priors_only(tiny_dataset: Path) -> None:
    specs = [SampleSpec(it) for it in load_coco(tiny_dataset).items]
    rough = AugmentConfig(prior_error_scale=2.0, prior_jitter_px=3.0)

    def prior(train: bool, augment: AugmentConfig | None) -> np.ndarray:
        return SkeletonDataset(specs, 64, 48, train=train, seed=4, augment=augment).sample_arrays(0)[1]

    assert not np.array_equal(prior(True, rough), prior(True, None))
    # validation and evaluation keep the paper's recipe, whatever the training options
    assert np.array_equal(prior(False, rough), prior(False, None))
    assert AugmentConfig(prior_jitter_px=3.0).scaled(1.5).prior_jitter_px == 3.0
    with pytest.raises(ValidationError, match="prior_jitter_px"):
        _cfg(tiny_dataset, Path("/nonexistent"), prior_jitter_px=-1.0)


def test_cosine_schedule_anneals_the_learning_rate_per_epoch(tiny_dataset: Path, tmp_path: Path) -> None:
    res = train(_cfg(tiny_dataset, tmp_path / "run", epochs=3, lr_schedule=LrSchedule.COSINE))
    lrs = [h["lr"] for h in res.history]  # the rate the next epoch runs at
    assert lrs[0] < 3e-3 and all(b < a for a, b in zip(lrs, lrs[1:], strict=False))
    assert lrs[-1] == pytest.approx(0.02 * 3e-3)
    assert load_checkpoint(res.best_checkpoint).metadata["training"]["lr_schedule"] == "cosine"


@pytest.mark.slow
def test_tiny_training_loss_decreases_and_resume_reproduces(tiny_dataset: Path, tmp_path: Path) -> None:
    full = train(_cfg(tiny_dataset, tmp_path / "a"))
    v = [h["val_mse"] for h in full.history]
    t = [h["train_loss"] for h in full.history]
    assert v[-1] < v[0] and t[-1] < t[0]
    ck = load_checkpoint(full.best_checkpoint)
    assert ck.metadata["input_channels"][:3] == ["r", "g", "b"] and len(ck.metadata["input_channels"]) == 10
    assert ck.metadata["data"]["synthetic"][0]["images"] == 12
    assert "git_revision" in ck.metadata and ck.metadata["metrics"]["best_val_mse"] == pytest.approx(min(v))

    train(_cfg(tiny_dataset, tmp_path / "b", epochs=3))
    resumed = train(_cfg(tiny_dataset, tmp_path / "b", resume=True))
    assert [h["epoch"] for h in resumed.history] == [1, 2, 3, 4, 5, 6]
    a = load_checkpoint(full.last_checkpoint).model.state_dict()
    b = load_checkpoint(resumed.last_checkpoint).model.state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)


def test_no_prior_variant_trains(tiny_dataset: Path, tmp_path: Path) -> None:
    r = train(_cfg(tiny_dataset, tmp_path, epochs=1, use_prior=False))
    ck = load_checkpoint(r.best_checkpoint, expect_use_prior=False)
    assert ck.config.in_channels == 3
