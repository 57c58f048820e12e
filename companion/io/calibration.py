"""Camera intrinsics from a calibration file (OpenCV FileStorage, ROS ``camera_calibration``, Kalibr) or our TOML.

Three file formats, told apart by their keys (all read through ``cv2.FileStorage``'s node API, never through
``FileNode.mat()``, so a malformed matrix is a one-line :class:`CalibrationError`, not a ``cv2.error``):

- **OpenCV** (``cv2.FileStorage`` YAML/XML, OpenCV's calibration sample): ``camera_matrix`` (3x3 ``!!opencv-matrix``;
  also ``K``, ``cameraMatrix``), ``distortion_coefficients`` (1xN or Nx1, N in 4, 5, 8, 12, 14; also ``D``,
  ``dist_coeffs``, ``distCoeffs``; optional = no distortion), ``image_width``/``image_height``
  (also ``width``/``height``).
- **ROS** ``camera_calibration`` (``ost.yaml``, the ``sensor_msgs/CameraInfo`` YAML of ``camera_calibration_parsers``):
  the same keys, but the matrices are plain ``{rows, cols, data}`` maps; ``distortion_model`` must be
  ``plumb_bob`` or ``rational_polynomial`` (OpenCV's own model; ``equidistant`` is refused).
- **Kalibr** ``camchain.yaml`` (or ``camera.yaml``): ``cam0: {camera_model: pinhole, intrinsics: [fu, fv, pu, pv],
  distortion_model: radtan, distortion_coeffs: [k1, k2, r1, r2], resolution: [w, h]}``. Kalibr's radtan is
  OpenCV's k1 k2 p1 p2; ``equidistant`` (fisheye) and ``omni`` are other models than the app's and are refused.
  Give ``cam0`` (the first camera) or name another with ``calibration_camera`` in ``[camera]``.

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

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from companion.core.camera import CameraIntrinsics
from companion.errors import CalibrationError, ConfigError, ValidationError
from companion.io.tomlfile import Table

_K_KEYS = ("camera_matrix", "K", "cameraMatrix", "intrinsic_matrix")
_D_KEYS = ("distortion_coefficients", "D", "dist_coeffs", "distCoeffs", "distortion")
_W_KEYS = ("image_width", "width", "imageWidth")
_H_KEYS = ("image_height", "height", "imageHeight")
#: ROS distortion_model values that are OpenCV's radial-tangential model (camera_calibration_parsers)
_ROS_OPENCV_MODELS = ("plumb_bob", "rational_polynomial")
_DIST_SIZES = (4, 5, 8, 12, 14)


class _PyNode:
    """The part of ``cv2.FileNode``'s API this module uses, over plain YAML data (PyYAML ``safe_load``): for the
    files OpenCV's own YAML parser refuses (Kalibr writes nested block lists it cannot read)."""

    def __init__(self, v: object) -> None:
        self.v = v

    def empty(self) -> bool:
        return self.v is None

    def isMap(self) -> bool:  # noqa: N802 - cv2.FileNode's spelling
        return isinstance(self.v, dict)

    def isSeq(self) -> bool:  # noqa: N802
        return isinstance(self.v, list)

    def isInt(self) -> bool:  # noqa: N802
        return isinstance(self.v, int) and not isinstance(self.v, bool)

    def isReal(self) -> bool:  # noqa: N802
        return isinstance(self.v, float)

    def isString(self) -> bool:  # noqa: N802
        return isinstance(self.v, str)

    def getNode(self, key: str) -> _PyNode:  # noqa: N802
        return _PyNode(self.v.get(key) if isinstance(self.v, dict) else None)

    def size(self) -> int:
        return len(self.v) if isinstance(self.v, list | dict) else 1

    def at(self, i: int) -> _PyNode:
        return _PyNode(self.v[i] if isinstance(self.v, list) else None)

    def real(self) -> float:
        return float(self.v) if self.isInt() or self.isReal() else 0.0  # type: ignore[arg-type]

    def string(self) -> str:
        return self.v if isinstance(self.v, str) else ""


def _yaml_root(p: Path) -> _PyNode | None:
    """The file as plain YAML, or None if it is not (or PyYAML is not installed)."""
    try:
        import yaml
    except ImportError:
        return None
    try:
        text = p.read_text(encoding="utf-8")
        if text.startswith("%YAML:"):  # OpenCV's directive, not YAML's
            text = text.split("\n", 1)[1] if "\n" in text else ""
        return _PyNode(yaml.safe_load(text))
    except (yaml.YAMLError, UnicodeDecodeError, OSError, RecursionError):
        return None


def _child(node: cv2.FileNode, key: str) -> cv2.FileNode | None:
    """``node[key]`` or None; never raises (``getNode`` asserts on a node that is not a map)."""
    if not node.isMap():
        return None
    child = node.getNode(key)
    return None if child.empty() else child


def _first(node: cv2.FileNode, keys: Sequence[str]) -> tuple[str, cv2.FileNode] | None:
    for k in keys:
        child = _child(node, k)
        if child is not None:
            return k, child
    return None


