"""Export a skeleton CNN checkpoint to ONNX (for the ONNX Runtime backend)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = __doc__.splitlines()[0] if __doc__ else ""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, required=True, help="checkpoint (.pt)")
    parser.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    parser.add_argument("--no-check", action="store_true", help="skip the torch/ONNX agreement check")


def run(args: argparse.Namespace) -> int:
    from companion.perception.onnx_backend import check_agreement, export_onnx

    out = export_onnx(args.model, args.out)
    msg = f"wrote {out}"
    if not args.no_check:
        diff = check_agreement(args.model, out)
        msg += f"; max |torch - onnx| = {diff:.2e} on a random input"
    print(msg)
    return 0
