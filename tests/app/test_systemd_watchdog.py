"""``companion run`` under systemd's ``Type=notify``: the real app against the mock autopilot over loopback UDP,
NOTIFY_SOCKET a real unix datagram socket. READY=1 once it runs, WATCHDOG=1 while its publish loop lives, none
while that loop stalls (though the rest of the app runs on), again when it recovers, STOPPING=1 at the end; and
its log: "autopilot link up" and the health change it causes at INFO, the change logged once."""

from __future__ import annotations

import asyncio
import logging
import socket
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from companion.app.runner import CompanionApp
from companion.io.config import load_config
from sitl.companion_config import write_companion_config
from sitl.mock_autopilot import MockAutopilot, MockAutopilotConfig, circle_state, free_udp_port
from sitl.scenario import load_scenario

pytestmark = pytest.mark.slow

STATE_FN = circle_state((5.0, -3.0, -30.0), radius_m=15.0, period_s=40.0, t0_usec=0)


class Inbox:
    """The NOTIFY_SOCKET end: collects every datagram on a thread."""

    def __init__(self, path: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.05)
        self.messages: list[str] = []
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._rx, daemon=True)
        self._thread.start()

    def _rx(self) -> None:
        while not self._done.is_set():
            try:
                data = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            with self._lock:
                self.messages.append(data)

    def count(self, prefix: str) -> int:
        with self._lock:
            return sum(m.startswith(prefix) for m in self.messages)

    def wait_for(self, prefix: str, n: int = 1, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.count(prefix) < n:
            assert time.monotonic() < deadline, f"no {n} x {prefix!r} within {timeout_s} s: {self.messages[-5:]}"
            time.sleep(0.02)

    def close(self) -> None:
        self._done.set()
        self._thread.join()
        self.sock.close()


def test_ready_and_watchdog_only_while_the_publish_loop_lives(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO)
    inbox = Inbox(str(tmp_path / "notify.sock"))
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify.sock"))
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # WatchdogSec=0.2: a ping every 0.1 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    mock = MockAutopilot(STATE_FN, MockAutopilotConfig(port=free_udp_port()))
    cfg_path = write_companion_config(
        tmp_path / "companion.toml",
        load_scenario("onshore_default"),
        mavlink_url=f"udpin://127.0.0.1:{mock.config.port}",
        camera_url=f"tcp://127.0.0.1:{free_udp_port()}",  # no camera: the publish loop runs without frames
        perception_mode="oracle",
        log_path=None,
    )
    app = CompanionApp(load_config(cfg_path))
    stall, stalled = threading.Event(), threading.Event()
    after_health = app._after_health

    async def maybe_stall(status: Any) -> None:  # the publish loop hangs here; every other task runs on
        while stall.is_set():
            stalled.set()
            await asyncio.sleep(0.02)
        await after_health(status)

    app._after_health = maybe_stall  # type: ignore[method-assign]
    loop = asyncio.new_event_loop()
    result: list[Any] = []
    runner = threading.Thread(target=lambda: result.append(loop.run_until_complete(app.run())))
    with mock:
        runner.start()
        try:
            inbox.wait_for("READY=1")
            inbox.wait_for("WATCHDOG=1", 5)
            stall.set()
            assert stalled.wait(10.0)
            before, t_before = inbox.count("WATCHDOG=1"), app.buffer.latest_time_usec()
            time.sleep(1.0)  # five watchdog intervals
            assert inbox.count("WATCHDOG=1") == before  # the loop is stalled: no ping, systemd would restart us
            assert (app.buffer.latest_time_usec() or 0) > (t_before or 0)  # while telemetry still arrives
            stall.clear()
            inbox.wait_for("WATCHDOG=1", before + 3)
        finally:
            stall.clear()
            loop.call_soon_threadsafe(app.stop)
            runner.join(30.0)
            loop.close()
            inbox.close()
    assert result, "the app did not stop"
    assert inbox.count("READY=1") == 1 and inbox.count("STOPPING=1") == 1
    assert any(m.startswith("STATUS=WAITING_FOR_TURBINE") for m in inbox.messages)  # health in systemctl status
    # the app's normal events are INFO, and each health change is logged once
    link_up = [r for r in caplog.records if r.getMessage() == "autopilot link up"]
    assert link_up and all(r.levelno == logging.INFO for r in link_up)
    # every health event goes out once as STATUS= (above) and is logged once, by one logger, at its level
    events = [m for m in inbox.messages if m.startswith("STATUS=") and m.split("=", 1)[1].split(":")[0] in
              ("WAITING_FOR_AUTOPILOT", "WAITING_FOR_TURBINE", "TRACKING", "DEGRADED", "LOST")]
    logged = [r for r in caplog.records if "WAITING_FOR_TURBINE" in r.getMessage()]
    assert events and len(logged) == len(events), ([m for m in events], [r.getMessage() for r in logged])
    assert all(r.name == "companion.app.runner" and r.levelno == logging.INFO for r in logged)
    # the start-up change once, though the first EKF origin re-creates the estimator (it once said it twice)
    startup = [r for r in logged if "WAITING_FOR_AUTOPILOT -> WAITING_FOR_TURBINE" in r.getMessage()]
    assert len(startup) == 1, [r.getMessage() for r in logged]
    assert any("turbine placed about it" in r.getMessage() for r in caplog.records)  # the origin was applied
