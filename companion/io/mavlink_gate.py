"""The app's own UDP socket to the autopilot, between MAVSDK and the network: estimates go to the autopilot only,
nobody else is heard, and MAVLink 2 signing where MAVSDK has none.

Why it exists (measured with MAVSDK 4.1 over loopback, ``tests/io/test_mavlink_gate.py``): MAVSDK's own
``udpin://`` *and* ``udpout://`` connections add every address that sends them one datagram to their list of
remotes and send everything to all of them (a stranger received 102 of 112 VISION_POSITION_ESTIMATEs in 4 s),
and MAVSDK answers commands from any system id (AUTOPILOT_VERSION to a sysid-42 spoofer, also onto the autopilot
link). MAVSDK offers a ``raw://`` connection (``Mavsdk.pass_received_raw_bytes`` /
``subscribe_raw_bytes_to_be_sent``): the gate owns the socket, so

- **one peer**: the socket is ``connect()``-ed to the autopilot's address, so the kernel delivers datagrams from
  that address only and every byte MAVSDK sends goes there (``send`` on a connected socket), nowhere else;
- **one system**: of what the autopilot's address sends, only messages from the autopilot's system id reach MAVSDK
  (a GCS or a spoofer forwarded by a router gets no answer); the rest is counted in :attr:`GateStats`;
- **ODOMETRY labelled as what it is**: MAVSDK's mocap plugin offers only MAV_FRAME_MOCAP_NED (deprecated; PX4
  >= 1.14 drops its position) and LOCAL_FRD for ODOMETRY; the gate relabels MOCAP_NED as MAV_FRAME_LOCAL_NED, the
  frame the app's poses are in (see :meth:`UdpGate._repack`), so ``[output] odometry_frame = "local_ned"``;
- **signing** (optional): with a key, outgoing messages are signed (MAVLink 2 signing: SHA-256 over key, frame,
  link id and a 48-bit 10-µs timestamp since 2015-01-01, truncated to 6 bytes) and incoming ones without a good
  signature are dropped (pymavlink's implementation of the MAVLink signing spec).

Which peer (the URL of ``[connection] url``):

- ``udpout://HOST:PORT``: the autopilot is at HOST:PORT, fixed from the start. This is PX4's onboard instance
  ``mavlink start -u <PORT> -o <remote port> -m onboard``: PX4 listens on ``-u`` and, on a datagram from
  localhost (or after 3 s from anywhere), sends to its sender ("partner IP", ``mavlink_receiver.cpp``).
- ``udpin://HOST:PORT``: we listen on HOST:PORT and lock onto the address of the first datagram holding a valid
  HEARTBEAT of an autopilot (``MAV_AUTOPILOT`` other than INVALID, and ``[connection] autopilot_system_id`` if
  set): what PX4's default ``-o`` instance (PX4 SITL's onboard link sends to ``localhost:14540``) and ArduPilot's
  ``--serialN udpclient:`` do. Until then nothing is sent. If the peer is silent for ``peer_timeout_s`` the lock
  is released and the next autopilot HEARTBEAT locks again (an autopilot that restarts on another port).

A serial line (``serial://``) has one peer by nature, and the gate owns it too (termios, raw mode, the URL's baud
rate; ``serial_flowcontrol`` sets RTS/CTS): for signing (PX4 signs every link once it holds a key, TELEM2 included),
for the system-id filter, for ODOMETRY's LOCAL_NED label and for our HEARTBEAT's ``system_status`` (MAVSDK's own
serial connection sent MAV_STATE_UNINIT there, as it does everywhere). Every byte of a line is parsed (pymavlink,
CRC-checked): a serial read holds no whole frames. TCP is a stream with one peer as well, and the gate owns it the
same way (MAVSDK's own TCP connection sent UNINIT too): ``tcpout://HOST:PORT`` (and MAVSDK's deprecated
``tcp://``) connects to the autopilot (ArduPilot SITL's ``tcp:5760``, a mavlink-router TCP server) and connects
again every ``_TCP_RETRY_S`` when the autopilot closes it, as MAVSDK's TCP client does; ``tcpin://HOST:PORT``
listens and serves one client at a time (a second one is closed at once while the first is connected).
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.errors import ConfigError, LinkError

logger = logging.getLogger(__name__)

#: seconds from the UNIX epoch to the MAVLink signing epoch, 2015-01-01T00:00:00Z
SIGNING_EPOCH_UNIX_S = 1420070400
#: MAV_AUTOPILOT_INVALID: a HEARTBEAT from a component that is not an autopilot (GCS, companion, camera)
_MAV_AUTOPILOT_INVALID = 8
_MAVLINK_MSG_ID_ODOMETRY = 331
_MAVLINK_MSG_ID_HEARTBEAT = 0
_MAV_FRAME_LOCAL_NED = 1
_MAV_FRAME_MOCAP_NED = 14  # deprecated (RESERVED_14 in today's common.xml)
#: TCP URL schemes the gate owns (``tcp://`` is MAVSDK's deprecated spelling of ``tcpout://``)
_TCP_SCHEMES = ("tcpin", "tcpout", "tcp")
#: seconds between attempts to (re)connect a ``tcpout`` link, and the timeout of one attempt
_TCP_RETRY_S = 0.5


def _frames(data: bytes) -> list[tuple[int, int, int]]:
    """``(system id, start, end)`` of each MAVLink 1/2 frame in a datagram, by its header alone; a run of bytes that
    is no frame (garbage, a frame cut short) gives one ``(-1, start, end)`` and the scan resumes at the next magic."""
    out: list[tuple[int, int, int]] = []
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == 0xFD and i + 10 <= n:
            end = i + 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
            sysid = data[i + 5]
        elif magic == 0xFE and i + 6 <= n:
            end = i + 8 + data[i + 1]
            sysid = data[i + 3]
        else:
            end = n + 1
            sysid = -1
        if end <= n:
            out.append((sysid, i, end))
            i = end
            continue
        nxt = min((j for j in (data.find(b"\xfd", i + 1), data.find(b"\xfe", i + 1)) if j >= 0), default=n)
        out.append((-1, i, nxt))
        i = nxt
    return out


def _holds_odometry(data: bytes, msgid: int = _MAVLINK_MSG_ID_ODOMETRY) -> bool:
    """Whether a MAVLink 2 frame in ``data`` (MAVSDK's output: whole frames) is an ODOMETRY (or ``msgid``)."""
    i = 0
    while i + 10 <= len(data) and data[i] == 0xFD:
        if int.from_bytes(data[i + 7:i + 10], "little") == msgid:
            return True
        i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
    return False


@dataclass(frozen=True)
class GateConfig:
    """``[connection.gate]``: the app's own UDP socket to the autopilot (see the module docstring).

    - ``enabled``: route ``udpin``/``udpout``/``serial`` URLs through the gate (``false`` gives MAVSDK the URL itself,
      which sends to every peer that writes to it: only for a link that nothing else can reach).
    - ``signing_key_file``: MAVLink 2 signing key, 32 bytes as 64 hex digits (what ``MAV_CMD`` SETUP_SIGNING
      installs in PX4/ArduPilot); ``"none"`` signs nothing and accepts unsigned messages.
    - ``signing_link_id``: the link id of our signatures (0..255).
    - ``peer_timeout_s``: ``udpin`` only: release the locked peer after this long without a datagram from it.
    """

    enabled: bool = True
    signing_key_file: Path | None = None
    signing_link_id: int = 0
    peer_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if not 0 <= self.signing_link_id <= 255:
            raise ConfigError(f"gate.signing_link_id must be within 0..255, got {self.signing_link_id}")
        if not (math.isfinite(self.peer_timeout_s) and 0.5 <= self.peer_timeout_s <= 600.0):
            raise ConfigError(f"gate.peer_timeout_s must be within [0.5, 600] s, got {self.peer_timeout_s}")


@dataclass
class GateStats:
    """What the gate let through and what it dropped (read any time; counters only grow)."""

    datagrams_in: int = 0
    messages_in: int = 0  # passed to MAVSDK
    messages_out: int = 0  # sent to the autopilot
    dropped_other_system: int = 0  # from the peer's address, but another system id
    dropped_bad_signature: int = 0  # unsigned or badly signed while signing is on
    dropped_unparsable: int = 0  # CRC errors, unknown messages, garbage
    dropped_before_lock: int = 0  # udpin: datagrams before an autopilot HEARTBEAT / from other addresses
    dropped_out_no_peer: int = 0  # MAVSDK wanted to send before a peer was known
    odometry_relabelled: int = 0  # ODOMETRY sent as MAV_FRAME_LOCAL_NED (MAVSDK wrote MOCAP_NED)
    locks: int = 0
    peer: tuple[str, int] | None = None
    autopilot_system_id: int | None = None


def gate_applies(url: str, config: GateConfig) -> bool:
    """Whether the gate handles ``url`` (``[connection.gate] enabled``): UDP (``udpin``, ``udpout`` and the deprecated
    ``udp``), TCP (``tcpin``, ``tcpout`` and the deprecated ``tcp``) and serial lines."""
    scheme = url.partition("://")[0]
    if not config.enabled:
        return False
    return scheme in ("udpin", "udpout", "udp") or scheme in _TCP_SCHEMES or scheme.startswith("serial")


def parse_udp_url(url: str) -> tuple[str, str, int]:
    """``(scheme, host, port)`` of a UDP URL; ``udp://`` is MAVSDK's deprecated spelling of ``udpin://``."""
    scheme, sep, rest = url.partition("://")
    host, _, port = rest.rpartition(":")
    if not sep or scheme not in ("udpin", "udpout", "udp") or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"connection url {url!r}: expected udpin://HOST:PORT or udpout://HOST:PORT")
    return ("udpin" if scheme == "udp" else scheme), host or "0.0.0.0", int(port)


