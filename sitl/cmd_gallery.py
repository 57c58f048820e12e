"""Render a contact sheet of synthetic views with their labels overlaid (gallery.png + gallery.json).

Example: ``sitl gallery --out out/gallery --seed 0 --turbine offshore``; with
``--real-photos ../shared/data/real-photos`` also the real photos beside synthetic frames of similar views.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="appearance / random-view seed (default 0)")
    parser.add_argument("--turbine", choices=("onshore", "offshore"), default="onshore", help="example turbine")
    parser.add_argument("--width", type=int, default=320, help="view width, px (default 320)")
    parser.add_argument("--height", type=int, default=240, help="view height, px (default 240)")
    parser.add_argument("--random", type=int, default=6, help="random views after the 18 placed ones (default 6)")
    parser.add_argument(
        "--real-photos",
        type=Path,
        default=None,
        help="folder of real photos with VIEWS.tsv: also write gallery_real.png, each photo beside a synthetic"
        " frame of a similar view (detailed style)",
    )
    parser.add_argument("--detailed", action="store_true", help="the detailed turbine style in the labelled gallery")
    parser.add_argument("--only-real", action="store_true", help="with --real-photos: skip the labelled gallery")


def run(args: argparse.Namespace) -> int:
    from sitl.gallery import make_gallery

    if args.real_photos is not None:
        from sitl.gallery_real import real_pairs, write_real_sheet

        pairs = real_pairs(args.real_photos, seed=args.seed, width=args.width, height=args.height)
        sheet, syn = write_real_sheet(pairs, args.out)
        print(f"{len(pairs)} photos beside synthetic frames -> {sheet} (synthetic only: {syn})")
        if args.only_real:
            return 0
    res = make_gallery(args.out, seed=args.seed, turbine=args.turbine, width=args.width, height=args.height,
                       n_random=args.random, detailed=args.detailed)
    print(f"{res.n_images} views -> {res.sheet_path}")
    print(f"render: {res.mean_render_ms:.1f} ms/image, {res.images_per_s:.1f} images/s -> {res.json_path}")
    return 0
