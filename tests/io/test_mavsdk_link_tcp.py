"""The link over real loopback TCP against the mock autopilot: the gate owns TCP connections too, so our
HEARTBEAT's ``system_status`` says ACTIVE or STANDBY as the app is (issue 20: MAVSDK's own TCP connection sent
MAV_STATE_UNINIT, as it does everywhere).

The mock autopilot speaks UDP only (as PX4 SITL's MAVLink instances do); ArduPilot SITL and mavlink-router offer
TCP. A bridge stands in for them: a TCP end on one side (a server for ``tcpout``, a client for ``tcpin``) and the
mock's UDP on the other, bytes passed on as they are (the mock's pymavlink parser and ours both parse a stream)."""

from __future__ import annotations

import asyncio
import contextlib
import select
import socket
import threading
import time
from collections.abc import Iterator

import pytest

from companion.io.mavsdk_link import LinkConfig, MavsdkLink
from sitl.mock_autopilot import MockAutopilot, MockAutopilotConfig, circle_state, free_udp_port

STATE_FN = circle_state((5.0, -3.0, -30.0), radius_m=15.0, period_s=40.0, t0_usec=0)
OURS = (1, 195)  # MAVSDK's companion-computer component on the autopilot's system


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class TcpUdpBridge:
    """TCP on one side, the mock's UDP on the other. ``serve=True``: listen on ``tcp_port`` (the app's ``tcpout``
    connects); else connect to it (the app's ``tcpin`` listens), retrying until it is up."""

    def __init__(self, udp_port: int, tcp_port: int, serve: bool) -> None:
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", udp_port))  # where the mock sends (its "companion" address)
        self.tcp_port, self.serve = tcp_port, serve
        self.listener: socket.socket | None = None
        if serve:
            self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind(("127.0.0.1", tcp_port))
            self.listener.listen(1)
        self.mock_addr: tuple[str, int] | None = None
        self.tcp_bytes_in = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _tcp(self) -> socket.socket | None:
        if self.listener is not None:
            if not select.select([self.listener], [], [], 0.05)[0]:
                return None
            return self.listener.accept()[0]
        try:
            return socket.create_connection(("127.0.0.1", self.tcp_port), timeout=0.5)
        except OSError:
            time.sleep(0.05)
            return None

    def _run(self) -> None:
        conn = None
        while conn is None and not self.stop.is_set():
            conn = self._tcp()
        if conn is None:
            return
        with conn:
            while not self.stop.is_set():
                ready, _, _ = select.select([conn, self.udp], [], [], 0.05)
                if self.udp in ready:
                    data, self.mock_addr = self.udp.recvfrom(65535)
                    with contextlib.suppress(OSError):
                        conn.sendall(data)
                if conn in ready:
                    try:
                        data = conn.recv(65535)
                    except ConnectionResetError:  # the app closed its end (the test is over): the bridge ends too
                        return
                    if not data:
                        return
                    self.tcp_bytes_in += len(data)
                    if self.mock_addr is not None:
                        self.udp.sendto(data, self.mock_addr)

    def __enter__(self) -> TcpUdpBridge:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(2.0)
        for s in (self.udp, self.listener):
            if s is not None:
                s.close()


@pytest.fixture
def mock() -> Iterator[MockAutopilot]:
    ap = MockAutopilot(STATE_FN, MockAutopilotConfig(port=free_udp_port()))
    with ap:
        yield ap
    assert ap.error is None


@pytest.mark.parametrize("scheme", ["tcpout", "tcpin"])
def test_our_heartbeat_reports_active_or_standby_over_tcp(mock: MockAutopilot, scheme: str) -> None:
    tcp_port = _free_tcp_port()

    async def main() -> tuple[list[int], int]:
        cfg = LinkConfig(url=f"{scheme}://127.0.0.1:{tcp_port}", connect_timeout_s=6.0, latency_usec=0,
                         set_rates_on_connect=False, timesync=False)
        async with MavsdkLink(cfg) as link:
            assert link.gate is not None and link.gate.stats.peer is not None  # the gate owns the connection
            seen = []
            for state in (4, 3):  # ACTIVE, STANDBY
                assert link.set_system_status(state)
                deadline = time.monotonic() + 4.0
                while mock.companion_status().get(OURS) != state and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)
                seen.append(mock.companion_status().get(OURS, -1))
            assert link.gate.stats.messages_in > 0 and link.gate.stats.autopilot_system_id == 1
            return seen, link.gate.stats.messages_out

    with TcpUdpBridge(mock.config.port, tcp_port, serve=scheme == "tcpout") as bridge:
        seen, sent = asyncio.run(asyncio.wait_for(main(), 30.0))
    assert seen == [4, 3], seen  # MAVSDK alone sent 0 (UNINIT) on TCP
    assert sent > 0 and bridge.tcp_bytes_in > 0


def test_tcpout_to_nobody_is_a_one_line_error() -> None:
    from companion.errors import LinkError

    async def main() -> None:
        cfg = LinkConfig(url=f"tcpout://127.0.0.1:{_free_tcp_port()}", connect_timeout_s=2.0, latency_usec=0,
                         set_rates_on_connect=False, timesync=False)
        async with MavsdkLink(cfg):
            pass

    with pytest.raises(LinkError, match="cannot open tcpout://127.0.0.1:") as exc:
        asyncio.run(asyncio.wait_for(main(), 30.0))
    assert "\n" not in str(exc.value)
