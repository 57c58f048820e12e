"""deploy/turbine-loc.service under systemd: Type=notify with a watchdog (the app's side: tests/app/
test_systemd_watchdog.py), hardening that still lets the app open cameras and serial ports, and what
``systemd-analyze`` says of it (skipped where systemd-analyze is not installed)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[2] / "deploy" / "turbine-loc.service"


def directives() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        s = line.strip()
        if s and not s.startswith(("#", "[")) and "=" in s:
            k, v = s.split("=", 1)
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_notify_with_a_watchdog() -> None:
    d = directives()
    assert d["Type"] == ["notify"] and d["NotifyAccess"] == ["main"]
    watchdog_s = float(d["WatchdogSec"][0])
    assert 2.0 <= watchdog_s <= 60.0  # the app pings at half of it from a 30 Hz loop
    assert float(d["TimeoutStartSec"][0]) > 20.0  # imports, the model, [connection] connect_timeout_s (10 s)
    assert d["Restart"] == ["on-failure"]  # which includes a watchdog timeout


def test_hardening_keeps_cameras_and_serial_ports() -> None:
    d = directives()
    assert set(d["SupplementaryGroups"][0].split()) >= {"dialout", "video"}
    assert d.get("PrivateDevices", ["no"]) == ["no"] and d.get("PrivateUsers", ["no"]) == ["no"]
    allowed = {v.split()[0] for v in d.get("DeviceAllow", [])}
    if d.get("DevicePolicy", ["auto"]) != ["auto"]:
        assert {"char-video4linux", "char-ttyS", "char-ttyUSB", "char-ttyACM", "char-ttyAMA", "char-ttyTHS"} <= allowed
    families = set(d["RestrictAddressFamilies"][0].split())
    assert {"AF_UNIX", "AF_INET"} <= families  # NOTIFY_SOCKET and the MAVLink/camera sockets
    assert "MemoryDenyWriteExecute" not in d  # JIT code in torch's oneDNN and libffi need W+X pages


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_is_clean_and_exposure_stays_low(tmp_path: Path) -> None:
    exe = tmp_path / "companion"  # verify wants ExecStart's program to exist
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    text = re.sub(r"^ExecStart=\S+/companion ", f"ExecStart={exe} ", UNIT.read_text(), flags=re.M)
    unit = tmp_path / "turbine-loc.service"
    unit.write_text(text)
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", "--no-pager", str(unit)],
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout + r.stderr)
    assert m, r.stdout[-500:] + r.stderr[-500:]
    # 1.6 with the directives of this unit (systemd 252); the findings left are explained in COMPANION_COMPUTER.md
    assert float(m.group(1)) <= 2.0
