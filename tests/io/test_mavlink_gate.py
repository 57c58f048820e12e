"""The MAVLink gate with real MAVSDK (``MavsdkLink``) over loopback UDP: estimates and STATUSTEXT reach the
autopilot only, a stranger who writes to our port hears nothing, a command from system 42 gets no answer, and
MAVLink 2 signing: the right key connects and signs every message, a wrong key connects to nothing."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.core.frames import GeodeticPoint
from companion.errors import ConfigError, LinkError
from companion.io.clock import monotonic_usec
from companion.io.mavlink_gate import GateConfig, binds_all_interfaces, gate_applies, read_signing_key
from companion.io.mavsdk_link import LinkConfig, MavsdkLink, StatusSeverity
from sitl.mock_autopilot import MockAutopilot, MockAutopilotConfig, circle_state, free_udp_port

STATE_FN = circle_state((5.0, -3.0, -30.0), radius_m=15.0, period_s=40.0, t0_usec=0)
KEY = bytes(range(32))
WRONG_KEY = bytes(range(1, 33))


class Peer:
    """A pymavlink endpoint on its own UDP socket: sends to ``dest`` every ``period_s`` what ``chatter`` builds,
    and records every message it receives (verifying signatures when it has a key)."""

    def __init__(self, dest: tuple[str, int] | None, sysid: int, compid: int, key: bytes | None = None,
                 bind_port: int = 0) -> None:
        """``dest`` None: answer whoever wrote last (PX4's "partner IP" on ``mavlink start -u``)."""
        from pymavlink.dialects.v20 import ardupilotmega as m

        self.m, self.dest = m, dest
        self.learn = dest is None
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", bind_port))
        self.sock.settimeout(0.02)
        self.mav = m.MAVLink(self, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if key is not None:
            from companion.io.mavlink_gate import signing_timestamp_now

            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp_now()
        self.rx: Counter[str] = Counter()
        self.heartbeat_status: dict[tuple[int, int], int] = {}  # the newest HEARTBEAT's system_status, by sender
        self.rx_bytes = 0
        self.signed = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def write(self, buf: bytes) -> None:
        if self.dest is not None:
            self.sock.sendto(buf, self.dest)

    def recv(self) -> bytes:
        data, src = self.sock.recvfrom(65535)
        if self.learn:
            self.dest = src
        return data

    def chatter(self, k: int) -> None:
        """What to send each tick; the default: a PX4 quadrotor's HEARTBEAT and an attitude."""
        m = self.m
        self.mav.send(self.mav.heartbeat_encode(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, m.MAV_STATE_STANDBY))
        self.mav.send(self.mav.attitude_quaternion_encode(k * 100, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def _run(self) -> None:
        k = 0
        next_tx = 0.0
        while not self.stop.is_set():
            if time.monotonic() >= next_tx:
                k += 1
                self.chatter(k)
                next_tx = time.monotonic() + 0.1
            try:
                data = self.recv()
            except (TimeoutError, OSError):
                continue
            self.rx_bytes += len(data)
            for msg in self.mav.parse_buffer(data) or []:
                self.rx[msg.get_type()] += 1
                if msg.get_type() == "HEARTBEAT":
                    self.heartbeat_status[(msg.get_srcSystem(), msg.get_srcComponent())] = msg.system_status
                self.signed += int(msg.get_type() != "BAD_DATA" and msg.get_signed())

    def __enter__(self) -> Peer:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(2.0)
        self.sock.close()


class Stranger(Peer):
    """System 42 (a GCS): a HEARTBEAT and MAV_CMD_REQUEST_MESSAGE(AUTOPILOT_VERSION) to us and to everyone."""

    def chatter(self, k: int) -> None:
        m = self.m
        self.mav.send(self.mav.heartbeat_encode(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        for target in ((1, 195), (0, 0)):
            self.mav.send(self.mav.command_long_encode(*target, m.MAV_CMD_REQUEST_MESSAGE, 0,
                                                       m.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))


async def _send_for(link: MavsdkLink, seconds: float) -> int:
    n = 0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        await link.send_vision_position_estimate(monotonic_usec(), [1.0, 2.0, -3.0], [0.0, 0.0, 0.1])
        n += 1
        if n % 30 == 1:
            await link.send_status_text(StatusSeverity.NOTICE, "TL test")
        await asyncio.sleep(1 / 30)
    return n


def _link(port: int, **kw: Any) -> LinkConfig:
    return LinkConfig(url=f"udpin://127.0.0.1:{port}", connect_timeout_s=6.0, latency_usec=0,
                      set_rates_on_connect=False, **kw)


@pytest.fixture
def mock() -> Iterator[MockAutopilot]:
    ap = MockAutopilot(STATE_FN, MockAutopilotConfig(port=free_udp_port(), home=GeodeticPoint(54.1, 7.6, 12.5)))
    with ap:
        yield ap
    assert ap.error is None


def test_a_stranger_on_our_port_hears_nothing_and_gets_no_answer(mock: MockAutopilot) -> None:
    port = mock.config.port

    async def main() -> tuple[int, Any]:
        async with MavsdkLink(_link(port)) as link:
            with Stranger(("127.0.0.1", port), 42, 190) as stranger:
                sent = await _send_for(link, 3.0)
                assert link.gate is not None
                return sent, (stranger, link.gate.stats)

    sent, (stranger, stats) = asyncio.run(asyncio.wait_for(main(), 30.0))
    assert sent >= 10
    got = len(mock.estimates())
    assert got >= sent - 2 and mock.status_texts()  # the autopilot gets everything
    assert stranger.rx_bytes == 0 and not stranger.rx  # the stranger: not one byte (no VPE, no ACK, no version)
    counts = mock.received_counts()
    assert "AUTOPILOT_VERSION" not in counts and "COMMAND_ACK" not in counts  # nobody's command was answered
    assert stats.peer == ("127.0.0.1", mock.local_port) and stats.autopilot_system_id == 1 and stats.locks == 1
    print(f"\ngate: {got}/{sent} estimates to the autopilot, {stranger.rx_bytes} bytes to the stranger; {stats}")


def test_messages_of_other_systems_from_the_autopilots_address_are_dropped() -> None:
    """A system 42 behind the autopilot's address (a GCS forwarded by PX4 or a router): never answered."""
    port = free_udp_port()

    class ForwardingAutopilot(Peer):
        def chatter(self, k: int) -> None:
            super().chatter(k)
            m, own = self.m, self.mav.srcSystem
            self.mav.srcSystem = 42
            self.mav.send(self.mav.command_long_encode(1, 195, m.MAV_CMD_REQUEST_MESSAGE, 0,
                                                       m.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
            self.mav.srcSystem = own

    async def main() -> Any:
        async with MavsdkLink(_link(port, timesync=False)) as link:
            n = await _send_for(link, 1.5)
            assert link.gate is not None
            await asyncio.sleep(0.2)
            return n, link.gate.stats

    with ForwardingAutopilot(("127.0.0.1", port), 1, 1) as ap:
        sent, stats = asyncio.run(asyncio.wait_for(main(), 30.0))
    assert ap.rx["VISION_POSITION_ESTIMATE"] >= sent - 1 > 0, (sent, ap.rx)
    assert ap.rx["AUTOPILOT_VERSION"] == 0 and ap.rx["COMMAND_ACK"] == 0
    assert stats.dropped_other_system >= 5


def test_signing_right_key_connects_and_signs_wrong_key_hears_nothing(tmp_path: Path) -> None:
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(KEY.hex() + "\n")
    gate = GateConfig(signing_key_file=key_file)

    async def connect_and_send(port: int) -> Any:
        async with MavsdkLink(_link(port, timesync=False, gate=gate)) as link:
            n = await _send_for(link, 1.0)
            assert link.gate is not None
            await asyncio.sleep(0.2)
            return n, link.gate.stats

    port = free_udp_port()
    with Peer(("127.0.0.1", port), 1, 1, key=KEY) as ap:
        sent, stats = asyncio.run(asyncio.wait_for(connect_and_send(port), 30.0))
    assert ap.rx["VISION_POSITION_ESTIMATE"] >= sent - 1 > 0 and ap.rx["BAD_DATA"] == 0, (sent, ap.rx, stats)
    assert ap.signed == sum(n for t, n in ap.rx.items() if t != "BAD_DATA")  # every message signed with our key
    assert stats.dropped_bad_signature == 0 and stats.messages_in > 0

    # The autopilot signs with another key: nothing of it is believed, so no autopilot is found, and what the app
    # sent (its HEARTBEATs) fails the autopilot's signature check.
    port = free_udp_port()
    with Peer(("127.0.0.1", port), 1, 1, key=WRONG_KEY) as ap, pytest.raises(LinkError, match="no autopilot"):
        asyncio.run(asyncio.wait_for(connect_and_send(port), 30.0))
    good = sum(n for t, n in ap.rx.items() if t != "BAD_DATA")
    assert good == 0

    # An unsigned autopilot is not believed either while signing is on.
    port = free_udp_port()
    with Peer(("127.0.0.1", port), 1, 1) as ap, pytest.raises(LinkError, match="no autopilot"):
        asyncio.run(asyncio.wait_for(connect_and_send(port), 30.0))


def test_signing_key_file_and_all_interfaces_checks(tmp_path: Path) -> None:
    bad = tmp_path / "k"
    for text, match in (("abc", "64 hex digits"), ("00" * 16, "32 bytes")):
        bad.write_text(text)
        with pytest.raises(ConfigError, match=match):
            read_signing_key(bad)
    with pytest.raises(ConfigError, match="not found"):
        read_signing_key(tmp_path / "missing")
    assert binds_all_interfaces("udpin://0.0.0.0:14540") and binds_all_interfaces("tcpin://:5760")
    assert not binds_all_interfaces("udpin://127.0.0.1:14540") and not binds_all_interfaces("udpout://10.0.0.2:14580")
    assert LinkConfig().url == "udpin://127.0.0.1:14540"


def test_odometry_goes_out_labelled_local_ned(mock: MockAutopilot) -> None:
    """MAVSDK's mocap plugin can only write MOCAP_NED (PX4 >= 1.14 drops its position) or LOCAL_FRD; the default
    frame reaches the autopilot as MAV_FRAME_LOCAL_NED with the pose, time stamp and covariance MAVSDK wrote."""
    from companion.io.mavsdk_link import OdometryFrame
    from companion.io.mavsdk_link import pose_covariance_from_sigmas as cov

    async def main() -> Any:
        async with MavsdkLink(_link(mock.config.port)) as link:
            for k in range(5):
                await link.send_odometry(monotonic_usec(), [1.0 + k, 2.0, -3.0], [0.9238795, 0.0, 0.0, 0.3826834],
                                         pose_covariance=cov([0.2] * 3, [0.01] * 3), reset_counter=3)
            await link.send_odometry(monotonic_usec(), [9.0, 2.0, -3.0], [1.0, 0.0, 0.0, 0.0],
                                     frame=OdometryFrame.LOCAL_FRD)
            assert await asyncio.to_thread(mock.wait_for, lambda m: len(m.estimates()) >= 6, 5.0)
            assert link.gate is not None
            return link.gate.stats

    stats = asyncio.run(asyncio.wait_for(main(), 30.0))
    est = mock.estimates()
    assert [e.frame for e in est] == ["MAV_FRAME_LOCAL_NED"] * 5 + ["MAV_FRAME_LOCAL_FRD"]
    assert [e.pos_m[0] for e in est] == pytest.approx([1.0, 2.0, 3.0, 4.0, 5.0, 9.0])
    assert est[0].child_frame == "MAV_FRAME_BODY_FRD" and est[0].reset_counter == 3
    assert est[0].covariance_21[0] == pytest.approx(0.04) and est[0].q_wxyz[0] == pytest.approx(0.9238795, abs=1e-6)
    assert stats.odometry_relabelled == 5

    async def without_gate() -> None:
        async with MavsdkLink(_link(mock.config.port, gate=GateConfig(enabled=False))) as link:
            with pytest.raises(LinkError, match="LOCAL_NED needs the MAVLink gate"):
                await link.send_odometry(monotonic_usec(), [1.0, 2.0, -3.0], [1.0, 0.0, 0.0, 0.0])

    asyncio.run(asyncio.wait_for(without_gate(), 30.0))


def test_udpout_fixes_the_autopilot_and_learns_its_system_id() -> None:
    """PX4's ``mavlink start -u PORT``: it listens on PORT and answers the address our datagrams come from."""
    port = free_udp_port()

    async def main() -> Any:
        async with MavsdkLink(LinkConfig(url=f"udpout://127.0.0.1:{port}", connect_timeout_s=6.0, latency_usec=0,
                                         set_rates_on_connect=False, timesync=False)) as link:
            n = await _send_for(link, 1.0)
            assert link.gate is not None
            await asyncio.sleep(0.2)
            return n, link.gate.stats

    with Peer(None, 1, 1, bind_port=port) as ap:
        sent, stats = asyncio.run(asyncio.wait_for(main(), 30.0))
    assert ap.rx["VISION_POSITION_ESTIMATE"] >= sent - 1 > 0, (sent, ap.rx)
    assert stats.peer == ("127.0.0.1", port) and stats.autopilot_system_id == 1 and stats.messages_in > 0


class PtyPeer(Peer):
    """The same autopilot on the master side of a pseudo-terminal: the app opens the slave as its serial port."""

    def __init__(self, sysid: int, compid: int, key: bytes | None = None) -> None:
        import os
        import tty

        super().__init__(("127.0.0.1", 9), sysid, compid, key)
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.slave_path = os.ttyname(slave)
        self._slave = slave  # kept open so the pty stays up

    def write(self, buf: bytes) -> None:
        import os

        with contextlib.suppress(OSError):
            os.write(self.master, buf)

    def recv(self) -> bytes:
        import os
        import select

        if not select.select([self.master], [], [], 0.02)[0]:
            raise TimeoutError
        return os.read(self.master, 4096)

    def __exit__(self, *exc: object) -> None:
        import os

        super().__exit__(*exc)
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def test_signing_over_a_serial_line(tmp_path: Path) -> None:
    """PX4 signs every link once it has a key, TELEM2 included: with a key the serial line goes through the gate."""
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(KEY.hex())

    async def main(path: str) -> Any:
        cfg = LinkConfig(url=f"serial://{path}:921600", connect_timeout_s=6.0, latency_usec=0,
                         set_rates_on_connect=False, timesync=False, gate=GateConfig(signing_key_file=key_file))
        async with MavsdkLink(cfg) as link:
            n = await _send_for(link, 1.0)
            assert link.gate is not None
            await asyncio.sleep(0.2)  # the last estimates on their way
            return n, link.gate.stats

    with PtyPeer(1, 1, key=KEY) as ap:
        sent, stats = asyncio.run(asyncio.wait_for(main(ap.slave_path), 30.0))
    assert ap.rx["VISION_POSITION_ESTIMATE"] >= sent - 1 > 0 and ap.rx["BAD_DATA"] == 0, (sent, ap.rx, stats)
    assert ap.signed == sum(n for t, n in ap.rx.items() if t != "BAD_DATA")
    assert stats.autopilot_system_id == 1 and stats.dropped_bad_signature == 0
    with PtyPeer(1, 1, key=WRONG_KEY) as ap, pytest.raises(LinkError, match="no autopilot"):
        asyncio.run(asyncio.wait_for(main(ap.slave_path), 30.0))


def test_our_heartbeat_reports_active_or_standby_over_a_serial_line() -> None:
    """Over serial the gate owns the line too (no key needed), so our HEARTBEAT says what the app is doing instead of
    MAVSDK's MAV_STATE_UNINIT (issue 20: fixed on UDP only before)."""

    async def main(path: str, ap: PtyPeer) -> list[int]:
        cfg = LinkConfig(url=f"serial://{path}:921600", connect_timeout_s=6.0, latency_usec=0,
                         set_rates_on_connect=False, timesync=False)
        ours = (1, 195)  # MAVSDK's companion-computer component on the autopilot's system
        async with MavsdkLink(cfg) as link:
            assert link.gate is not None and link.gate.stats.peer == ("serial", 0)
            seen = []
            for state in (4, 3):  # ACTIVE, STANDBY
                assert link.set_system_status(state)
                deadline = time.monotonic() + 4.0
                while ap.heartbeat_status.get(ours) != state and time.monotonic() < deadline:
                    await asyncio.sleep(0.05)
                seen.append(ap.heartbeat_status.get(ours, -1))
            return seen

    with PtyPeer(1, 1) as ap:
        assert asyncio.run(asyncio.wait_for(main(ap.slave_path, ap), 30.0)) == [4, 3]
    assert gate_applies("serial:///dev/ttyUSB0:921600", GateConfig())
    assert gate_applies("tcpout://127.0.0.1:5760", GateConfig()) and gate_applies("tcpin://:5760", GateConfig())
    assert not gate_applies("serial:///dev/ttyUSB0:921600", GateConfig(enabled=False))


def test_frames_are_split_by_their_headers() -> None:
    """The hot path's frame splitter: MAVLink 2 and 1 frames, signed ones, garbage and a torn tail."""
    from pymavlink.dialects.v10 import ardupilotmega as m1
    from pymavlink.dialects.v20 import ardupilotmega as m2

    from companion.io.mavlink_gate import _frames, signing_timestamp_now

    mav = m2.MAVLink(None, srcSystem=7, srcComponent=1)
    hb = bytes(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav))
    mav.signing.secret_key, mav.signing.sign_outgoing = KEY, True
    mav.signing.timestamp = signing_timestamp_now()
    mav.srcSystem = 42
    signed = bytes(mav.attitude_quaternion_encode(1, 1, 0, 0, 0, 0, 0, 0).pack(mav))
    v1 = bytes(m1.MAVLink(None, srcSystem=9, srcComponent=1).heartbeat_encode(2, 12, 0, 0, 4).pack(
        m1.MAVLink(None, srcSystem=9, srcComponent=1)))
    data = hb + b"junk" + signed + v1 + signed[:7]
    a, b, c = len(hb), len(hb) + 4, len(hb) + 4 + len(signed)
    assert _frames(data) == [(7, 0, a), (-1, a, b), (42, b, c), (9, c, c + len(v1)), (-1, c + len(v1), len(data))]
    assert _frames(b"") == [] and _frames(b"\xfd\x05") == [(-1, 0, 2)]
