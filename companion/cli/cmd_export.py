"""Export a session log: trajectories as TUM files for evo (ground truth, telemetry, estimate)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = __doc__.splitlines()[0] if __doc__ else ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, help="session log (.mcap)")
    parser.add_argument("--tum", type=Path, required=True, metavar="DIR",
                        help="write groundtruth/telemetry/estimate/optimised .tum files into DIR")


def run(args: argparse.Namespace) -> int:
    from companion.io.tum import export_tum

    res = export_tum(args.log, args.tum)
    for name, path in res.files.items():
        print(f"{path}: {res.counts[name]} poses")
    if "groundtruth" in res.files and "estimate" in res.files:
        print(f"e.g. evo_ape tum {res.files['groundtruth']} {res.files['estimate']}")
    return 0
