from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from companion.perception.checkpoint import load_checkpoint

#: What a C++ std::terminate in a torch.distributed worker prints (gloo's teardown race).
_GLOO_TEARDOWN_ABORT = "terminate called without an active exception"


@pytest.mark.slow
def test_torchrun_two_cpu_processes(tiny_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "companion.cli.main",
        "train",
        "--data",
        str(tiny_dataset),
        "--out",
        str(out),
        "--epochs",
        "2",
        "--batch-size",
        "2",
        "--crop",
        "32",
        "32",
        "--workers",
        "0",
        "--threads",
        "1",
        "--widths",
        "8",
        "12",
        "16",
        "--depths",
        "1",
        "1",
        "1",
        "--no-progress",
        "--size",
        "64",
        "48",
    ]
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    if r.returncode != 0 and _GLOO_TEARDOWN_ABORT in r.stderr:
        # Seen once in ~25 runs on a loaded 2-core machine: a rank aborts inside PyTorch's gloo teardown
        # (std::terminate, no Python traceback) after training. Not our code; one fresh try, then it counts.
        shutil.rmtree(out, ignore_errors=True)
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    ck = load_checkpoint(out / "last.pt")
    assert ck.metadata["metrics"]["epochs"] == 2
    assert ck.metadata["world_size"] == 2
