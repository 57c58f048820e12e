"""Export a session log: trajectories as TUM files for evo (ground truth, telemetry, estimate)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = __doc__.splitlines()[0] if __doc__ else ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, nargs="+",
                        help="session log (.mcap); a live sitl fly's truth.mcap may follow its session.mcap")
    parser.add_argument("--tum", type=Path, required=True, metavar="DIR",
                        help="write groundtruth/telemetry/estimate/optimised .tum files (and, with ground truth, "
                             "groundtruth_at_<name>.tum at each scored pose's time) into DIR")
    parser.add_argument("--time-origin-usec", type=int, default=None, metavar="US",
                        help="stamp the files in seconds since this session-clock time (default: the session's "
                             "own time_origin_usec, 0 for sitl fly --offline: the flight's start)")


def run(args: argparse.Namespace) -> int:
    from companion.io.tum import export_tum

    res = export_tum(args.log, args.tum, args.time_origin_usec)
    for name, path in res.files.items():
        print(f"{path}: {res.counts[name]} poses")
    print(f"stamps: seconds since {res.time_origin_usec} us on the session clock")
    if res.evo_commands:
        print("APE as sitl fly and companion report score it (no alignment, ground truth at each pose's time):")
        for name, (trans, rot) in res.evo_commands.items():
            print(f"  {name}: {trans}")
            print(f"  {' ' * len(name)}  {rot}")
    elif "estimate" in res.files:
        print(f"no ground truth in this log; e.g. evo_traj tum {res.files['estimate']} --plot")
    return 0
