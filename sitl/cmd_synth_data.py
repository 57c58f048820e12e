"""Write a synthetic COCO-keypoints dataset (images/*.jpg + annotations.json) of rendered turbines.

Example: ``sitl synth-data --out data/synth --n 2000 --seed 1 --width 320 --height 240 --workers 2``; for
inspection range add ``--close-fraction 0.5 --detailed``.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--n", type=int, required=True, help="number of images")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--width", type=int, default=320, help="image width, px (default 320)")
    parser.add_argument("--height", type=int, default=240, help="image height, px (default 240)")
    parser.add_argument("--workers", type=int, default=1, help="render processes (default 1)")
    parser.add_argument(
        "--inspection-fraction",
        type=float,
        default=0.0,
        help="share of views taken from along random inspection flights instead of free views (default 0)",
    )
    parser.add_argument(
        "--close-fraction",
        type=float,
        default=0.0,
        help="share of the other views taken at 5-20 m: blade passes, hub surveys, tower climbs, often cut by the"
        " image border (default 0)",
    )
    parser.add_argument(
        "--detailed",
        action="store_true",
        help="detailed turbines: twisted reference-planform blades, nacelle shapes, tower flanges and door, wear",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (none either off a terminal)")


def run(args: argparse.Namespace) -> int:
    import time

    from sitl.synth_data import write_synthetic_dataset

    t0 = time.perf_counter()
    path = write_synthetic_dataset(
        args.out,
        args.n,
        seed=args.seed,
        width=args.width,
        height=args.height,
        workers=args.workers,
        inspection_fraction=args.inspection_fraction,
        show_progress=not args.no_progress,
        close_fraction=args.close_fraction,
        detailed=args.detailed,
    )
    dt = time.perf_counter() - t0
    print(f"{args.n} images in {dt:.1f} s ({args.n / max(dt, 1e-9):.1f} images/s) -> {path}")
    return 0
