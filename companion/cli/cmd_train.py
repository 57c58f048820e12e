"""Train the skeleton CNN on synthetic datasets and/or labelled photos (COCO keypoints)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = __doc__.splitlines()[0] if __doc__ else ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data",
        type=Path,
        action="append",
        default=[],
        metavar="DIR",
        help="dataset folder with annotations.json (repeatable), e.g. from `sitl synth-data`",
    )
    parser.add_argument("--out", type=Path, required=True, metavar="CKPT_DIR", help="checkpoint folder")
    parser.add_argument("--coco", type=Path, help="labelled photos: COCO-keypoints file")
    parser.add_argument("--images", type=Path, help="folder the --coco file_name entries are relative to")
    parser.add_argument("--split", type=Path, help='split file {"train": [...], "val": [...]} for --coco')
    parser.add_argument("--real-repeat", type=int, default=20, help="how often each labelled photo appears per epoch")
    parser.add_argument("--epochs", type=int, default=40, help="epochs at most (early stopping may end sooner)")
    parser.add_argument("--lr", type=float, default=1e-3, help="initial learning rate (Adam)")
    parser.add_argument("--batch-size", type=int, default=8, help="images per training batch")
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the split, the initial weights, the shuffling and the augmentation"
    )
    parser.add_argument("--no-prior", action="store_true", help="train the RGB-only ablation network")
    parser.add_argument("--resume", action="store_true", help="continue from CKPT_DIR/last.pt")
    parser.add_argument("--patience", type=int, default=5, help="early stopping: epochs without improvement")
    parser.add_argument(
        "--val-fraction", type=float, default=0.1, help="share of the --data images held out for validation"
    )
    parser.add_argument(
        "--crop",
        type=int,
        nargs=2,
        default=(160, 112),
        metavar=("W", "H"),
        help="random training crop (0 0 = full frames)",
    )
    parser.add_argument(
        "--size",
        type=int,
        nargs=2,
        default=(320, 240),
        metavar=("W", "H"),
        help="network input size every image is resized to",
    )
    parser.add_argument("--widths", type=int, nargs="+", help="channels per level (default 8 16 32 64 96)")
    parser.add_argument("--depths", type=int, nargs="+", help="convs per level (default 1 1 2 2 2)")
    parser.add_argument(
        "--prior-level",
        type=int,
        default=0,
        help="encoder level the prior heatmaps join (0: the input, as in the paper; 2: at 1/4 resolution)",
    )
    parser.add_argument("--max-minutes", type=float, help="stop after the epoch that exceeds this time budget")
    parser.add_argument("--max-images", type=int, help="use only the first N images of each --data folder")
    parser.add_argument("--threads", type=int, help="torch intra-op threads")
    parser.add_argument("--workers", type=int, default=1, help="data loader worker processes")
    parser.add_argument("--fg-weight", type=float, default=4.0, help="foreground weight of the MSE loss")
    parser.add_argument(
        "--prior-error-scale",
        type=float,
        default=1.0,
        help="training priors: the paper's affine error ranges times this (validation keeps 1)",
    )
    parser.add_argument(
        "--prior-jitter-px",
        type=float,
        default=0.0,
        help="training priors: also shift each landmark and line by its own Gaussian offset (px, 1 sigma)",
    )
    parser.add_argument(
        "--lr-schedule",
        choices=["plateau", "cosine"],  # LrSchedule (not imported here: it would import torch)
        default="plateau",
        help="plateau: halve after 2 flat epochs; cosine: anneal to 2 %% of --lr over --epochs",
    )
    parser.add_argument(
        "--no-progress", action="store_true", help="no progress bar (none either when stderr is not a terminal)"
    )
    parser.add_argument("--init", type=Path, help="start from this checkpoint's weights (fine-tuning)")
    parser.add_argument("--keep-epochs", action="store_true", help="also keep CKPT_DIR/epoch_NNN.pt for every epoch")


def run(args: argparse.Namespace) -> int:
    from companion.errors import ValidationError
    from companion.perception.model import SkeletonCNNConfig
    from companion.perception.train import LrSchedule, RealPhotos, TrainConfig, train

    real = None
    if args.coco is not None:
        if args.images is None:
            raise ValidationError("--coco needs --images (the folder its file_name entries are relative to)")
        real = RealPhotos(args.coco, args.images, args.split, repeat=args.real_repeat)
    base = SkeletonCNNConfig()
    mcfg = SkeletonCNNConfig(
        use_prior=not args.no_prior,
        widths=tuple(args.widths) if args.widths else base.widths,
        depths=tuple(args.depths) if args.depths else base.depths,
        input_width_px=int(args.size[0]),
        input_height_px=int(args.size[1]),
        prior_level=args.prior_level,
    )
    crop = None if tuple(args.crop) == (0, 0) else (int(args.crop[0]), int(args.crop[1]))
    cfg = TrainConfig(
        data_dirs=tuple(args.data),
        out_dir=args.out,
        real=real,
        epochs=args.epochs,
        lr=args.lr,
        batch_size=args.batch_size,
        seed=args.seed,
        use_prior=not args.no_prior,
        resume=args.resume,
        val_fraction=args.val_fraction,
        patience=args.patience,
        fg_weight=args.fg_weight,
        crop=crop,
        model=mcfg,
        max_minutes=args.max_minutes,
        threads=args.threads,
        workers=args.workers,
        max_train_images=args.max_images,
        init_from=args.init,
        keep_epochs=args.keep_epochs,
        progress=not args.no_progress,
        prior_error_scale=args.prior_error_scale,
        prior_jitter_px=args.prior_jitter_px,
        lr_schedule=LrSchedule(args.lr_schedule),
    )
    res = train(cfg)
    why = "" if res.stop_reason == "epochs" else " (" + res.stop_reason.replace("_", " ") + ")"
    print(
        f"trained {res.epochs_run} epochs in {res.seconds / 60:.1f} min; best val MSE {res.best_val_mse:.6f}{why}; "
        f"best: {res.best_checkpoint}"
    )
    return 0
