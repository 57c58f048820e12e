"""The command line's logging: ``companion run`` shows its normal events (INFO) by default, other commands only
warnings; ``--log-format journald`` (or stderr being the journal, JOURNAL_STREAM) writes ``<priority>logger:
message`` lines without a time stamp, which journald ranks and stamps itself; ``--version``."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from companion.cli._dispatch import configure_logging

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def _restore_root_logger():  # type: ignore[no-untyped-def]
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    yield
    for h in [h for h in root.handlers if h not in handlers]:
        root.removeHandler(h)
    root.setLevel(level)


def emit_all(name: str = "companion.app.runner") -> None:
    log = logging.getLogger(name)
    log.debug("debug detail")
    log.info("autopilot link up")
    log.warning("autopilot link lost")
    log.error("estimates stopped")


def test_journald_format_has_priorities_and_no_time_stamp(capsys: pytest.CaptureFixture[str]) -> None:
    configure_logging(0, "journald", logging.INFO)  # companion run's level
    emit_all()
    lines = capsys.readouterr().err.splitlines()
    assert lines == [
        "<6>companion.app.runner: autopilot link up",
        "<4>companion.app.runner: autopilot link lost",
        "<3>companion.app.runner: estimates stopped",
    ]


def test_text_format_and_levels(capsys: pytest.CaptureFixture[str]) -> None:
    configure_logging(0, "text")  # a tool: warnings only
    emit_all()
    err = capsys.readouterr().err.splitlines()
    assert [line.split(" ", 2)[2] for line in err] == ["W companion.app.runner: autopilot link lost",
                                                       "E companion.app.runner: estimates stopped"]
    configure_logging(1, "text", logging.INFO)  # companion run -v: debug; one handler, not two
    emit_all()
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 4 and err[0].endswith("D companion.app.runner: debug detail")


def run_cli(args: list[str], stderr_path: Path, env_extra: dict[str, str]) -> str:
    """``companion ARGS`` with stderr to a file; ``run`` only logs one INFO line (the CLI's logging is under test,
    not the app)."""
    env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"} | env_extra
    code = ("import logging, sys\n"
            "import companion.cli.cmd_run as cmd\n"
            "cmd.run = lambda a: logging.getLogger('companion.app.runner').info('autopilot link up') or 0\n"
            "from companion.cli.main import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    with stderr_path.open("w") as err:
        subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, env=env, stderr=err,
                       stdout=subprocess.DEVNULL, check=True, timeout=60)
    return stderr_path.read_text()


def test_auto_format_is_journald_only_when_stderr_is_the_journal_stream(tmp_path: Path) -> None:
    err = tmp_path / "stderr.txt"
    err.touch()
    st = os.stat(err)
    out = run_cli(["run", "--config", "x.toml"], err, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
    assert out.splitlines() == ["<6>companion.app.runner: autopilot link up"]
    # JOURNAL_STREAM inherited by a child whose stderr went elsewhere (systemd.exec(5)): text
    out = run_cli(["run", "--config", "x.toml"], err, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"})
    assert out.rstrip().endswith("I companion.app.runner: autopilot link up") and not out.startswith("<")
    out = run_cli(["--log-format", "journald", "run", "--config", "x.toml"], err, {})
    assert out.splitlines() == ["<6>companion.app.runner: autopilot link up"]


def test_version() -> None:
    from importlib.metadata import version

    r = subprocess.run([sys.executable, "-m", "companion.cli.main", "--version"], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"companion (turbine-loc) {version('turbine-loc')}"