def _numbers(p: Path, name: str, node: cv2.FileNode) -> list[float]:
    if not node.isSeq():
        raise CalibrationError(f"{p}: {name}: expected a list of numbers")
    out = []
    for i in range(node.size()):
        item = node.at(i)
        if not (item.isReal() or item.isInt()):
            raise CalibrationError(f"{p}: {name}: item {i} is not a number")
        out.append(float(item.real()))
    if not np.all(np.isfinite(out)):
        raise CalibrationError(f"{p}: {name}: contains NaN or infinity")
    return out


def _matrix(p: Path, name: str, node: cv2.FileNode) -> np.ndarray:
    """An ``!!opencv-matrix`` or a ROS ``{rows, cols, data}`` map, or a plain list (one row)."""
    if node.isSeq():
        return np.asarray(_numbers(p, name, node), np.float64).reshape(1, -1)
    if not node.isMap():
        raise CalibrationError(f"{p}: {name}: expected a matrix (rows, cols, data)")
    dims = []
    for key in ("rows", "cols"):
        d = _child(node, key)
        if d is None:
            raise CalibrationError(f"{p}: {name}.{key}: missing")
        v = d.real() if (d.isInt() or d.isReal()) else -1.0
        if not (v >= 1 and float(v).is_integer()):
            raise CalibrationError(f"{p}: {name}.{key}: must be a positive integer")
        dims.append(int(v))
    data_node = _child(node, "data")
    if data_node is None:
        raise CalibrationError(f"{p}: {name}.data: missing")
    dt = _child(node, "dt")
    if dt is not None and dt.isString() and len(dt.string()) > 1:
        raise CalibrationError(f"{p}: {name}.dt: {dt.string()!r}: only one channel supported")
    data = _numbers(p, f"{name}.data", data_node)
    rows, cols = dims
    if len(data) != rows * cols:
        raise CalibrationError(f"{p}: {name}: rows {rows} x cols {cols} = {rows * cols} values, but data holds "
                               f"{len(data)}")
    return np.asarray(data, np.float64).reshape(rows, cols)


def _size(p: Path, name: str, v: float) -> int:
    if not (v > 0 and float(v).is_integer() and v <= 100_000):
        raise CalibrationError(f"{p}: {name}: must be a positive integer, got {v}")
    return int(v)


def _scalar_size(p: Path, root: cv2.FileNode, keys: tuple[str, ...]) -> int:
    f = _first(root, keys)
    if f is None:
        raise CalibrationError(f"{p}: {keys[0]}: missing")
    name, node = f
    if not (node.isInt() or node.isReal()):
        raise CalibrationError(f"{p}: {name}: must be a positive integer")
    return _size(p, name, node.real())


def _intrinsics(p: Path, w: int, h: int, K: np.ndarray, kname: str, dist: Sequence[float]) -> CameraIntrinsics:
    if K.shape != (3, 3):
        raise CalibrationError(f"{p}: {kname}: expected a 3x3 matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(f"{p}: {kname}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if abs(K[2, 2] - 1.0) > 1e-9 or abs(K[1, 0]) > 1e-9 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9:
        raise CalibrationError(f"{p}: {kname}: not an upper-triangular camera matrix with K[2,2] = 1")
    if K[0, 1] != 0.0:
        raise CalibrationError(f"{p}: {kname}: skew is not supported (K[0,1] = {K[0, 1]})")
    _plausible(f"{p}: {kname}", w, h, K[0, 2], K[1, 2], dist)
    try:
        return CameraIntrinsics(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2], tuple(float(x) for x in dist))
    except ValidationError as exc:
        raise CalibrationError(f"{p}: {exc}") from None


#: largest |coefficient| accepted: real radial-tangential fits stay within tens (k3 of wide lenses, the rational
#: model's k4-k6); far beyond that the file is corrupt and the projection would overflow
MAX_ABS_DISTORTION = 1000.0


def _plausible(where: str, w: int, h: int, cx: float, cy: float, dist: Sequence[float]) -> None:
    """The principal point lies in the image and the distortion is finite and bounded (a calibration, not junk)."""
    if not (0.0 <= cx <= w and 0.0 <= cy <= h):
        raise CalibrationError(f"{where}: principal point ({cx:g}, {cy:g}) lies outside the {w}x{h} image")
    bad = [d for d in dist if not abs(d) <= MAX_ABS_DISTORTION]
    if bad:
        raise CalibrationError(f"{where}: distortion coefficient {bad[0]:g} is implausible (|d| > "
                               f"{MAX_ABS_DISTORTION:g})")


