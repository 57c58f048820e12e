"""Camera intrinsics from a folder of chessboard photos (OpenCV ``findChessboardCorners`` + ``calibrateCamera``).

What ``companion calibrate`` runs. The model is OpenCV's pinhole with radial-tangential distortion
(k1 k2 p1 p2 k3), the one :class:`~companion.core.camera.CameraIntrinsics` holds. A calibration is refused
(:class:`~companion.errors.CalibrationError`, nothing written) when

- fewer than ``min_views`` photos show the whole board (OpenCV's calibration tutorial: at least 10 views);
- the photos differ in size (the calibration holds for one resolution: the one the camera streams);
- the RMS reprojection error exceeds ``max_rms_px`` (0.5 px: a sharp board flat on a rigid plate calibrates to
  0.1-0.3 px; above 0.5 px the board bent, the photos blurred or the corners were mis-detected);
- the board's corners covered less than ``min_coverage`` of the image (the distortion far from the centre
  is then extrapolated, and it is largest exactly there).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from companion.core.camera import CameraIntrinsics
from companion.errors import CalibrationError, ValidationError

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True)
class ChessboardConfig:
    """``inner_corners``: corners per row and per column (a 10x7-square board has 9x6); ``square_m``: square side."""

    inner_corners: tuple[int, int] = (9, 6)
    square_m: float = 0.030
    max_rms_px: float = 0.5
    min_views: int = 10
    min_coverage: float = 0.5

    def __post_init__(self) -> None:
        if min(self.inner_corners) < 2:
            raise ValidationError(f"chessboard needs at least 2x2 inner corners, got {self.inner_corners}")
        if not self.square_m > 0:
            raise ValidationError(f"square_m must be > 0, got {self.square_m}")
        if not (self.max_rms_px > 0 and self.min_views >= 3 and 0 <= self.min_coverage <= 1):
            raise ValidationError("max_rms_px > 0, min_views >= 3 and min_coverage within [0, 1] are required")


@dataclass(frozen=True)
class ChessboardCalibration:
    """The result: intrinsics, RMS reprojection error (px), which photos were used, the corners' coverage."""

    camera: CameraIntrinsics
    rms_px: float
    used: tuple[Path, ...]
    rejected: tuple[Path, ...]
    coverage: float  # fraction of the image inside the convex hull of all detected corners


def list_images(folder: Path) -> list[Path]:
    """The photos in ``folder`` (sorted by name); CalibrationError if it is not a folder or holds none."""
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: not a folder of chessboard photos")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise CalibrationError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def calibrate_chessboard(images: list[Path], config: ChessboardConfig = ChessboardConfig()) -> ChessboardCalibration:
    """Detect the board in every photo, calibrate, and refuse a poor result (see the module docstring)."""
    cols, rows = config.inner_corners
    board = np.zeros((cols * rows, 3), np.float32)
    board[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * config.square_m
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    obj_pts: list[np.ndarray] = []
    img_pts: list[np.ndarray] = []
    used: list[Path] = []
    rejected: list[Path] = []
    size: tuple[int, int] | None = None
    first: Path | None = None
    for f in images:
        gray = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise CalibrationError(f"{f}: not a readable image")
        this = (int(gray.shape[1]), int(gray.shape[0]))
        if size is None:
            size, first = this, f
        elif this != size:
            raise CalibrationError(f"{f}: {this[0]}x{this[1]} px, but {first} is {size[0]}x{size[1]}: calibrate one "
                                   "resolution, the one the camera streams")
        ok, corners = cv2.findChessboardCorners(gray, (cols, rows),
                                                cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            rejected.append(f)
            logger.info("%s: no %dx%d board found", f, cols, rows)
            continue
        corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria)
        obj_pts.append(board)
        img_pts.append(corners)
        used.append(f)
    if size is None:
        raise CalibrationError("no images given")
    if len(used) < config.min_views:
        raise CalibrationError(f"the {cols}x{rows} board was found in {len(used)} of {len(images)} photos, fewer than "
                               f"{config.min_views}: take more (whole board in view, sharp, tilted up to 45 deg)")
    all_pts = np.concatenate([p.reshape(-1, 2) for p in img_pts]).astype(np.float32)
    coverage = float(cv2.contourArea(cv2.convexHull(all_pts))) / float(size[0] * size[1])
    if coverage < config.min_coverage:
        raise CalibrationError(f"the board's corners cover {coverage:.0%} of the image, less than "
                               f"{config.min_coverage:.0%}: add photos with the board near the edges and corners")
    rms, K, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, size, None, None)
    if not (np.isfinite(rms) and np.all(np.isfinite(K)) and np.all(np.isfinite(dist))):
        raise CalibrationError("calibration did not converge (non-finite result)")
    if rms > config.max_rms_px:
        raise CalibrationError(f"RMS reprojection error {rms:.3f} px exceeds {config.max_rms_px:g} px: refused (a bent "
                               "board, blurred photos or a wrong --pattern); nothing written")
    try:
        cam = CameraIntrinsics(size[0], size[1], float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                               tuple(float(x) for x in dist.ravel()[:5]))
    except ValidationError as exc:
        raise CalibrationError(f"calibration result refused: {exc}") from None
    return ChessboardCalibration(cam, float(rms), tuple(used), tuple(rejected), coverage)
