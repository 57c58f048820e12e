"""Run the onboard app: MAVSDK telemetry + camera -> pose estimates to the autopilot (until SIGINT)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

#: the app's normal events ("autopilot link up", health changes such as TRACKING) are INFO: shown by default
LOG_LEVEL = logging.INFO


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", type=Path, required=True, help="app config TOML (see deploy/companion.example.toml)"
    )
    parser.add_argument("--stats-out", type=Path, help="write the run's counters as JSON here at exit")


def run(args: argparse.Namespace) -> int:
    from companion.app.runner import run_companion
    from companion.io.config import load_config

    config = load_config(args.config, origin_from_autopilot=True)  # the turbine is placed about the EKF origin
    stats = run_companion(config)
    if args.stats_out is not None:
        import json
        from dataclasses import asdict

        args.stats_out.write_text(json.dumps(asdict(stats)))
    lat = sorted(stats.keyframe_latency_ms)
    p50 = lat[len(lat) // 2] if lat else float("nan")
    print(
        f"companion: {stats.frames} frames, {stats.keyframes} keyframes (latency p50 {p50:.0f} ms), "
        f"{stats.estimates_sent} estimates sent, {stats.estimates_suppressed} suppressed, "
        f"{stats.send_errors} send errors, task restarts {stats.task_restarts or 0}"
    )
    return 0
