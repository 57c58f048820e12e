"""Replay a session log through the pipeline on simulated time and write a new session MCAP."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = __doc__.splitlines()[0] if __doc__ else ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, help="recorded session log (.mcap)")
    parser.add_argument("--out", type=Path, required=True, help="new session log to write (.mcap)")
    parser.add_argument("--config", type=Path, default=None,
                        help="companion config (default: the recorded run's config file)")
    parser.add_argument("--model", type=Path, default=None, help="CNN checkpoint or ONNX file (selects CNN perception)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (none either off a terminal)")


def run(args: argparse.Namespace) -> int:
    from companion.app.replay import replay_session

    r = replay_session(args.log, args.out, args.config, model=args.model, show_progress=not args.no_progress)
    print(f"replayed {r.frames} frames of {r.log_path} with {r.config_path} in {r.wall_s:.1f} s -> {r.out_path}")
    print(f"  {len(r.keyframes)} keyframes, {len(r.published)} estimates published, "
          f"{r.messages_written} messages written")
    if r.config_differences:
        print(f"  config differs from the recording in: {', '.join(r.config_differences)}")
    for line in r.reproduction.summary().splitlines():
        print(f"  vs recorded: {line}")
    for w in r.warnings:
        print(f"  warning: {w}")
    return 0
