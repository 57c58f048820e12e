"""Train the skeleton CNN: Adam, held-out validation, early stopping, per-epoch resumable checkpoints, DDP.

Loss: foreground-weighted MSE, ``mean((p - y)^2 * (1 + fg_weight * y))``. Plain MSE (the paper's metric)
is dominated by the ~97 % background pixels and first drives the net to all-zero output; the weight
(default 4) gives the thin lines and small blobs a useful gradient from the start while keeping the
optimum close to the MSE optimum (the weight is smooth and <= 5). Validation reports the plain MSE, and
early stopping / best-checkpoint selection use it.

Distributed: under ``torchrun --nproc_per_node N`` (env ``WORLD_SIZE`` > 1) the model is wrapped in
``DistributedDataParallel`` (gloo on CPU, NCCL on CUDA) and batches come from a ``DistributedSampler``;
rank 0 validates, prints and writes checkpoints, and broadcasts the stop decision.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler

from companion.errors import DataError, ModelError, ValidationError
from companion.perception.checkpoint import load_checkpoint, save_checkpoint
from companion.perception.coco import LabelledImage, load_coco
from companion.perception.dataset import AugmentConfig, SampleSpec, SkeletonDataset
from companion.perception.model import SkeletonCNN, SkeletonCNNConfig
from companion.progress import bars_shown

log = logging.getLogger(__name__)

LAST = "last.pt"
BEST = "best.pt"


class LrSchedule(StrEnum):
    """``plateau``: halve the learning rate after ``lr_patience`` epochs without a better validation MSE;
    ``cosine``: anneal it per epoch from ``lr`` to 2 % of it over ``epochs`` (for a fixed time budget)."""

    PLATEAU = "plateau"
    COSINE = "cosine"


@dataclass(frozen=True)
class RealPhotos:
    """A labelled photo set: COCO file, the folder its ``file_name`` are relative to, optional split file."""

    coco: Path
    images: Path
    split: Path | None = None
    repeat: int = 20
    augment_strength: float = 1.5


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (stored in the checkpoint metadata)."""

    data_dirs: tuple[Path, ...]
    out_dir: Path
    real: RealPhotos | None = None
    epochs: int = 40
    lr: float = 1e-3
    batch_size: int = 8
    seed: int = 0
    use_prior: bool = True
    resume: bool = False
    val_fraction: float = 0.1
    patience: int = 5
    lr_patience: int = 2
    lr_schedule: LrSchedule = LrSchedule.PLATEAU
    fg_weight: float = 4.0
    crop: tuple[int, int] | None = (160, 112)
    model: SkeletonCNNConfig = field(default_factory=SkeletonCNNConfig)
    max_minutes: float | None = None
    threads: int | None = None
    workers: int = 1
    max_train_images: int | None = None
    progress: bool = True
    init_from: Path | None = None
    keep_epochs: bool = False
    #: Training prior error (see :class:`~companion.perception.dataset.AugmentConfig`): the paper's affine ranges
    #: times ``prior_error_scale``, plus ``prior_jitter_px`` per landmark. Validation keeps the paper's recipe.
    prior_error_scale: float = 1.0
    prior_jitter_px: float = 0.0

    def __post_init__(self) -> None:
        if not self.data_dirs and self.real is None:
            raise ValidationError("training needs at least one --data folder or a labelled photo set")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValidationError("epochs and batch_size must be >= 1")
        if not 0.0 < self.lr < 1.0:
            raise ValidationError(f"lr must be within (0, 1), got {self.lr}")
        if not 0.0 < self.prior_error_scale <= 5.0 or not 0.0 <= self.prior_jitter_px <= 50.0:
            raise ValidationError(
                f"prior_error_scale must be within (0, 5] and prior_jitter_px within [0, 50], got "
                f"{self.prior_error_scale} and {self.prior_jitter_px}"
            )
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValidationError(f"val_fraction must be within [0, 1), got {self.val_fraction}")
        if self.model.use_prior != self.use_prior:
            object.__setattr__(
                self, "model", SkeletonCNNConfig(**{**_cfg_kwargs(self.model), "use_prior": self.use_prior})
            )
        if self.crop is not None:
            m = self.model.size_multiple
            cw, ch = self.crop
            if cw % m or ch % m or cw > self.model.input_width_px or ch > self.model.input_height_px:
                raise ValidationError(f"crop {self.crop} must be multiples of {m} within the input size")

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["data_dirs"] = [str(p) for p in self.data_dirs]
        d["out_dir"] = str(self.out_dir)
        d["init_from"] = None if self.init_from is None else str(self.init_from)
        d["model"] = self.model.to_dict()
        if self.real is not None:
            d["real"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self.real).items()}
        return d


