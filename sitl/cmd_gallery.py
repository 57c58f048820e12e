"""Render a contact sheet of synthetic views with their labels overlaid (gallery.png + gallery.json).

Example: ``sitl gallery --out out/gallery --seed 0 --turbine offshore``.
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


def run(args: argparse.Namespace) -> int:
    from sitl.gallery import make_gallery

    res = make_gallery(args.out, seed=args.seed, turbine=args.turbine, width=args.width, height=args.height,
                       n_random=args.random)
    print(f"{res.n_images} views -> {res.sheet_path}")
    print(f"render: {res.mean_render_ms:.1f} ms/image, {res.images_per_s:.1f} images/s -> {res.json_path}")
    return 0
