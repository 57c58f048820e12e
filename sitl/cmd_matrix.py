"""Fly scenarios x error profiles x seeds offline in parallel; print the table, write JSON and a plot."""

from __future__ import annotations

import argparse
from pathlib import Path


def _names(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in _names(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sitl.fly import SHIPPED_MODEL
    from sitl.gps_imu_error import PROFILES
    from sitl.matrix import default_workers

    parser.add_argument(
        "--scenarios", type=_names, help="comma-separated scenario names or files (default: all shipped)"
    )
    parser.add_argument(
        "--profiles", type=_names, help=f"comma-separated error profiles (default: all of {', '.join(PROFILES)})"
    )
    parser.add_argument("--seeds", type=_ints, help="comma-separated seeds (default: each scenario's own)")
    parser.add_argument("--duration", type=float, help="fly only the first SECONDS of each scenario")
    parser.add_argument("--out", type=Path, default=Path("runs/matrix"), help="output folder (default %(default)s)")
    parser.add_argument(
        "--workers", type=int, help=f"parallel flights (default: os.cpu_count(), {default_workers()} here)"
    )
    parser.add_argument("--perception", choices=["cnn", "oracle"], default="cnn", help="as for `sitl fly`")
    parser.add_argument("--model", type=Path, default=SHIPPED_MODEL, help="CNN checkpoint (default: shipped)")
    parser.add_argument(
        "--fusion", type=_names, default=("none",),
        help="comma-separated PX4 profiles the autopilot fuses with (A, B, C, none = open loop), each flight once "
        "per profile (sitl fly --fusion; default none)",
    )
    parser.add_argument(
        "--companion-set", action="append", default=[], metavar="SECTION.KEY=VALUE",
        help="override a key of every flight's companion config (repeatable; as for `sitl fly`)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (none either off a terminal)")


def run(args: argparse.Namespace) -> int:
    from companion.errors import TurbineLocError
    from sitl.matrix import MatrixOptions, format_matrix, run_matrix

    if args.perception == "cnn" and not args.model.is_file():
        raise TurbineLocError(f"{args.model}: shipped model not found (train one with `companion train`)")
    res = run_matrix(
        MatrixOptions(
            scenarios=args.scenarios,
            profiles=args.profiles,
            seeds=args.seeds,
            duration_s=args.duration,
            out_dir=args.out,
            workers=args.workers,
            perception=args.perception,
            model=args.model,
            fusions=tuple(None if f.lower() == "none" else f.upper() for f in args.fusion),
            companion_set=tuple(args.companion_set),
        ),
        show_progress=not args.no_progress,
    )
    print(format_matrix(res.flights, res.summary))
    print(f"matrix: {args.out / 'matrix.json'}, {args.out / 'matrix.png'} ({res.wall_s:.0f} s)")
    return 1 if any("error" in f for f in res.flights) else 0
