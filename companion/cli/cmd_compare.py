"""Compare two session logs: keyframe pose differences, errors vs ground truth, correspondences, timing."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = __doc__.splitlines()[0] if __doc__ else ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", type=Path, help="session log A (.mcap), e.g. the recorded flight")
    parser.add_argument("b", type=Path, help="session log B (.mcap), e.g. its replay")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR", help="write compare.json and compare.png")
    parser.add_argument("--max-dt", type=float, default=0.05, metavar="S",
                        help="keyframes match when their frame times differ by at most S seconds (default 0.05)")


def run(args: argparse.Namespace) -> int:
    from companion.reporting import compare_runs, write_comparison

    cmp = compare_runs(args.a, args.b, max_dt_s=args.max_dt)
    print(cmp.format())
    if args.out is not None:
        files = write_comparison(cmp, args.out)
        print(f"wrote {files['json']} and {files['png']}")
    return 0
