"""`companion log-recover` on real MCAP files: it never replaces an existing file without --force, and
recovering nothing is an error (one line, exit 1), leaving no file behind."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.cli.main import main as companion_main
from companion.core.frames import Pose
from companion.io import log_schema as ls
from companion.io.mcap_log import RecorderConfig, SessionRecorder
from companion.io.mcap_read import read_session

T0 = 5_000_000


def _write_session(path: Path, n: int = 90) -> None:
    with SessionRecorder(path, RecorderConfig(fsync=False)) as rec:
        rec.add_metadata("config", {"k": "v"})
        for k in range(n):
            rec.log_pose(ls.TOPIC_POSE_TELEMETRY, T0 + round(k * 1e6 / 30), Pose(np.eye(3), [0.1 * k, 2.0, -30.0]))


def _one_line_error(capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in err, err
    return err


def test_an_existing_output_is_not_replaced_without_force(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    complete, other = tmp_path / "complete.mcap", tmp_path / "other.mcap"
    _write_session(complete, 300)
    _write_session(other, 30)
    before = complete.read_bytes()
    # The reported case: recovering another (here: shorter) session onto an existing complete one.
    assert companion_main(["log-recover", str(other), "--out", str(complete)]) == 1
    _one_line_error(capsys, str(complete), "exists", "--force")
    assert complete.read_bytes() == before
    assert not (tmp_path / "complete.mcap.partial").exists()
    # The default output name is protected the same way.
    default = tmp_path / "other.recovered.mcap"
    default.write_bytes(b"keep me")
    assert companion_main(["log-recover", str(other)]) == 1
    _one_line_error(capsys, str(default))
    assert default.read_bytes() == b"keep me"
    # --force replaces it.
    assert companion_main(["log-recover", str(other), "--force"]) == 0
    assert "-> " + str(default) in capsys.readouterr().out
    assert read_session(default).message_counts[ls.TOPIC_POSE_TELEMETRY] == 30
    # Never onto the input itself, even with --force.
    assert companion_main(["log-recover", str(complete), "--out", str(complete), "--force"]) == 1
    _one_line_error(capsys, "differ from the input")
    assert complete.read_bytes() == before


def test_nothing_recovered_is_an_error_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "s.mcap"
    _write_session(src, 300)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[:200])  # the header and a little: no message survives
    out = tmp_path / "fixed.mcap"
    assert companion_main(["log-recover", str(cut), "--out", str(out)]) == 1
    _one_line_error(capsys, str(cut), "0 messages")
    assert not out.exists() and not (tmp_path / "fixed.mcap.partial").exists()
    # An existing output stays as it was when --force recovers nothing.
    out.write_bytes(b"keep me")
    assert companion_main(["log-recover", str(cut), "--out", str(out), "--force"]) == 1
    _one_line_error(capsys, "0 messages")
    assert out.read_bytes() == b"keep me"
