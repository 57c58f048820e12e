"""`companion calibrate` on chessboard photos rendered here with known intrinsics (OpenCV warpPerspective of a
board seen from 14 poses): it recovers fx, fy, cx, cy within 1 %, writes a file the app loads, and refuses too
few views, a poor fit (the wrong pattern size) and an existing file, each in one line."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.cli.main import main as companion_main
from companion.core.camera import CameraIntrinsics
from companion.io.calibration import load_calibration

TRUE = CameraIntrinsics(640, 480, 520.0, 515.0, 322.0, 236.0, (0.0,) * 5)
COLS, ROWS, SQUARE_M = 9, 6, 0.03  # inner corners: a 10x7-square board
PX_PER_M = 2000  # board texture resolution


def _board_texture() -> np.ndarray:
    sq = int(SQUARE_M * PX_PER_M)
    margin = sq
    h, w = (ROWS + 1) * sq + 2 * margin, (COLS + 1) * sq + 2 * margin
    img = np.full((h, w), 255, np.uint8)
    for r in range(ROWS + 1):
        for c in range(COLS + 1):
            if (r + c) % 2 == 0:
                y, x = margin + r * sq, margin + c * sq
                img[y:y + sq, x:x + sq] = 0
    return img


def _render(folder: Path, n: int = 14, seed: int = 3) -> None:
    """Board poses spread over the image and tilted up to ~35 deg; the board's first inner corner is at board (0, 0)."""
    rng = np.random.default_rng(seed)
    tex = _board_texture()
    sq = SQUARE_M * PX_PER_M
    # texture pixel -> board metres (inner corner (0,0) sits at one square + margin from the texture's corner)
    S = np.array([[1 / PX_PER_M, 0, -2 * sq / PX_PER_M], [0, 1 / PX_PER_M, -2 * sq / PX_PER_M], [0, 0, 1]])
    folder.mkdir(parents=True, exist_ok=True)
    centre = np.array([(COLS - 1) * SQUARE_M / 2, (ROWS - 1) * SQUARE_M / 2, 0.0])
    for i in range(n):
        rvec = rng.uniform(-0.6, 0.6, 3) * np.array([1.0, 1.0, 0.5])
        R, _ = cv2.Rodrigues(rvec)
        depth = rng.uniform(0.45, 0.7)
        offset = rng.uniform(-1, 1, 2) * np.array([0.2, 0.13]) * depth / 0.55
        t = np.array([offset[0], offset[1], depth]) - R @ centre
        H = TRUE.K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
        img = cv2.warpPerspective(tex, H, (TRUE.width_px, TRUE.height_px), flags=cv2.INTER_AREA,
                                  borderValue=(128,))
        cv2.imwrite(str(folder / f"shot_{i:02d}.png"), img)


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("calib") / "shots"
    _render(folder)
    return folder


def test_recovers_known_intrinsics_and_writes_a_file_the_app_reads(shots: Path, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "camera.yaml"
    assert companion_main(["calibrate", str(shots), "--out", str(out), "--min-views", "8"]) == 0
    text = capsys.readouterr().out
    assert "RMS reprojection error" in text and f"wrote {out}" in text
    cam = load_calibration(out)
    assert (cam.width_px, cam.height_px) == (640, 480)
    for got, want in ((cam.fx_px, TRUE.fx_px), (cam.fy_px, TRUE.fy_px), (cam.cx_px, TRUE.cx_px),
                      (cam.cy_px, TRUE.cy_px)):
        assert abs(got - want) / want < 0.01, (got, want)
    print(f"\ncalibrate: fx {cam.fx_px:.2f} fy {cam.fy_px:.2f} cx {cam.cx_px:.2f} cy {cam.cy_px:.2f} "
          f"(true 520 515 322 236)")
    # an existing file is not replaced
    assert companion_main(["calibrate", str(shots), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists" in err and "--force" in err


def test_refuses_poor_calibrations_in_one_line(shots: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "camera.yaml"
    cases = [
        (["--min-views", "20"], "fewer than 20"),  # 14 photos only
        (["--min-views", "8", "--max-rms-px", "0.01"], "exceeds 0.01 px: refused"),
        (["--pattern", "5x4", "--min-views", "8"], "board was found in 0 of 14 photos"),
    ]
    for extra, words in cases:
        assert companion_main(["calibrate", str(shots), "--out", str(out), *extra]) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err and "Traceback" not in err, err
        assert not out.exists()
    assert companion_main(["calibrate", str(tmp_path / "nowhere"), "--out", str(out)]) == 1
    assert "not a folder" in capsys.readouterr().err
