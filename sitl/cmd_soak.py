"""A long offline flight in one process: resident memory and keyframe latency over time (a benchmark).

Example: ``sitl soak --duration 3600 --out runs/soak`` (1 h simulated; ``--perception oracle`` spares the CNN;
``--trace-python`` tells Python-heap growth from native growth). ``OUT/soak.json`` is rewritten at every sample.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="onshore_default", help="scenario name or TOML (default %(default)s)")
    parser.add_argument("--duration", type=float, default=3600.0,
                        help="simulated seconds; the inspection is flown over them (default %(default)s)")
    parser.add_argument("--perception", choices=["cnn", "oracle"], default="cnn", help="default %(default)s")
    parser.add_argument("--errors", choices=["benign", "realistic", "rtk", "harsh"], default=None,
                        help="GPS/IMU error profile (default: the scenario's); its drift is scaled to the soak")
    parser.add_argument("--sample", type=float, default=10.0, help="RSS sample period, wall s (default %(default)s)")
    parser.add_argument("--segments", type=int, default=10, help="latency/error segments (default %(default)s)")
    parser.add_argument("--trace-python", action="store_true",
                        help="sample the Python heap too (tracemalloc, ~20 %% slower): Python vs native growth")
    parser.add_argument("--out", type=Path, default=Path("runs/soak"), help="output folder (default %(default)s)")
    parser.add_argument("--companion-set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a key of the generated companion config (repeatable, as sitl fly's), e.g. "
                        "graph.fixed_lag_s=60")
    parser.add_argument("--start", type=float, default=0.0, metavar="S",
                        help="begin the flight at S simulated seconds (a fresh app meeting the soak's flight under "
                        "way): what happens at a time of a long soak without flying up to it")
    parser.add_argument("--keyframe-log-from", type=float, default=None, metavar="S",
                        help="from S simulated seconds on, one line per keyframe in OUT/keyframes.tsv (why it was "
                        "good or not, the health state, its errors against the truth)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (none either off a terminal)")


def run(args: argparse.Namespace) -> int:
    from companion.errors import TurbineLocError
    from sitl.soak import format_soak, run_soak

    if not (args.duration > 0 and args.sample > 0 and args.segments >= 1):
        raise TurbineLocError("--duration and --sample must be > 0, --segments >= 1")
    if not 0.0 <= args.start < args.duration:
        raise TurbineLocError(f"--start must be within [0, --duration), got {args.start}")
    report = run_soak(args.scenario, args.duration, args.perception, args.out, args.sample, args.segments,
                      errors=args.errors, trace_python=args.trace_python, show_progress=not args.no_progress,
                      companion_set=tuple(args.companion_set), start_s=args.start,
                      keyframe_log_from_s=args.keyframe_log_from)
    print(format_soak(report))
    print(f"report: {args.out / 'soak.json'}")
    return 0