def _cfg_kwargs(c: SkeletonCNNConfig) -> dict[str, Any]:
    return {
        "use_prior": c.use_prior,
        "widths": c.widths,
        "depths": c.depths,
        "input_width_px": c.input_width_px,
        "input_height_px": c.input_height_px,
        "prior_level": c.prior_level,
    }


@dataclass(frozen=True)
class TrainResult:
    best_checkpoint: Path
    last_checkpoint: Path
    epochs_run: int
    best_val_mse: float
    stop_reason: str  # "epochs" (all run), "early_stop" (no val improvement), "time_budget" (--max-minutes)
    seconds: float
    history: list[dict[str, float]]


def weighted_mse(pred: torch.Tensor, target: torch.Tensor, fg_weight: float) -> torch.Tensor:
    """``mean((pred - target)^2 * (1 + fg_weight * target))`` over all elements."""
    return ((pred - target) ** 2 * (1.0 + fg_weight * target)).mean()


def split_items(
    items: list[LabelledImage], val_fraction: float, seed: int
) -> tuple[list[LabelledImage], list[LabelledImage]]:
    """Deterministic held-out split (a seeded permutation)."""
    if val_fraction <= 0 or len(items) < 2:
        return list(items), []
    perm = np.random.default_rng(seed).permutation(len(items))
    n_val = max(1, int(round(val_fraction * len(items))))
    val = set(perm[:n_val].tolist())
    return [it for k, it in enumerate(items) if k not in val], [it for k, it in enumerate(items) if k in val]


def load_real(real: RealPhotos) -> tuple[list[LabelledImage], list[LabelledImage]]:
    """(train, val) photos of a labelled set; without a split file everything is training data."""
    ds = load_coco(real.coco, real.images)
    if real.split is None:
        return list(ds.items), []
    try:
        split = json.loads(Path(real.split).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{real.split}: cannot read split file: {exc}") from exc
    if (
        not isinstance(split, dict)
        or not isinstance(split.get("train"), list)
        or not isinstance(split.get("val"), list)
    ):
        raise DataError(f'{real.split}: split file must be {{"train": [file names], "val": [file names]}}')
    return list(ds.subset(split["train"]).items), list(ds.subset(split["val"]).items)


def build_samples(cfg: TrainConfig) -> tuple[list[SampleSpec], list[SampleSpec], list[SampleSpec], dict[str, Any]]:
    """(train specs, synthetic val specs, real val specs, data description)."""
    train: list[SampleSpec] = []
    val: list[SampleSpec] = []
    desc: dict[str, Any] = {"synthetic": [], "real": None}
    for d in cfg.data_dirs:
        ds = load_coco(d)
        items = list(ds.items)
        if cfg.max_train_images is not None:
            items = items[: cfg.max_train_images]
        tr, va = split_items(items, cfg.val_fraction, cfg.seed)
        train += [SampleSpec(it) for it in tr]
        val += [SampleSpec(it) for it in va]
        desc["synthetic"].append(
            {
                "dir": str(d),
                "annotation_file": str(ds.annotation_file),
                "images": len(items),
                "train": len(tr),
                "val": len(va),
            }
        )
    real_val: list[SampleSpec] = []
    if cfg.real is not None:
        rtr, rva = load_real(cfg.real)
        train += [SampleSpec(it, cfg.real.augment_strength) for it in rtr for _ in range(cfg.real.repeat)]
        real_val = [SampleSpec(it) for it in rva]
        if not cfg.data_dirs:
            val = list(real_val)
        desc["real"] = {"coco": str(cfg.real.coco), "train": len(rtr), "val": len(rva), "repeat": cfg.real.repeat}
    if not train:
        raise DataError("no training images found in the given data")
    return train, val, real_val, desc


def _dist_info() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


@torch.inference_mode()
def evaluate_mse(
    model: nn.Module, ds: SkeletonDataset, batch_size: int, device: torch.device, fg_weight: float
) -> tuple[float, float]:
    """(plain MSE, weighted loss) of a model over a dataset (no augmentation)."""
    model.eval()
    sq, wl, n = 0.0, 0.0, 0
    loader = DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=0)
    for x, y in loader:
        x, y = x.to(device), y.to(device)
        p = model(x)
        sq += float(((p - y) ** 2).mean()) * len(x)
        wl += float(weighted_mse(p, y, fg_weight)) * len(x)
        n += len(x)
    model.train()
    return (sq / n, wl / n) if n else (math.nan, math.nan)


