"""Calibrate the camera from a folder of chessboard photos and write the calibration file the app reads.

Prints the photos used, the RMS reprojection error and the intrinsics; refuses (exit 1, nothing written) a
calibration that is too poor (see ``companion.io.chessboard``), and an existing output file unless ``--force``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from companion.errors import CalibrationError

HELP = __doc__.splitlines()[0] if __doc__ else ""


def _pattern(text: str) -> tuple[int, int]:
    cols, sep, rows = text.lower().partition("x")
    if not (sep and cols.isdigit() and rows.isdigit()):
        raise argparse.ArgumentTypeError(f"expected COLSxROWS inner corners, e.g. 9x6, got {text!r}")
    return int(cols), int(rows)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", type=Path, help="folder of chessboard photos (png/jpg/bmp/tif) at flight resolution")
    parser.add_argument("--out", type=Path, required=True, help="calibration file to write (.yaml or .xml)")
    parser.add_argument("--pattern", type=_pattern, default=(9, 6),
                        help="inner corners per row x per column (default 9x6: a 10x7-square board)")
    parser.add_argument("--square-m", type=float, default=0.030, help="square side in metres (default 0.030)")
    parser.add_argument("--max-rms-px", type=float, default=0.5, help="refuse above this RMS error (default 0.5)")
    parser.add_argument("--min-views", type=int, default=10, help="photos with the board needed (default 10)")
    parser.add_argument("--force", action="store_true", help="replace OUT if it exists")


def run(args: argparse.Namespace) -> int:
    from companion.errors import ValidationError
    from companion.io.calibration import save_opencv_calibration
    from companion.io.chessboard import ChessboardConfig, calibrate_chessboard, list_images

    out: Path = args.out
    if out.suffix.lower() not in (".yaml", ".yml", ".xml"):
        raise CalibrationError(f"{out}: the calibration file must end in .yaml, .yml or .xml")
    if out.exists() and not args.force:
        raise CalibrationError(f"{out}: exists, not replaced (give --force to overwrite it)")
    try:
        config = ChessboardConfig(args.pattern, args.square_m, args.max_rms_px, args.min_views)
    except ValidationError as exc:
        raise CalibrationError(str(exc)) from None
    images = list_images(args.images)
    result = calibrate_chessboard(images, config)
    cam = result.camera
    for f in result.rejected:
        print(f"  no board: {f.name}")
    print(f"{len(result.used)} of {len(images)} photos used, corners cover {result.coverage:.0%} of the image")
    print(f"RMS reprojection error {result.rms_px:.3f} px (refused above {config.max_rms_px:g})")
    print(f"{cam.width_px}x{cam.height_px} px: fx {cam.fx_px:.2f} fy {cam.fy_px:.2f} cx {cam.cx_px:.2f} "
          f"cy {cam.cy_px:.2f}; k1 k2 p1 p2 k3 = {' '.join(f'{d:.5f}' for d in cam.dist)}")
    out.parent.mkdir(parents=True, exist_ok=True)
    save_opencv_calibration(out, cam)
    print(f"wrote {out}  ([camera] calibration_file = \"{out.name}\")")
    return 0
