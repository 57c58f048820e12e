"""SystemdNotifier: real unix datagram sockets (a path and an abstract name), as systemd's NOTIFY_SOCKET is."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.io.sd_notify import SystemdNotifier


@pytest.fixture
def receiver(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(2.0)
    yield s, path
    s.close()


def received(s: socket.socket) -> list[str]:
    out = []
    s.setblocking(False)
    try:
        while True:
            out.append(s.recv(4096).decode())
    except BlockingIOError:
        pass
    s.settimeout(2.0)
    return out


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_ready_once_status_stopping_and_watchdog_at_half_the_interval(receiver: tuple[socket.socket, str]) -> None:
    s, path = receiver
    clock = Clock()
    n = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}, clock_s=clock)
    assert n.enabled and n.watchdog_interval_s == 1.0
    n.ready("up")
    n.ready("again")  # READY=1 goes out once
    assert received(s) == ["READY=1\nSTATUS=up"]
    for _ in range(5):  # many loop ticks within one interval: one ping
        n.watchdog()
        clock.t += 0.1
    assert received(s) == ["WATCHDOG=1"]
    clock.t += 0.6  # 1.1 s after the first ping
    n.watchdog()
    n.status("TRACKING: turbine found")
    n.stopping()
    assert received(s) == ["WATCHDOG=1", "STATUS=TRACKING: turbine found", "STOPPING=1"]
    n.close()


def test_abstract_socket_name() -> None:
    name = f"turbine-loc-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    try:
        SystemdNotifier({"NOTIFY_SOCKET": "@" + name}).ready()
        assert s.recv(4096) == b"READY=1"
    finally:
        s.close()


def test_without_notify_socket_nothing_is_sent_and_nothing_fails() -> None:
    n = SystemdNotifier({})
    assert not n.enabled and n.watchdog_interval_s is None
    assert n.notify("READY=1") is False
    n.ready()
    n.watchdog()
    n.stopping()
    assert not n.ready_sent


def test_watchdog_meant_for_another_process_is_off(receiver: tuple[socket.socket, str]) -> None:
    s, path = receiver
    n = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid() + 1)})
    assert n.watchdog_interval_s is None
    n.watchdog()
    assert received(s) == []


def test_a_missing_socket_is_reported_not_raised(tmp_path: Path) -> None:
    n = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert n.notify("READY=1") is False
    n.ready()
    assert not n.ready_sent