def train(cfg: TrainConfig) -> TrainResult:
    """Run (or resume) a training; returns where the best and last checkpoints are."""
    world, rank, local_rank = _dist_info()
    distributed = world > 1
    use_cuda = torch.cuda.is_available()
    if distributed and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    device = torch.device(f"cuda:{local_rank}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    is_main = rank == 0
    out = Path(cfg.out_dir)
    if is_main:
        out.mkdir(parents=True, exist_ok=True)

    train_specs, val_specs, real_val_specs, desc = build_samples(cfg)
    mcfg = cfg.model
    W, H = mcfg.input_width_px, mcfg.input_height_px
    augment = AugmentConfig(prior_error_scale=cfg.prior_error_scale, prior_jitter_px=cfg.prior_jitter_px)
    train_ds = SkeletonDataset(
        train_specs, W, H, cfg.use_prior, train=True, crop=cfg.crop, seed=cfg.seed, augment=augment
    )
    val_ds = SkeletonDataset(val_specs, W, H, cfg.use_prior, train=False, seed=cfg.seed + 1000)
    real_val_ds = SkeletonDataset(real_val_specs, W, H, cfg.use_prior, train=False, seed=cfg.seed + 2000)

    torch.manual_seed(cfg.seed)
    model: nn.Module = SkeletonCNN(mcfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched: torch.optim.lr_scheduler.ReduceLROnPlateau | torch.optim.lr_scheduler.CosineAnnealingLR
    if cfg.lr_schedule is LrSchedule.COSINE:
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs, eta_min=0.02 * cfg.lr)
    else:
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5, patience=cfg.lr_patience)
    start_epoch, best, bad, history, elapsed0 = 0, math.inf, 0, [], 0.0
    last_path, best_path = out / LAST, out / BEST
    if cfg.resume and last_path.is_file():
        ck = load_checkpoint(last_path)
        if ck.config != mcfg:
            raise ModelError(
                f"{last_path}: cannot resume: checkpoint architecture {ck.config.to_dict()} "
                f"differs from the requested {mcfg.to_dict()}"
            )
        if ck.training_state is None:
            raise ModelError(f"{last_path}: cannot resume: no training state in the checkpoint")
        ts = ck.training_state
        model.load_state_dict(ck.model.state_dict())
        opt.load_state_dict(ts["optimizer"])
        sched.load_state_dict(ts["scheduler"])
        start_epoch, best, bad = int(ts["epoch"]) + 1, float(ts["best_val_mse"]), int(ts["bad_epochs"])
        history = list(ck.metadata.get("history", []))
        elapsed0 = float(ts.get("seconds", 0.0))
        if is_main:
            log.info("resuming from %s at epoch %d (best val MSE %.6f)", last_path, start_epoch, best)
    elif cfg.init_from is not None:
        init = load_checkpoint(cfg.init_from)
        if init.config != mcfg:
            raise ModelError(
                f"{cfg.init_from}: cannot start from it: architecture {init.config.to_dict()} "
                f"differs from the requested {mcfg.to_dict()}"
            )
        model.load_state_dict(init.model.state_dict())
        desc["init_from"] = {
            "path": str(cfg.init_from),
            "git_revision": init.metadata.get("git_revision"),
            "data": init.metadata.get("data"),
        }
    ddp_model: nn.Module = model
    if distributed:
        ddp_model = nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if use_cuda else None)

    sampler: DistributedSampler[Any] | RandomSampler
    gen = torch.Generator()
    gen.manual_seed(cfg.seed)
    if distributed:
        sampler = DistributedSampler(train_ds, num_replicas=world, rank=rank, shuffle=True, seed=cfg.seed)
    else:
        sampler = RandomSampler(train_ds, generator=gen)
    loader = DataLoader(
        train_ds,
        batch_size=cfg.batch_size,
        sampler=sampler,
        num_workers=cfg.workers,
        drop_last=len(train_ds) >= cfg.batch_size * world,
        persistent_workers=False,
    )

    t0 = time.monotonic()
    stop_reason = "epochs"
    epoch = start_epoch - 1
    for epoch in range(start_epoch, cfg.epochs):
        train_ds.set_epoch(epoch)
        if isinstance(sampler, DistributedSampler):
            sampler.set_epoch(epoch)
        else:
            gen.manual_seed(cfg.seed * 100003 + epoch)
        ddp_model.train()
        run_loss, nb = 0.0, 0
        it: Any = loader
        bar = is_main and bars_shown(cfg.progress)  # not into a log file or a pipe
        if bar:
            from tqdm import tqdm

            it = tqdm(loader, desc=f"epoch {epoch + 1}/{cfg.epochs}", leave=False, dynamic_ncols=True)
        for x, y in it:
            x, y = x.to(device, non_blocking=True), y.to(device, non_blocking=True)
            loss = weighted_mse(ddp_model(x), y, cfg.fg_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            run_loss += float(loss.detach())
            nb += 1
            if bar:
                it.set_postfix(loss=f"{run_loss / nb:.5f}")
        stop = torch.zeros(1, device=device)
        if is_main:
            val_mse, val_loss = (
                evaluate_mse(model, val_ds, cfg.batch_size, device, cfg.fg_weight)
                if len(val_ds)
                else (run_loss / max(nb, 1), run_loss / max(nb, 1))
            )
            real_mse = (
                evaluate_mse(model, real_val_ds, cfg.batch_size, device, cfg.fg_weight)[0] if len(real_val_ds) else None
            )
            if isinstance(sched, torch.optim.lr_scheduler.ReduceLROnPlateau):
                sched.step(val_mse)
            else:
                sched.step()
            improved = val_mse < best
            if improved:
                best, bad = val_mse, 0
            else:
                bad += 1
            seconds = elapsed0 + time.monotonic() - t0
            rec: dict[str, float] = {
                "epoch": epoch + 1,
                "train_loss": run_loss / max(nb, 1),
                "val_mse": val_mse,
                "val_loss": val_loss,
                "lr": opt.param_groups[0]["lr"],
                "seconds": seconds,
            }
            if real_mse is not None:
                rec["real_val_mse"] = real_mse
            history.append(rec)
            meta = {
                "training": cfg.to_json(),
                "world_size": world,
                "data": desc,
                "history": history,
                "metrics": {"best_val_mse": best, "epochs": epoch + 1, "train_seconds": seconds},
            }
            tstate = {
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "epoch": epoch,
                "best_val_mse": best,
                "bad_epochs": bad,
                "seconds": seconds,
            }
            save_checkpoint(last_path, model, mcfg, meta, tstate)
            if improved:
                save_checkpoint(best_path, model, mcfg, meta)
            if cfg.keep_epochs:
                save_checkpoint(out / f"epoch_{epoch + 1:03d}.pt", model, mcfg, meta)
            msg = (
                f"epoch {epoch + 1}: train loss {rec['train_loss']:.5f}  val MSE {val_mse:.6f}"
                + (f"  real val MSE {real_mse:.6f}" if real_mse is not None else "")
                + f"  lr {rec['lr']:.1e}  {seconds / 60:.1f} min"
                + ("  *best*" if improved else "")
            )
            print(msg, flush=True)
            if bad >= cfg.patience:
                log.info("early stop: no improvement for %d epochs", bad)
                stop[0] = 1
            elif cfg.max_minutes is not None and seconds > cfg.max_minutes * 60:
                log.info("time budget of %.0f min reached", cfg.max_minutes)
                stop[0] = 2
        if distributed:
            dist.broadcast(stop, src=0)
        if stop[0] > 0:
            stop_reason = "early_stop" if int(stop[0]) == 1 else "time_budget"
            break
    seconds = elapsed0 + time.monotonic() - t0
    if distributed:
        dist.barrier()
        dist.destroy_process_group()
    return TrainResult(best_path, last_path, epoch + 1, best, stop_reason, seconds, history)
