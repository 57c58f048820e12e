"""Pre-flight check: config, turbine, calibration, camera, model, autopilot link, EKF origin, rates, parameters."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, required=True, help="app config TOML (as for companion run)")
    parser.add_argument("--frames", type=int, default=30, help="camera frames to grab")
    parser.add_argument("--camera-timeout-s", type=float, default=5.0, help="longest wait for those frames")
    parser.add_argument("--listen-s", type=float, default=3.0, help="seconds of telemetry to measure rates over")
    parser.add_argument("--connect-timeout-s", type=float, help="wait for the heartbeat (default: the config's)")
    parser.add_argument("--no-camera", action="store_true", help="skip the camera")
    parser.add_argument("--no-model", action="store_true", help="skip loading the model")
    parser.add_argument("--no-autopilot", action="store_true", help="skip the autopilot link")


def run(args: argparse.Namespace) -> int:
    from companion.app.check import CheckOptions, run_check

    options = CheckOptions(frames=args.frames, camera_timeout_s=args.camera_timeout_s, listen_s=args.listen_s,
                           connect_timeout_s=args.connect_timeout_s, camera=not args.no_camera,
                           model=not args.no_model, autopilot=not args.no_autopilot)
    report = run_check(args.config, options)
    print(report.table())
    return 0 if report.ready else 1
