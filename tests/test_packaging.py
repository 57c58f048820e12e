"""``pip install .`` without ``-e``: a wheel built from this tree, installed into a fresh venv, run from outside the
checkout. The venv gets its dependencies from this project's venv through a ``.pth`` (nothing is downloaded), but
imports turbine-loc from its own site-packages, the model included (package data). A second pass hides the
packages only the extras install (matplotlib, evo, the test tools) and checks that ``companion run``'s import path
and the shipped model load without them, and that a command needing one names the extra in one line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
#: what the extras add (pyproject.toml's optional-dependencies), as import names
EXTRAS_ONLY = ("matplotlib", "evo", "pytest", "hypothesis", "mypy", "ruff")

BLOCKER = '''
import os, sys
class _Block:
    """Simulates the onboard install: the extras' packages are not there."""
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {names!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None
if os.environ.get("TURBINE_LOC_ONBOARD_TEST") == "1":
    sys.meta_path.insert(0, _Block())
'''


def _env(venv: Path, onboard: bool) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "NOTIFY_SOCKET")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["TURBINE_LOC_ONBOARD_TEST"] = "1" if onboard else "0"
    return env


class Started:
    """A command of the installed package, started now; :meth:`result` waits for it (what ``subprocess.run`` returns).
    The tests' commands are independent: started together, the interpreters share the machine's cores."""

    def __init__(self, venv: Path, cwd: Path, *args: str, onboard: bool = False, timeout_s: float = 120) -> None:
        self.timeout_s = timeout_s
        self.proc = subprocess.Popen([str(venv / "bin" / args[0]), *args[1:]], cwd=cwd, env=_env(venv, onboard),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def result(self) -> subprocess.CompletedProcess[str]:
        try:
            out, err = self.proc.communicate(timeout=self.timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
            raise
        return subprocess.CompletedProcess(self.proc.args, self.proc.returncode, out, err)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(venv, a working directory outside the checkout) with the wheel installed."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # a copy: building in the shared checkout would leave build/ and *.egg-info behind
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    for pkg in ("companion", "sitl"):
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check"]
    subprocess.run([*pip, "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index", "-w", str(tmp / "dist"),
                    str(src)], check=True, timeout=300)
    (wheel,) = (tmp / "dist").glob("turbine_loc-*.whl")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    site = Path(subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()"
                                "['purelib'])"], check=True, capture_output=True, text=True).stdout.strip())
    # The dependencies: this venv's site-packages as plain path entries (its .pth files, the editable install's
    # finder among them, are not processed from there), after the fresh venv's own site-packages.
    deps = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    (site / "_turbine_loc_test_deps.pth").write_text("\n".join(deps) + "\nimport _turbine_loc_onboard\n")
    (site / "_turbine_loc_onboard.py").write_text(BLOCKER.format(names=set(EXTRAS_ONLY)))
    subprocess.run([*pip, "--python", str(venv / "bin" / "python"), "install", "-q", "--no-deps", "--no-index",
                    str(wheel)], check=True, timeout=300)
    work = tmp / "elsewhere"
    work.mkdir()
    return venv, work


@pytest.fixture(scope="module")
def started(installed: tuple[Path, Path]) -> Iterator[dict[str, Started]]:
    """Every command both tests run, started at once in the installed venv (outside the checkout)."""
    venv, work = installed
    where = ("import companion, sitl; from companion.perception import SHIPPED_MODEL as m; "
             "print(companion.__file__, sitl.__file__, m, m.is_file(), companion.__version__)")
    cmds = {
        "version": Started(venv, work, "companion", "--version"),
        "run_help": Started(venv, work, "companion", "run", "--help"),
        "where": Started(venv, work, "python", "-c", where),
        # a short offline flight with the packaged model (cnn perception: the model really runs)
        "fly": Started(venv, work, "sitl", "fly", "--offline", "--duration", "2", "--no-record", "--json", "--out",
                       "fly", timeout_s=300),
        "requires": Started(venv, work, "python", "-c",
                            "import importlib.metadata as m; print('\\n'.join(m.requires('turbine-loc')))"),
        "license": Started(venv, work, "python", "-c", "import importlib.metadata as m; "
                           "print(m.metadata('turbine-loc')['License-Expression'])"),
        "onboard": Started(venv, work, "python", "-c", ONBOARD_CODE, onboard=True),
        "matplotlib": Started(venv, work, "python", "-c", "import matplotlib", onboard=True),
        "report": Started(venv, work, "companion", "report", "session.mcap", "--out", "report", onboard=True),
    }
    yield cmds
    for c in cmds.values():
        if c.proc.poll() is None:
            c.proc.kill()
        c.proc.communicate()


#: companion run's import path and the default backend on the shipped model, with the extras hidden
ONBOARD_CODE = (
    "import companion.cli.cmd_run, companion.app.runner, companion.app.replay, companion.io.mcap_log\n"
    "from companion.perception import SHIPPED_MODEL\n"
    "from companion.perception.inference import Backend, SkeletonNet\n"
    "import numpy as np\n"
    "net = SkeletonNet(SHIPPED_MODEL, Backend.ONNX, threads=1)\n"
    "w, h = net.input_size\n"
    "out = net.infer(np.zeros((480, 640, 3), np.uint8), np.zeros((7, h, w), np.float32))\n"
    "import sys\n"
    "assert not any(m.split('.')[0] in ('matplotlib', 'evo') for m in sys.modules)\n"
    "print(out.shape)\n"
)


def test_the_installed_package_runs_from_outside_the_checkout_with_its_own_model(
        installed: tuple[Path, Path], started: dict[str, Started]) -> None:
    venv, work = installed
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    r = started["version"].result()
    assert r.returncode == 0 and r.stdout.strip() == f"companion (turbine-loc) {version}", r
    r = started["run_help"].result()
    assert r.returncode == 0 and "--config" in r.stdout, r.stderr
    r = started["where"].result()
    comp, sitl_file, model, exists, ver = r.stdout.split()
    for f in (comp, sitl_file, model):
        assert Path(f).is_relative_to(venv) and not Path(f).is_relative_to(ROOT), f  # the wheel's, not the checkout's
    assert exists == "True" and ver == version
    # a short offline flight with the packaged model (cnn perception: the model really runs)
    r = started["fly"].result()
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout[: r.stdout.rindex("}") + 1])
    assert report["perception"] == "cnn" and report["keyframes"] > 0
    cfg = tomllib.loads((work / "fly" / "companion.toml").read_text())
    assert Path(cfg["perception"]["model"]) == Path(model)


def test_the_onboard_install_needs_no_extra(started: dict[str, Started]) -> None:
    # the wheel's own metadata: the extras' packages only under their extra
    reqs = started["requires"].result().stdout.splitlines()
    for name in ("matplotlib", "evo", "pytest"):
        assert all("extra ==" in q for q in reqs if q.lower().startswith(name)), reqs
    assert started["license"].result().stdout.strip() == "MIT"
    # companion run's import path and the default backend on the shipped model, with the extras hidden
    r = started["onboard"].result()
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().startswith("(7,")
    r = started["matplotlib"].result()
    assert r.returncode != 0  # the extras really are hidden in this pass
    r = started["report"].result()
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1 and "turbine-loc[report]" in lines[0], r.stderr
