"""OpenCV calibration files and our [camera] table: good files load, bad files name file and field."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.core.camera import CameraIntrinsics
from companion.errors import CalibrationError, ConfigError
from companion.io.calibration import load_opencv_calibration, parse_camera_table, save_opencv_calibration
from companion.io.tomlfile import Table


@pytest.mark.parametrize("ext", ["yaml", "xml"])
def test_round_trip(tmp_path: Path, ext: str):
    cam = CameraIntrinsics(640, 480, 510.0, 512.0, 320.5, 241.0, (-0.1, 0.02, 0.001, 0.0, -0.003))
    path = tmp_path / f"cam.{ext}"
    save_opencv_calibration(path, cam)
    assert load_opencv_calibration(path) == cam


def _write(path: Path, **nodes):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in nodes.items():
        fs.write(k, v)
    fs.release()
    return path


K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


@pytest.mark.parametrize(
    "nodes,field",
    [
        (dict(image_width=640, image_height=480), "camera_matrix: missing"),
        (dict(camera_matrix=np.eye(2), image_width=640, image_height=480), "camera_matrix: expected a 3x3"),
        (dict(camera_matrix=np.diag([-5.0, 500, 1]), image_width=640, image_height=480), "camera_matrix: focal"),
        (
            dict(camera_matrix=K, distortion_coefficients=np.zeros((2, 3)), image_width=640, image_height=480),
            "distortion_coefficients: expected",
        ),
        (dict(camera_matrix=K, image_height=480), "image_width: missing"),
        (dict(camera_matrix=K, image_width=-640, image_height=480), "image_width: must be a positive"),
    ],
)
def test_bad_files_name_file_and_field(tmp_path: Path, nodes, field):
    path = _write(tmp_path / "bad.yaml", **nodes)
    with pytest.raises(CalibrationError) as ei:
        load_opencv_calibration(path)
    msg = str(ei.value)
    assert str(path) in msg and field in msg and "\n" not in msg


def test_missing_and_garbage_files(tmp_path: Path):
    with pytest.raises(CalibrationError, match="not found"):
        load_opencv_calibration(tmp_path / "nope.yaml")
    junk = tmp_path / "junk.yaml"
    junk.write_bytes(b"\x00\xff not yaml at all {{{")
    with pytest.raises(CalibrationError, match="junk.yaml"):
        load_opencv_calibration(junk)


def test_camera_table_variants(tmp_path: Path):
    t = Table({"width_px": 320, "height_px": 240, "hfov_deg": 70.0}, "cfg.toml", "camera.")
    assert parse_camera_table(t, tmp_path).width_px == 320
    t = Table(
        {"width_px": 320, "height_px": 240, "fx_px": -3.0, "fy_px": 1.0, "cx_px": 1, "cy_px": 1}, "cfg.toml", "camera."
    )
    with pytest.raises(ConfigError, match="cfg.toml: camera.fx_px"):
        parse_camera_table(t, tmp_path)
    save_opencv_calibration(tmp_path / "c.yaml", CameraIntrinsics.from_fov(640, 480, 80.0))
    t = Table({"calibration_file": "c.yaml"}, "cfg.toml", "camera.")
    assert parse_camera_table(t, tmp_path).width_px == 640


FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "calibration"


def test_ros_camera_calibration_ost_yaml_loads():
    cam = load_opencv_calibration(FIXTURES / "ost.yaml")
    assert cam == CameraIntrinsics(640, 480, 512.3, 511.9, 318.7, 242.1, (-0.291, 0.0912, 0.00042, -0.00031, -0.0127))


def test_kalibr_camchain_loads_pinhole_radtan_and_refuses_equidistant(tmp_path: Path):
    from companion.io.calibration import load_calibration

    cam = load_calibration(FIXTURES / "camchain.yaml")
    assert cam == CameraIntrinsics(752, 480, 458.654, 457.296, 367.215, 248.375, (-0.2847, 0.0794, 0.00019, 1.83e-05))
    with pytest.raises(CalibrationError, match="cam1.distortion_model: 'equidistant' is not supported") as ei:
        load_calibration(FIXTURES / "camchain.yaml", "cam1")
    assert "\n" not in str(ei.value)
    with pytest.raises(CalibrationError, match="cam2: missing"):
        load_calibration(FIXTURES / "camchain.yaml", "cam2")
    t = Table({"calibration_file": str(FIXTURES / "camchain.yaml")}, "cfg.toml", "camera.")
    assert parse_camera_table(t, tmp_path) == cam


@pytest.mark.parametrize(
    "text,field",
    [
        # The reported case: a matrix saying rows: 2 while holding 9 values (was a 23-line cv2.error traceback).
        ("camera_matrix: !!opencv-matrix\n   rows: 2\n   cols: 3\n   dt: d\n"
         "   data: [ 1., 0., 1., 0., 1., 1., 0., 0., 1. ]",
         "camera_matrix: rows 2 x cols 3 = 6 values, but data holds 9"),
        ("camera_matrix:\n  rows: 3\n  cols: 3\n  data: [1.0, 0.0, 1.0]", "holds 3"),
        ("camera_matrix:\n  rows: 300000\n  cols: 300000\n  data: [1.0]", "holds 1"),  # no 720 GB allocation
        ("camera_matrix: hello", "camera_matrix: expected a matrix"),
        ("camera_matrix:\n  cols: 3\n  data: [1.0]", "camera_matrix.rows: missing"),
        ("camera_matrix:\n  rows: 3\n  cols: 3\n  data: [1, x, 3, 4, 5, 6, 7, 8, 9]", "item 1 is not a number"),
        ("camera_matrix:\n  rows: 3\n  cols: 3\n  data: [320, 0, 320, 0, 320, 240, 0, 0, 1]\n"
         "distortion_model: equidistant", "distortion_model: 'equidistant' is not supported"),
        ("camera_matrix:\n  rows: 3\n  cols: 3\n  data: [320, 0, 320, 0, 320, 240, 0, 0, 1]\n"
         "distortion_coefficients: [1, 2]", "distortion_coefficients: expected 1xN"),
    ],
)
def test_malformed_matrices_are_one_line_errors(tmp_path: Path, text: str, field: str):
    path = tmp_path / "cam.yaml"
    path.write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n" + text + "\n")
    with pytest.raises(CalibrationError) as ei:
        load_opencv_calibration(path)
    msg = str(ei.value)
    assert str(path) in msg and field in msg and "\n" not in msg, msg