def _opencv_or_ros(p: Path, root: cv2.FileNode) -> CameraIntrinsics:
    found = _first(root, _K_KEYS)
    if found is None:
        raise CalibrationError(f"{p}: camera_matrix: missing")
    kname, knode = found
    K = _matrix(p, kname, knode)
    model = _child(root, "distortion_model")
    if model is not None:  # ROS camera_calibration
        name = model.string() if model.isString() else ""
        if name not in _ROS_OPENCV_MODELS:
            raise CalibrationError(f"{p}: distortion_model: {name!r} is not supported (expected "
                                   f"{' or '.join(_ROS_OPENCV_MODELS)}: OpenCV's radial-tangential model)")
    dist: Sequence[float] = (0.0,) * 5
    dfound = _first(root, _D_KEYS)
    if dfound is not None:
        dname, dnode = dfound
        D = _matrix(p, dname, dnode)
        if 1 not in D.shape or D.size not in _DIST_SIZES:
            raise CalibrationError(f"{p}: {dname}: expected 1xN or Nx1 with N in 4, 5, 8, 12, 14, got {D.shape}")
        dist = D.ravel().tolist()
    return _intrinsics(p, _scalar_size(p, root, _W_KEYS), _scalar_size(p, root, _H_KEYS), K, kname, dist)


def _kalibr(p: Path, root: cv2.FileNode, camera: str) -> CameraIntrinsics:
    cam = _child(root, camera)
    if cam is None or not cam.isMap():
        raise CalibrationError(f"{p}: {camera}: missing (a Kalibr file names its cameras cam0, cam1, ...)")

    def text(key: str) -> str:
        n = _child(cam, key)
        if n is None or not n.isString():
            raise CalibrationError(f"{p}: {camera}.{key}: missing")
        return str(n.string())

    def nums(key: str, count: int) -> list[float]:
        n = _child(cam, key)
        if n is None:
            raise CalibrationError(f"{p}: {camera}.{key}: missing")
        v = _numbers(p, f"{camera}.{key}", n)
        if len(v) != count:
            raise CalibrationError(f"{p}: {camera}.{key}: expected {count} numbers, got {len(v)}")
        return v

    if text("camera_model") != "pinhole":
        raise CalibrationError(f"{p}: {camera}.camera_model: {text('camera_model')!r} is not supported (pinhole only)")
    model = text("distortion_model")
    if model not in ("radtan", "none"):
        raise CalibrationError(f"{p}: {camera}.distortion_model: {model!r} is not supported (radtan or none; "
                               "equidistant is the fisheye model, not OpenCV's radial-tangential one)")
    fu, fv, pu, pv = nums("intrinsics", 4)
    dist = nums("distortion_coeffs", 4) if model == "radtan" else [0.0] * 4
    w, h = nums("resolution", 2)
    K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])
    return _intrinsics(p, _size(p, f"{camera}.resolution", w), _size(p, f"{camera}.resolution", h), K,
                       f"{camera}.intrinsics", dist)


def load_calibration(path: str | Path, camera: str = "cam0") -> CameraIntrinsics:
    """Read intrinsics from an OpenCV, ROS or Kalibr calibration file (see the module docstring).

    ``camera``: the Kalibr camera to take. Errors name the file and the field, in one line.
    """
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{p}: file not found")
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):  # OpenCV's parser raises SystemError on some garbage
        fs = None
    if fs is None or not fs.isOpened():
        plain = _yaml_root(p) if p.suffix.lower() in (".yaml", ".yml") else None
        if plain is None or not plain.isMap():
            raise CalibrationError(f"{p}: not an OpenCV/ROS/Kalibr YAML or XML calibration file")
        return _from_root(p, plain, camera)  # type: ignore[arg-type]
    try:
        return _from_root(p, fs.root(), camera)
    except cv2.error as exc:  # anything the node API still refuses: one line, never a traceback
        raise CalibrationError(f"{p}: unreadable calibration ({str(exc).strip().splitlines()[-1][:160]})") from None
    finally:
        fs.release()


def _from_root(p: Path, root: cv2.FileNode, camera: str) -> CameraIntrinsics:
    if not root.isMap():
        raise CalibrationError(f"{p}: not a calibration file (its top level is not a map of keys)")
    if _first(root, _K_KEYS) is None and (_child(root, camera) is not None or _child(root, "cam0") is not None):
        return _kalibr(p, root, camera)
    return _opencv_or_ros(p, root)


def load_opencv_calibration(path: str | Path) -> CameraIntrinsics:
    """Read intrinsics from an OpenCV (or ROS / Kalibr) calibration file; see :func:`load_calibration`."""
    return load_calibration(path)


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
        camera = t.get("calibration_camera", str, "cam0")
        return load_calibration(path if path.is_absolute() else base_dir / path, camera)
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
    cx, cy = t.number("cx_px"), t.number("cy_px")
    try:
        cam = CameraIntrinsics(w, h, fx, fy, cx, cy, tuple(float(x) for x in dist))
    except (ValidationError, TypeError, ValueError) as exc:
        raise t.error("dist", str(exc)) from None
    try:
        _plausible(f"{t.source}: {t.section}", w, h, cx, cy, cam.dist)
    except CalibrationError as exc:
        raise ConfigError(str(exc)) from None
    return cam
