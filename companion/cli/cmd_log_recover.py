"""Recover a session log cut short (kill -9, power loss) into a clean, indexed MCAP file."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = __doc__.splitlines()[0] if __doc__ else ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, help="damaged session log (.mcap)")
    parser.add_argument("--out", type=Path, default=None, help="recovered file (default: IN.recovered.mcap)")


def run(args: argparse.Namespace) -> int:
    from companion.io.mcap_read import recover

    out = args.out or args.log.with_name(args.log.stem + ".recovered.mcap")
    r = recover(args.log, out)
    span = ""
    if r.time_range_usec is not None:
        t0, t1 = r.time_range_usec
        span = f", {(t1 - t0) / 1e6:.1f} s of data ({t0 / 1e6:.3f} .. {t1 / 1e6:.3f} s)"
    state = "input was complete" if r.complete else f"input ended early: {r.stop_reason or 'no data-end record'}"
    print(f"recovered {r.messages} messages on {len(r.messages_per_topic)} topics{span} -> {r.path_out}")
    print(f"  {r.chunks} chunks read, {r.chunks_unreadable} unreadable skipped, {r.metadata} metadata records, "
          f"{r.orphan_messages} messages without a channel; {r.bytes_salvaged} of {r.bytes_in} bytes used; {state}")
    for topic, n in sorted(r.messages_per_topic.items()):
        print(f"  {topic:<28} {n:>8}")
    return 0
