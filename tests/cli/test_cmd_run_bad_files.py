"""`companion run --config ...` as a user runs it (a subprocess of the installed entry point) on bad files:
one line on stderr naming the file and what is wrong, exit 1, never a traceback, and never a warning printed
before it. The link is never reached: every case fails while the files are loaded."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SITL_TOML = (ROOT / "deploy" / "companion.sitl.toml").read_text()
INTRINSICS = ("width_px = 640\nheight_px = 480\nfx_px = 320.00000000000006\nfy_px = 320.00000000000006\n"
              "cx_px = 319.5\ncy_px = 239.5\ndist = [0.0, 0.0, 0.0, 0.0, 0.0]\n")
ROWS2 = (b"%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n   rows: 2\n"
         b"   cols: 3\n   dt: d\n   data: [ 320., 0., 319.5, 0., 320., 239.5, 0., 0., 1. ]\n")
RANDOM = bytes(range(256)) * 4


class _Evil:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, ("touch pwned",))


def _case(tmp: Path, name: str) -> tuple[Path, list[str]]:
    """Write case ``name``; return the config and the words its error line must hold."""
    cfg = tmp / "companion.toml"
    assert INTRINSICS in SITL_TOML
    if name == "config_random_bytes":
        cfg.write_bytes(RANDOM)
        return cfg, [str(cfg), "not UTF-8"]
    if name == "calibration_rows_2_holding_9":
        (tmp / "cam.yaml").write_bytes(ROWS2)
        cfg.write_text(SITL_TOML.replace(INTRINSICS, 'calibration_file = "cam.yaml"\n'))
        return cfg, [str(tmp / "cam.yaml"), "camera_matrix", "rows 2", "holds 9"]
    if name == "turbine_random_bytes":
        (tmp / "turbine.toml").write_bytes(RANDOM)
        cfg.write_text(SITL_TOML[: SITL_TOML.index("[turbine]")] + '[turbine]\nfile = "turbine.toml"\n')
        return cfg, [str(tmp / "turbine.toml"), "not UTF-8"]
    if name == "model_malicious_pickle":
        (tmp / "evil.pt").write_bytes(pickle.dumps({"format": _Evil()}))
        cfg.write_text(SITL_TOML.replace('mode = "cnn"', 'mode = "cnn"\nmodel = "evil.pt"'))
        return cfg, [str(tmp / "evil.pt"), "not loaded", "could execute code"]
    if name == "log_dir_is_a_file":
        (tmp / "logs").write_text("")
        return cfg if cfg.write_text(SITL_TOML) else cfg, ["log.dir", "not a folder"]
    raise AssertionError(name)


CASES = ("config_random_bytes", "calibration_rows_2_holding_9", "turbine_random_bytes", "model_malicious_pickle",
         "log_dir_is_a_file")


Runs = dict[str, tuple["subprocess.Popen[str]", Path, list[str]]]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Runs]:
    """Every case's ``companion run`` started at once, each in a folder of its own (the five interpreters start
    side by side on the machine's cores instead of one after the other): name -> (process, folder, words)."""
    exe = Path(sys.executable).with_name("companion")
    out: Runs = {}
    for name in CASES:
        tmp = tmp_path_factory.mktemp(name)
        cfg, words = _case(tmp, name)
        proc = subprocess.Popen([str(exe), "run", "--config", str(cfg)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=tmp)
        out[name] = (proc, tmp, words)
    yield out
    for proc, _, _ in out.values():
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


@pytest.mark.parametrize("name", CASES)
def test_bad_file_gives_one_line_and_exit_1(runs: Runs, name: str) -> None:
    proc, tmp_path, words = runs[name]
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1, stderr
    assert stderr.count("\n") == 1 and stderr.startswith("companion run: error: "), stderr
    for w in words:
        assert w in stderr, stderr
    assert not (tmp_path / "pwned").exists()
