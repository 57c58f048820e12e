"""Camera intrinsics from an OpenCV calibration file (YAML/XML written by ``cv2.FileStorage``) or our TOML.

OpenCV files: ``camera_matrix`` (3x3; also accepted: ``K``, ``cameraMatrix``), ``distortion_coefficients``
(1xN or Nx1 with N in 4, 5, 8, 12, 14; also ``D``, ``dist_coeffs``, ``distCoeffs``; optional = no distortion),
``image_width`` and ``image_height`` (also ``width``/``height``). This is what OpenCV's calibration sample and
ROS ``camera_calibration`` style exports contain.

Our TOML (``[camera]`` in the app config)::

    [camera]
    width_px = 640
    height_px = 480
    fx_px = 520.0
    fy_px = 520.0
    cx_px = 319.5
    cy_px = 239.5
    dist = [0.0, 0.0, 0.0, 0.0, 0.0]   # optional, OpenCV order k1 k2 p1 p2 k3 ...
    # or: calibration_file = "cam.yaml" (relative to the config file), or hfov_deg = 90.0
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from companion.core.camera import CameraIntrinsics
from companion.errors import CalibrationError, ValidationError
from companion.io.tomlfile import Table

_K_KEYS = ("camera_matrix", "K", "cameraMatrix", "intrinsic_matrix")
_D_KEYS = ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs", "distortion")
_W_KEYS = ("image_width", "width", "imageWidth")
_H_KEYS = ("image_height", "height", "imageHeight")


def _first_node(fs: cv2.FileStorage, keys: tuple[str, ...]) -> tuple[str, cv2.FileNode] | None:
    for k in keys:
        node = fs.getNode(k)
        if not node.empty():
            return k, node
    return None


def load_opencv_calibration(path: str | Path) -> CameraIntrinsics:
    """Read intrinsics from an OpenCV FileStorage YAML/XML file. Errors name the file and the field."""
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{p}: file not found")
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):  # OpenCV's parser raises SystemError on some garbage
        raise CalibrationError(f"{p}: not an OpenCV YAML/XML calibration file") from None
    if not fs.isOpened():
        raise CalibrationError(f"{p}: not an OpenCV YAML/XML calibration file")
    try:
        found = _first_node(fs, _K_KEYS)
        if found is None:
            raise CalibrationError(f"{p}: camera_matrix: missing")
        kname, knode = found
        K = knode.mat()
        if K is None or K.shape != (3, 3):
            shape = None if K is None else K.shape
            raise CalibrationError(f"{p}: {kname}: expected a 3x3 matrix, got shape {shape}")
        K = K.astype(np.float64)
        if not np.all(np.isfinite(K)):
            raise CalibrationError(f"{p}: {kname}: contains NaN or infinity")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationError(f"{p}: {kname}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        if abs(K[2, 2] - 1.0) > 1e-9 or abs(K[1, 0]) > 1e-9 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9:
            raise CalibrationError(f"{p}: {kname}: not an upper-triangular camera matrix with K[2,2] = 1")
        dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
        dfound = _first_node(fs, _D_KEYS)
        if dfound is not None:
            dname, dnode = dfound
            D = dnode.mat()
            if D is None or D.ndim != 2 or 1 not in D.shape or D.size not in (4, 5, 8, 12, 14):
                shape = None if D is None else D.shape
                raise CalibrationError(f"{p}: {dname}: expected 1xN or Nx1 with N in 4, 5, 8, 12, 14, got {shape}")
            if not np.all(np.isfinite(D)):
                raise CalibrationError(f"{p}: {dname}: contains NaN or infinity")
            dist = tuple(float(x) for x in D.ravel())
        size = []
        for keys in (_W_KEYS, _H_KEYS):
            f = _first_node(fs, keys)
            if f is None:
                raise CalibrationError(f"{p}: {keys[0]}: missing")
            v = f[1].real()
            if not (v > 0 and float(v).is_integer()):
                raise CalibrationError(f"{p}: {f[0]}: must be a positive integer, got {v}")
            size.append(int(v))
        if K[0, 1] != 0.0:
            raise CalibrationError(f"{p}: {kname}: skew is not supported (K[0,1] = {K[0, 1]})")
        try:
            return CameraIntrinsics(size[0], size[1], K[0, 0], K[1, 1], K[0, 2], K[1, 2], dist)
        except ValidationError as exc:
            raise CalibrationError(f"{p}: {exc}") from None
    finally:
        fs.release()


def save_opencv_calibration(path: str | Path, cam: CameraIntrinsics) -> None:
    """Write intrinsics the way OpenCV's calibration tools do (YAML or XML by extension)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", cam.width_px)
    fs.write("image_height", cam.height_px)
    fs.write("camera_matrix", cam.K)
    fs.write("distortion_coefficients", cam.dist_array.reshape(1, -1))
    fs.release()


def parse_camera_table(t: Table, base_dir: Path) -> CameraIntrinsics:
    """Intrinsics from a ``[camera]`` TOML table: ``calibration_file``, ``hfov_deg`` or explicit values."""
    if t.has("calibration_file"):
        path = Path(t.get("calibration_file", str))
        cam = load_opencv_calibration(path if path.is_absolute() else base_dir / path)
        return cam
    w = t.integer("width_px", lo=16, hi=10000)
    h = t.integer("height_px", lo=16, hi=10000)
    if t.has("hfov_deg"):
        return CameraIntrinsics.from_fov(w, h, t.number("hfov_deg", lo=5.0, hi=170.0))
    fx, fy = t.number("fx_px"), t.number("fy_px")
    for name, v in (("fx_px", fx), ("fy_px", fy)):
        if v <= 0:
            raise t.error(name, f"focal length must be positive, got {v}")
    dist = t.get("dist", list, [0.0] * 5)
    if len(dist) not in (4, 5, 8, 12, 14):
        raise t.error("dist", f"expected 4, 5, 8, 12 or 14 coefficients, got {len(dist)}")
    try:
        return CameraIntrinsics(w, h, fx, fy, t.number("cx_px"), t.number("cy_px"), tuple(float(x) for x in dist))
    except (ValidationError, TypeError, ValueError) as exc:
        raise t.error("dist", str(exc)) from None