def parse_tcp_url(url: str) -> tuple[str, str, int]:
    """``(scheme, host, port)`` of a TCP URL; ``tcp://`` is MAVSDK's deprecated spelling of ``tcpout://``."""
    scheme, sep, rest = url.partition("://")
    host, _, port = rest.rpartition(":")
    if not sep or scheme not in _TCP_SCHEMES or not port.isdigit() or not 0 < int(port) < 65536 or (
            scheme != "tcpin" and not host):
        raise ConfigError(f"connection url {url!r}: expected tcpout://HOST:PORT or tcpin://HOST:PORT")
    return ("tcpout" if scheme == "tcp" else scheme), host or "0.0.0.0", int(port)


def binds_all_interfaces(url: str) -> bool:
    """Whether a ``udpin``/``tcpin`` URL listens on every interface (``0.0.0.0``, ``::`` or no host)."""
    scheme, _, rest = url.partition("://")
    if scheme not in ("udpin", "udp", "tcpin"):
        return False
    host = rest.rpartition(":")[0]
    return host in ("", "0.0.0.0", "::", "[::]")


def read_signing_key(path: Path) -> bytes:
    """A 32-byte MAVLink signing key from a file of 64 hex digits (whitespace ignored); ConfigError otherwise."""
    try:
        text = path.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        raise ConfigError(f"{path}: signing key file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the signing key: {exc}") from None
    text = "".join(text.split())
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ConfigError(f"{path}: signing key must be 64 hex digits (32 bytes)") from None
    if len(key) != 32:
        raise ConfigError(f"{path}: signing key must be 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


def signing_timestamp_now() -> int:
    """MAVLink signing time: units of 10 µs since 2015-01-01 (the spec's epoch)."""
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


class UdpGate:
    """Owns the UDP socket; MAVSDK is connected to it through ``raw://``. ``start()`` then ``close()``."""

    def __init__(self, url: str, config: GateConfig, mavsdk: Any, autopilot_system_id: int = 0,
                 autopilot_component_id: int = 1) -> None:
        """``mavsdk``: the synchronous ``mavsdk.Mavsdk`` with a ``raw://`` connection added;
        ``autopilot_system_id``: accept only this system id (``[connection] autopilot_system_id``; 0: the first
        autopilot HEARTBEAT's, PX4 ``MAV_SYS_ID`` / ArduPilot ``SYSID_THISMAV``, both 1 by default);
        ``autopilot_component_id``: the component whose HEARTBEAT may lock a ``udpin`` gate (1 =
        MAV_COMP_ID_AUTOPILOT1; 0: any)."""
        for name, v in (("autopilot_system_id", autopilot_system_id), ("autopilot_component_id",
                                                                       autopilot_component_id)):
            if not 0 <= v <= 255:
                raise ConfigError(f"{name} must be within 0..255, got {v}")
        self.url = url
        self.config = config
        self.autopilot_system_id = autopilot_system_id
        self.autopilot_component_id = autopilot_component_id
        self._mavsdk = mavsdk
        if url.startswith("serial"):
            self.scheme, _, rest = url.partition("://")
            self.host, _, baud = rest.rpartition(":")
            self.port = int(baud) if baud.isdigit() else 0
        elif url.partition("://")[0] in _TCP_SCHEMES:
            self.scheme, self.host, self.port = parse_tcp_url(url)
        else:
            self.scheme, self.host, self.port = parse_udp_url(url)
        self._is_tcp = self.scheme in _TCP_SCHEMES
        self._is_stream = self.scheme.startswith("serial") or self._is_tcp
        self.stats = GateStats(autopilot_system_id=autopilot_system_id or None)
        self._key = read_signing_key(config.signing_key_file) if config.signing_key_file is not None else None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: Any = None  # socket.socket, or _SerialPort
        self._last_rx = 0.0
        self._raw_handle: Any = None
        self._relabel: deque[bool] = deque(maxlen=64)
        self._relabel_lock = threading.Lock()
        #: MAV_STATE written into our HEARTBEAT (MAVSDK always sends 0, UNINIT); None leaves it (MavsdkLink sets it)
        self.system_status: int | None = None
        self._in = self._parser(verify=True)
        self._out_parser = self._parser(verify=False)
        self._signer = self._parser(verify=False)
        if self._key is not None:
            self._signer.signing.secret_key = self._key
            self._signer.signing.sign_outgoing = True
            self._signer.signing.link_id = config.signing_link_id
            self._signer.signing.timestamp = signing_timestamp_now()

    def _parser(self, verify: bool) -> Any:
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        mav = mav2.MAVLink(None)
        mav.robust_parsing = True
        if verify and self._key is not None:
            mav.signing.secret_key = self._key
            mav.signing.timestamp = signing_timestamp_now()
            mav.signing.allow_unsigned_callback = None  # unsigned or wrongly signed: refused
        return mav

    # ---- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        self._sock = self._open_socket()
        self._raw_handle = self._mavsdk.subscribe_raw_bytes_to_be_sent(self._send_from_mavsdk)
        self._thread = threading.Thread(target=self._run, name=f"mavlink-gate:{self.port}", daemon=True)
        self._thread.start()
        where = f"{self.host}:{self.port}"
        logger.info("MAVLink gate on %s (%s)%s", where,
                    "autopilot fixed" if self.scheme in ("udpout", "tcpout") else
                    "one client at a time" if self.scheme == "tcpin" else "locks onto the first autopilot heartbeat",
                    ", signing on" if self._key is not None else "")

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._raw_handle is not None:
            self._mavsdk.unsubscribe_raw_bytes_to_be_sent(self._raw_handle)
            self._raw_handle = None
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None

    def _open_socket(self) -> Any:
        if self._is_stream and not self._is_tcp:
            port = _SerialPort(self.host, self.port, self.scheme == "serial_flowcontrol", self.url)
            self.stats.peer = ("serial", 0)
            return port
        if self._is_tcp:
            return _TcpStream(self.scheme, self.host, self.port, self.url, self.stats)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self.scheme == "udpout":
                local = "127.0.0.1" if self.host.startswith("127.") or self.host == "localhost" else "0.0.0.0"
                sock.bind((local, 0))
                sock.connect((self.host, self.port))
                self.stats.peer = (self.host, self.port)
            else:
                sock.bind((self.host, self.port))
        except OSError as exc:
            sock.close()
            raise LinkError(f"cannot open {self.url}: {exc.strerror or exc}") from None
        sock.settimeout(0.2)
        return sock

    # ---- receiving -------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            sock = self._sock
            if sock is None:
                return
            try:
                data, src = sock.recvfrom(65535)
            except TimeoutError:
                self._check_peer_timeout()
                continue
            except OSError:  # ICMP port unreachable on a connected socket, or closed
                if self._stop.is_set():
                    return
                time.sleep(0.05)
                continue
            try:
                self._handle(data, src)
            except Exception:  # never let one datagram end the gate
                logger.exception("MAVLink gate: datagram from %s not handled", src)

    def _handle(self, data: bytes, src: tuple[str, int]) -> None:
        st = self.stats
        st.datagrams_in += 1
        locked = st.peer is not None
        if locked and src != st.peer:  # only before connect() on udpin; the kernel filters after
            st.dropped_before_lock += 1
            return
        if self._key is None and not self._is_stream and st.autopilot_system_id is not None and locked:
            self._pass_frames(data, st.autopilot_system_id)  # the hot path: header checks only, no decoding
            return
        msgs = self._parse(data)
        if not locked or st.autopilot_system_id is None:  # udpin: no peer yet; udpout/serial: system id not yet known
            hb = next((m for m in msgs if m.get_type() == "HEARTBEAT" and m.autopilot != _MAV_AUTOPILOT_INVALID
                       and (not self.autopilot_system_id or m.get_srcSystem() == self.autopilot_system_id)
                       and (not self.autopilot_component_id
                            or m.get_srcComponent() == self.autopilot_component_id)), None)
            if hb is None:
                st.dropped_before_lock += 1
                return
            if locked:
                st.autopilot_system_id = hb.get_srcSystem()
                st.locks += 1
                logger.info("MAVLink gate: autopilot system %d on %s", st.autopilot_system_id, self.url)
            else:
                self._lock_peer(src, hb.get_srcSystem())
        self._last_rx = time.monotonic()
        sysid = st.autopilot_system_id
        out = bytearray()
        for m in msgs:
            if m.get_srcSystem() != sysid:
                st.dropped_other_system += 1
                continue
            out += m.get_msgbuf()
            st.messages_in += 1
        if out:
            self._mavsdk.pass_received_raw_bytes(bytes(out))

    def _pass_frames(self, data: bytes, sysid: int) -> None:
        """Whole unsigned datagrams from the locked peer: pass on every frame of the autopilot's system id as it is
        (MAVSDK checks each frame's CRC itself); count the others. About 1 µs a frame instead of pymavlink's ~12."""
        st = self.stats
        self._last_rx = time.monotonic()
        out = bytearray()
        for frame_sysid, start, end in _frames(data):
            if frame_sysid < 0:
                st.dropped_unparsable += 1
            elif frame_sysid != sysid:
                st.dropped_other_system += 1
            else:
                out += data[start:end]
                st.messages_in += 1
        if out:
            self._mavsdk.pass_received_raw_bytes(bytes(out))

    def _parse(self, data: bytes) -> list[Any]:
        """Complete, CRC-checked (and, with a key, well-signed) messages of one datagram."""
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        mav = self._in
        good: list[Any] = []
        before = mav.signing.badsig_count + mav.signing.reject_count
        try:
            msgs = mav.parse_buffer(data) or []
        except mav2.MAVError:
            msgs = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.stats.dropped_unparsable += 1
            elif self._key is not None and not m.get_signed():
                self.stats.dropped_bad_signature += 1
            else:
                good.append(m)
        # a refused signature surfaces as BAD_DATA; count it where it belongs
        refused = mav.signing.badsig_count + mav.signing.reject_count - before
        if refused > 0:
            self.stats.dropped_bad_signature += refused
            self.stats.dropped_unparsable -= min(refused, self.stats.dropped_unparsable)
        if not self._is_stream:  # one datagram is one set of whole messages: never carry a torn tail into the next
            mav.buf, mav.buf_index, mav.expected_length = bytearray(), 0, mav2.HEADER_LEN_V1 + 2
        return good

    def _lock_peer(self, src: tuple[str, int], sysid: int) -> None:
        with self._lock:
            sock = self._sock
            if sock is None:
                return
            try:
                sock.connect(src)  # from now on the kernel delivers this address's datagrams only
            except OSError as exc:
                logger.warning("MAVLink gate: cannot lock onto %s: %s", src, exc)
                return
            self.stats.peer = src
            self.stats.autopilot_system_id = sysid
            self.stats.locks += 1
        logger.info("MAVLink gate: autopilot system %d at %s:%d; nothing else is heard or sent to", sysid, *src)

    def _check_peer_timeout(self) -> None:
        if self.stats.peer is None or time.monotonic() - self._last_rx < self.config.peer_timeout_s:
            return
        if self.scheme != "udpin":  # a fixed peer: only the system id is learnt again
            if not self.autopilot_system_id and self.stats.autopilot_system_id is not None and self._last_rx:
                logger.warning("MAVLink gate: nothing from the autopilot on %s for %.1f s; waiting for its heartbeat",
                               self.url, self.config.peer_timeout_s)
                self.stats.autopilot_system_id = None
            return
        logger.warning("MAVLink gate: nothing from the autopilot at %s:%d for %.1f s; waiting for its heartbeat",
                       *self.stats.peer, self.config.peer_timeout_s)
        with self._lock:
            old, self._sock = self._sock, None
            if old is not None:
                old.close()
            self.stats.peer = None
            if not self.autopilot_system_id:
                self.stats.autopilot_system_id = None
            try:
                self._sock = self._open_socket()
            except LinkError as exc:
                logger.error("MAVLink gate: %s", exc)

    # ---- sending ---------------------------------------------------------------------------------
    def _send_from_mavsdk(self, data: bytes) -> None:  # MAVSDK's thread
        if self._key is not None or _holds_odometry(data) or (self.system_status is not None
                                                               and _holds_odometry(data, _MAVLINK_MSG_ID_HEARTBEAT)):
            data = self._repack(data)
            if not data:
                return
        with self._lock:
            sock = self._sock
            if sock is None or self.stats.peer is None:
                self.stats.dropped_out_no_peer += 1
                return
            try:
                sock.send(data)
                self.stats.messages_out += 1
            except OSError:
                pass  # nobody listening yet (ICMP unreachable): PX4 and MAVSDK keep sending too

    def expect_odometry(self, local_ned: bool) -> None:
        """Call before each ODOMETRY handed to MAVSDK's mocap plugin: whether its MOCAP_NED is to go out as
        MAV_FRAME_LOCAL_NED (a FIFO: MAVSDK sends them in order)."""
        with self._relabel_lock:
            self._relabel.append(local_ned)

    def _take_relabel(self) -> bool:
        with self._relabel_lock:
            return self._relabel.popleft() if self._relabel else False

    def _repack(self, data: bytes) -> bytes:
        """Re-encode MAVSDK's messages: signed (with a key), and ODOMETRY's deprecated MAV_FRAME_MOCAP_NED (14),
        the only NED frame MAVSDK's mocap plugin offers, relabelled MAV_FRAME_LOCAL_NED (1): the frame the pose is
        in, and the one PX4 >= 1.14 fuses as NED (``mavlink_receiver.cpp`` handle_message_odometry: LOCAL_NED ->
        ``POSE_FRAME_NED``, LOCAL_FRD -> ``POSE_FRAME_FRD``, any other frame: position dropped)."""
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        out = bytearray()
        try:
            msgs = self._out_parser.parse_buffer(data) or []
        except mav2.MAVError:
            msgs = []
        signer = self._signer
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                continue
            if m.get_type() == "ODOMETRY" and m.frame_id == _MAV_FRAME_MOCAP_NED and self._take_relabel():
                m.frame_id = _MAV_FRAME_LOCAL_NED
                self.stats.odometry_relabelled += 1
            if m.get_type() == "HEARTBEAT" and self.system_status is not None:
                m.system_status = self.system_status
            signer.srcSystem, signer.srcComponent, signer.seq = m.get_srcSystem(), m.get_srcComponent(), m.get_seq()
            out += m.pack(signer)
        return bytes(out)



class _SerialPort:
    """A raw serial line (termios, no pyserial) with the part of a socket's API the gate uses."""

    def __init__(self, device: str, baud: int, flow_control: bool, url: str) -> None:
        import os
        import termios
        import tty

        speed = getattr(termios, f"B{baud}", None)
        if speed is None:
            raise LinkError(f"cannot open {url}: baud rate {baud} not supported by termios")
        try:
            self.fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise LinkError(f"cannot open {url}: {exc.strerror or exc}") from None
        try:
            tty.setraw(self.fd)
            attrs = termios.tcgetattr(self.fd)
            attrs[4] = attrs[5] = speed  # ispeed, ospeed
            crtscts = getattr(termios, "CRTSCTS", 0)
            attrs[2] = (attrs[2] | crtscts) if flow_control else (attrs[2] & ~crtscts)
            attrs[2] |= termios.CLOCAL | termios.CREAD
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        except (OSError, termios.error) as exc:
            os.close(self.fd)
            raise LinkError(f"cannot open {url}: not a serial port ({exc})") from None
        self.timeout_s = 0.2

    def settimeout(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s

    def recvfrom(self, n: int) -> tuple[bytes, tuple[str, int]]:
        import os
        import select

        ready, _, _ = select.select([self.fd], [], [], self.timeout_s)
        if not ready:
            raise TimeoutError
        data = os.read(self.fd, n)
        if not data:
            raise OSError("serial port closed")
        return data, ("serial", 0)

    def send(self, data: bytes) -> int:
        import os
        import select

        view = memoryview(data)
        while view:
            try:
                n = os.write(self.fd, view)
            except BlockingIOError:
                n = 0
            view = view[n:]
            if view:
                select.select([], [self.fd], [], 0.05)
        return len(data)

    def connect(self, _addr: object) -> None:
        pass

    def close(self) -> None:
        import os

        with contextlib.suppress(OSError):
            os.close(self.fd)


class _TcpStream:
    """A TCP link to the autopilot with the part of a socket's API the gate uses (see the module docstring):
    ``tcpout`` connects (and connects again after a loss), ``tcpin`` listens and serves one client at a time.
    ``stats.peer`` is the connected peer's address, None while there is none (MAVSDK's output is then dropped)."""

    def __init__(self, scheme: str, host: str, port: int, url: str, stats: GateStats) -> None:
        self.scheme, self.addr, self.url, self.stats = scheme, (host, port), url, stats
        self.timeout_s = 0.2
        self._conn: socket.socket | None = None
        self._listener: socket.socket | None = None
        self._lock = threading.Lock()  # the gate's thread (re)connects while MAVSDK's thread sends
        self._next_try = 0.0
        self._closed = False
        if scheme == "tcpin":
            lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                lsock.bind(self.addr)
                lsock.listen(1)
            except OSError as exc:
                lsock.close()
                raise LinkError(f"cannot open {url}: {exc.strerror or exc}") from None
            self._listener = lsock
        elif not self._connect():  # the first attempt: an error now, as MAVSDK's add_any_connection gives
            raise LinkError(f"cannot open {url}: connection to {host}:{port} failed")

    def _connect(self) -> bool:
        self._next_try = time.monotonic() + _TCP_RETRY_S
        try:
            conn = socket.create_connection(self.addr, timeout=_TCP_RETRY_S * 4)
        except OSError:
            return False
        self._adopt(conn, self.addr)
        return True

    def _adopt(self, conn: socket.socket, peer: tuple[str, int]) -> None:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(2.0)  # recv only after select; a peer that stops reading cannot hold MAVSDK's thread
        with self._lock:
            if self._closed:
                conn.close()
                return
            self._conn = conn
            self.stats.peer = (str(peer[0]), int(peer[1]))
        logger.info("MAVLink gate: TCP connected to %s:%d (%s)", *peer[:2], self.url)

    def _drop(self, why: str) -> None:
        with self._lock:
            conn, self._conn = self._conn, None
            self.stats.peer = None
        if conn is not None:
            conn.close()
            logger.warning("MAVLink gate: TCP link %s %s", self.url, why)

    def settimeout(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s

    def recvfrom(self, n: int) -> tuple[bytes, tuple[str, int]]:
        import select

        conn = self._conn
        if conn is None:
            if self._listener is None:  # tcpout: connect again (not more often than every _TCP_RETRY_S)
                wait_s = self._next_try - time.monotonic()
                if wait_s > 0:
                    time.sleep(min(wait_s, self.timeout_s))
                    raise TimeoutError
                if not self._connect():
                    raise TimeoutError
                conn = self._conn
            else:
                ready, _, _ = select.select([self._listener], [], [], self.timeout_s)
                if not ready:
                    raise TimeoutError
                client, peer = self._listener.accept()
                self._adopt(client, peer)
                raise TimeoutError
        assert conn is not None
        watch: list[socket.socket] = [conn] + ([self._listener] if self._listener is not None else [])
        ready, _, _ = select.select(watch, [], [], self.timeout_s)
        if self._listener is not None and self._listener in ready:  # one client at a time: refuse a second one
            extra, peer = self._listener.accept()
            extra.close()
            logger.warning("MAVLink gate: a second TCP client from %s:%d refused (%s serves one)", *peer[:2], self.url)
        if conn not in ready:
            raise TimeoutError
        try:
            data = conn.recv(n)
        except OSError as exc:
            data = b""
            why = f"failed ({exc.strerror or exc})"
        else:
            why = "closed by the peer"
        if not data:
            self._drop(why)
            raise TimeoutError
        peer = self.stats.peer
        return data, peer if peer is not None else self.addr

    def send(self, data: bytes) -> int:
        conn = self._conn
        if conn is None:
            raise OSError("TCP link not connected")
        conn.sendall(data)
        return len(data)

    def connect(self, _addr: object) -> None:
        pass

    def close(self) -> None:
        with self._lock:
            self._closed = True
            conn, self._conn = self._conn, None
            self.stats.peer = None
        for s in (conn, self._listener):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        self._listener = None
