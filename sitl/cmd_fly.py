"""Fly a simulated inspection: mock PX4 + synthetic camera + `companion run`, scored against ground truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sitl.fly import SHIPPED_MODEL

    parser.add_argument(
        "--scenario", default="onshore_default", help="scenario name or TOML file (default %(default)s)"
    )
    parser.add_argument("--out", type=Path, default=Path("runs/fly"), help="output folder (default %(default)s)")
    parser.add_argument("--offline", action="store_true", help="in-process on simulated time (deterministic, fast)")
    parser.add_argument(
        "--perception",
        choices=["cnn", "oracle"],
        default="cnn",
        help="cnn: the shipped model (default); oracle: ground-truth heatmaps (debugging only)",
    )
    parser.add_argument("--model", type=Path, default=SHIPPED_MODEL, help="CNN checkpoint (default: shipped)")
    parser.add_argument("--duration", type=float, help="fly only the first SECONDS of the scenario")
    parser.add_argument(
        "--seed", type=int, help="replace the scenario's seed (another GPS/IMU error realisation and scenery)"
    )
    parser.add_argument(
        "--errors",
        choices=["benign", "realistic", "rtk", "harsh"],
        help="replace the scenario's GPS/IMU error profile ([errors] profile; sitl/scenarios/README.md)",
    )
    parser.add_argument("--no-record", action="store_true", help="do not write the session MCAP log")
    parser.add_argument(
        "--fusion",
        nargs="?",
        const="B",
        choices=["A", "B", "C"],
        help="closed loop: the autopilot fuses the estimates it receives (emulated EKF2, sitl/ekf_fusion.py) with "
        "deploy/PX4.md's profile B (GNSS-anchored, the default of a bare --fusion) or C (no GNSS lon/lat), A: "
        "nothing fused (monitor); live "
        "the mock autopilot, --offline in-process",
    )
    parser.add_argument(
        "--render-live",
        action="store_true",
        help="live only: render each camera frame during the flight (on the companion's CPU, and late by the "
        "render time) instead of before it",
    )
    parser.add_argument(
        "--clock-rate",
        type=float,
        default=1.0,
        help="live only: the mock autopilot's clock runs at RATE x the wall clock, as a lockstep simulator's "
        "does (default %(default)s)",
    )
    parser.add_argument(
        "--faults",
        type=Path,
        help="live only: inject the faults of FILE.toml (sitl/faults/all.toml has one of each) through a MAVLink "
        "relay and the camera stream, and print what was sent during each",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON instead of the table")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (none either off a terminal)")
    parser.add_argument(
        "--companion-set", action="append", default=[], metavar="SECTION.KEY=VALUE",
        help="override a key of the generated companion config (repeatable; VALUE in TOML, e.g. "
        "graph.telemetry_correlation_s=none, filter.fuse_keyframes=true): an A/B of an estimator setting",
    )


def run(args: argparse.Namespace) -> int:
    from sitl.fly import FlyOptions, fly, format_table

    report = fly(
        FlyOptions(
            scenario=args.scenario,
            out_dir=args.out,
            offline=args.offline,
            perception=args.perception,
            model=args.model,
            duration_s=args.duration,
            record=not args.no_record,
            fusion=args.fusion,
            prerender_camera=not args.render_live,
            seed=args.seed,
            errors=args.errors,
            clock_rate=args.clock_rate,
            faults=args.faults,
            companion_set=tuple(args.companion_set),
            show_progress=not args.no_progress,
        )
    )
    print(json.dumps(report, indent=2) if args.json else format_table(report))
    if report.get("faults") and not args.json:
        from sitl.fault_report import format_fault_table

        print(format_fault_table(report["faults"]["table"]))
        print(f"fault table: {args.out / 'faults.json'}")
    print(f"report: {args.out / 'report.json'}")
    return 0
