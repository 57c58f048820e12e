"""Recover a session log cut short (kill -9, power loss) into a clean, indexed MCAP file.

The recovered file is written beside the output as ``OUT.partial`` and renamed into place only once it holds at
least one message, so a failed recovery never leaves a file behind. An existing output is never replaced
unless ``--force`` is given (a complete session is worth more than a recovered prefix of it). Nothing
recovered is an error (exit 1).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
from pathlib import Path

from companion.errors import LogError

HELP = __doc__.splitlines()[0] if __doc__ else ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, help="damaged session log (.mcap)")
    parser.add_argument("--out", type=Path, default=None, help="recovered file (default: IN.recovered.mcap)")
    parser.add_argument("--force", action="store_true", help="replace OUT if it exists")


def run(args: argparse.Namespace) -> int:
    from companion.io.mcap_read import recover

    out: Path = args.out or args.log.with_name(args.log.stem + ".recovered.mcap")
    if out.resolve() == args.log.resolve():
        raise LogError(f"{out}: the output must differ from the input")
    if out.exists() and not args.force:
        raise LogError(f"{out}: exists, not replaced (give --force to overwrite it, or --out another file)")
    partial = out.with_name(out.name + ".partial")
    try:
        r = recover(args.log, partial)
        if r.messages == 0:
            reason = r.stop_reason or ("the input holds no messages" if r.complete else "no data-end record")
            raise LogError(f"{args.log}: nothing recovered, 0 messages ({reason}); {out} not written")
        try:
            os.replace(partial, out)
        except OSError as exc:
            raise LogError(f"{out}: cannot write: {exc.strerror}") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            partial.unlink()
    r = dataclasses.replace(r, path_out=str(out))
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
