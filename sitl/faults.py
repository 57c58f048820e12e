"""Fault injection for live SITL flights: a MAVLink relay between the mock autopilot and ``companion run``.

``sitl fly --faults FILE.toml`` puts a :class:`FaultRelay` in the MAVLink path (UDP on loopback): the mock
autopilot sends to the relay, the relay forwards to the companion's ``udpin`` port and the companion's replies
back, decoding with pymavlink where a fault needs to, and injects the faults the file schedules (times from the
flight's start, in seconds). It also filters the camera stream (:meth:`FaultPlan.camera_filter`). The table of
what the companion sent during each fault is :mod:`sitl.fault_report`.

Fault file (``sitl/faults/all.toml`` has one of each)::

    [[fault]]
    kind = "rogue_component"   # one of FaultKind
    start_s = 20.0
    duration_s = 3.0
    # optional, per kind: rate_hz, system_id, component_id, shift_s, value ("nan" | "inf"),
    # messages = [...], fields = {x = 955.0, vx = -1403.0}, count

Kinds, and what each stands for:

- ``link_loss``: nothing passes either way (a radio or cable drop-out).
- ``junk``: random datagrams (1-280 bytes, a quarter starting with the MAVLink 2 magic 0xFD) from another
  UDP peer to the companion's port, at ``rate_hz`` (default 50).
- ``other_systems``: CRC-valid MAVLink 2 messages of random types with random field values from random system
  ids (2-250), from another UDP peer, at ``rate_hz`` (default 50).
- ``spoofer``: system ``system_id`` (default 42) from another UDP peer: a HEARTBEAT claiming a PX4 quadrotor at
  1 Hz, wild VISION_POSITION_ESTIMATEs and COMMAND_LONGs (REQUEST_MESSAGE AUTOPILOT_VERSION, to the companion
  and broadcast) at ``rate_hz`` (default 10); it counts what it receives back.
- ``rogue_component``: a component on the autopilot's system id (``component_id`` default 99) on the
  autopilot's own path: a HEARTBEAT (onboard controller) at 1 Hz, wild ATTITUDE_QUATERNION (random attitude)
  and LOCAL_POSITION_NED (hundreds of metres away, tens of m/s) at ``rate_hz`` (default 50) with its own clock.
- ``telemetry_nan``: the autopilot's own ``messages`` (default ATTITUDE_QUATERNION, LOCAL_POSITION_NED,
  HIGHRES_IMU) get ``value`` (nan or inf) in their float fields, re-encoded with valid CRC and the original
  sequence number.
- ``wild_sample``: the next ``count`` (default 1) ``message`` (default LOCAL_POSITION_NED) from the autopilot
  after ``start_s`` get ``fields`` (default x = 955 m, vx = -1403 m/s: a glitch seen in a real log).
- ``timesync_stranger``: component ``system_id``/``component_id`` (default 1/99) answers the companion's
  TIMESYNC requests first, and sends its own, with its clock shifted by ``shift_s`` (default +1000 s).
- ``camera_freeze`` (the image of the fault's start repeats with new timestamps), ``camera_black`` (all-black
  frames), ``camera_drop`` (no frames).
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import random
import select
import socket
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from companion.errors import ConfigError

log = logging.getLogger(__name__)


class FaultKind(enum.Enum):
    LINK_LOSS = "link_loss"
    JUNK = "junk"
    OTHER_SYSTEMS = "other_systems"
    SPOOFER = "spoofer"
    ROGUE_COMPONENT = "rogue_component"
    TELEMETRY_NAN = "telemetry_nan"
    WILD_SAMPLE = "wild_sample"
    TIMESYNC_STRANGER = "timesync_stranger"
    CAMERA_FREEZE = "camera_freeze"
    CAMERA_BLACK = "camera_black"
    CAMERA_DROP = "camera_drop"

    @property
    def is_camera(self) -> bool:
        return self.value.startswith("camera_")


#: what each kind reads from its table (besides kind/start_s/duration_s), with defaults
_PARAMS: dict[FaultKind, dict[str, Any]] = {
    FaultKind.LINK_LOSS: {},
    FaultKind.JUNK: {"rate_hz": 50.0},
    FaultKind.OTHER_SYSTEMS: {"rate_hz": 50.0},
    FaultKind.SPOOFER: {"rate_hz": 10.0, "system_id": 42, "component_id": 1},
    FaultKind.ROGUE_COMPONENT: {"rate_hz": 50.0, "system_id": 1, "component_id": 99},
    FaultKind.TELEMETRY_NAN: {"value": "nan",
                              "messages": ["ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "HIGHRES_IMU"]},
    FaultKind.WILD_SAMPLE: {"message": "LOCAL_POSITION_NED", "fields": {"x": 955.0, "vx": -1403.0}, "count": 1},
    FaultKind.TIMESYNC_STRANGER: {"system_id": 1, "component_id": 99, "shift_s": 1000.0, "rate_hz": 1.0},
    FaultKind.CAMERA_FREEZE: {},
    FaultKind.CAMERA_BLACK: {},
    FaultKind.CAMERA_DROP: {},
}


@dataclass(frozen=True)
class Fault:
    """One scheduled fault: ``kind`` active over ``[start_s, start_s + duration_s)`` of flight time."""

    kind: FaultKind
    start_s: float
    duration_s: float
    params: dict[str, Any] = field(default_factory=dict)
    name: str = ""

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s

    @property
    def label(self) -> str:
        return self.name or f"{self.kind.value}@{self.start_s:g}s"


@dataclass(frozen=True)
class FaultPlan:
    faults: tuple[Fault, ...]
    source: str = ""

    def of(self, *kinds: FaultKind) -> list[Fault]:
        return [f for f in self.faults if f.kind in kinds]

    def camera_filter(self) -> Callable[[int, bytes], bytes | None] | None:
        """``(flight_usec, jpeg) -> jpeg | None`` (None: drop the frame) for the camera faults, or None."""
        cam = [f for f in self.faults if f.kind.is_camera]
        if not cam:
            return None
        return _CameraFaults(cam)


def _number(where: str, key: str, v: Any, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not lo <= v <= hi:
        raise ConfigError(f"{where}: {key} must be a number within [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


def parse_faults(doc: dict[str, Any], source: str = "<faults>") -> FaultPlan:
    """The plan of a parsed fault file; ConfigError naming the file and the entry at fault."""
    entries = doc.get("fault")
    unknown = set(doc) - {"fault"}
    if unknown:
        raise ConfigError(f"{source}: unknown table(s) {sorted(unknown)} (expected [[fault]] entries)")
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{source}: needs at least one [[fault]] entry")
    faults = []
    for i, e in enumerate(entries):
        where = f"{source}: fault[{i}]"
        if not isinstance(e, dict):
            raise ConfigError(f"{where}: must be a table")
        try:
            kind = FaultKind(e.get("kind"))
        except ValueError:
            raise ConfigError(f"{where}: kind must be one of {[k.value for k in FaultKind]}, "
                              f"got {e.get('kind')!r}") from None
        start = _number(where, "start_s", e.get("start_s"), 0.0, 86_400.0)
        duration = _number(where, "duration_s", e.get("duration_s", 0.0), 0.0, 86_400.0)
        defaults = _PARAMS[kind]
        extra = set(e) - {"kind", "start_s", "duration_s", "name"} - set(defaults)
        if extra:
            raise ConfigError(f"{where} ({kind.value}): unknown key(s) {sorted(extra)}; "
                              f"it takes {sorted(defaults) or 'none'}")
        params = {**defaults, **{k: v for k, v in e.items() if k in defaults}}
        if "rate_hz" in params:
            params["rate_hz"] = _number(where, "rate_hz", params["rate_hz"], 0.1, 1000.0)
        for k in ("system_id", "component_id"):
            if k in params:
                params[k] = int(_number(where, k, params[k], 1, 255))
        if "count" in params:
            params["count"] = int(_number(where, "count", params["count"], 1, 1000))
        if "shift_s" in params:
            params["shift_s"] = _number(where, "shift_s", params["shift_s"], -1e6, 1e6)
        if kind is FaultKind.TELEMETRY_NAN:
            if params["value"] not in ("nan", "inf", "-inf"):
                raise ConfigError(f"{where}: value must be 'nan', 'inf' or '-inf', got {params['value']!r}")
            for m in params["messages"]:
                if not isinstance(m, str) or getattr(mavlink2, f"MAVLINK_MSG_ID_{m}", None) is None:
                    raise ConfigError(f"{where}: messages: {m!r} is not a MAVLink message name")
        if kind is FaultKind.WILD_SAMPLE:
            mid = getattr(mavlink2, f"MAVLINK_MSG_ID_{params['message']}", None)
            if mid is None:
                raise ConfigError(f"{where}: message {params['message']!r} is not a MAVLink message name")
            fields = params["fields"]
            names = mavlink2.mavlink_map[mid].fieldnames
            if not isinstance(fields, dict) or not fields or any(k not in names for k in fields):
                raise ConfigError(f"{where}: fields must name fields of {params['message']} ({names})")
            for k, v in fields.items():
                _number(where, f"fields.{k}", v, -1e9, 1e9)
        if kind is not FaultKind.WILD_SAMPLE and duration <= 0:
            raise ConfigError(f"{where} ({kind.value}): duration_s must be > 0")
        faults.append(Fault(kind, start, duration, params, str(e.get("name", ""))))
    return FaultPlan(tuple(sorted(faults, key=lambda f: f.start_s)), source)


def load_faults(path: str | Path) -> FaultPlan:
    """Read a fault file (see the module docstring); a one-line ConfigError on any problem."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: fault file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read the fault file: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return parse_faults(doc, str(p))


# ---- camera ---------------------------------------------------------------------------------------
class _CameraFaults:
    """The camera stream's filter: freeze repeats the frame of the fault's start, black replaces, drop drops."""

    def __init__(self, faults: list[Fault]) -> None:
        self.faults = faults
        self._frozen: dict[int, bytes] = {}
        self._black: bytes | None = None
        self.applied: dict[str, int] = {}

    def __call__(self, flight_usec: int, jpeg: bytes) -> bytes | None:
        t = flight_usec / 1e6
        for i, f in enumerate(self.faults):
            if not f.active(t):
                continue
            self.applied[f.label] = self.applied.get(f.label, 0) + 1
            if f.kind is FaultKind.CAMERA_DROP:
                return None
            if f.kind is FaultKind.CAMERA_BLACK:
                if self._black is None:
                    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
                    shape = img.shape if img is not None else (480, 640, 3)
                    ok, buf = cv2.imencode(".jpg", np.zeros(shape, np.uint8))
                    self._black = buf.tobytes() if ok else jpeg
                return self._black
            if f.kind is FaultKind.CAMERA_FREEZE:
                return self._frozen.setdefault(i, jpeg)
        return jpeg


# ---- MAVLink ----------------------------------------------------------------------------------------
class _Encoder:
    """A pymavlink encoder for one (system, component) identity that keeps its own sequence."""

    def __init__(self, system_id: int, component_id: int) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)

    def pack(self, msg: Any) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf


def repack(msg: Any) -> bytes:
    """Re-encode a decoded (possibly modified) message with its own source ids and sequence number."""
    mav = mavlink2.MAVLink(None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent())
    mav.seq = msg.get_seq()
    return bytes(msg.pack(mav))


def _random_value(rng: random.Random, ftype: str) -> Any:
    if ftype == "char":
        return bytes(rng.randrange(32, 127) for _ in range(1))
    if ftype in ("float", "double"):
        return rng.choice([rng.uniform(-1e4, 1e4), rng.uniform(-1, 1), 0.0, math.nan, math.inf, -1e38])
    bits = {"int8_t": 8, "uint8_t": 8, "int16_t": 16, "uint16_t": 16, "int32_t": 32, "uint32_t": 32,
            "int64_t": 64, "uint64_t": 64, "uint8_t_mavlink_version": 8}[ftype]
    if ftype.startswith("u"):
        return rng.randrange(0, 2**bits)
    return rng.randrange(-(2 ** (bits - 1)), 2 ** (bits - 1))


def random_message(rng: random.Random) -> Any:
    """A message of a random common.xml type with random field values (NaN/inf among the floats)."""
    classes = _MESSAGE_CLASSES
    while True:
        cls = rng.choice(classes)
        args: list[Any] = []
        types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        for name in cls.fieldnames:
            ftype, n = types[name], lengths.get(name, 0)
            if ftype == "char":
                args.append(bytes(rng.randrange(32, 127) for _ in range(max(1, n))))
            elif n:
                args.append([_random_value(rng, ftype) for _ in range(n)])
            else:
                args.append(_random_value(rng, ftype))
        try:
            return cls(*args)
        except Exception:  # a type pymavlink will not build from these values: pick another
            continue


_MESSAGE_CLASSES = [c for c in mavlink2.mavlink_map.values() if c.fieldnames]


@dataclass
class FaultStats:
    """What the relay did and saw (thread-safe through the relay's lock)."""

    forwarded_to_companion: int = 0
    forwarded_to_autopilot: int = 0
    dropped: int = 0
    injected: dict[str, int] = field(default_factory=dict)
    modified: dict[str, int] = field(default_factory=dict)
    #: per stranger fault label: MAVLink messages it received back, by name
    received_by_stranger: dict[str, dict[str, int]] = field(default_factory=dict)


class FaultRelay:
    """UDP relay autopilot <-> companion on loopback that injects a :class:`FaultPlan`.

    The mock autopilot sends to :attr:`autopilot_port` (the relay's); the relay forwards to ``companion_port``
    from its own socket and sends the companion's replies back to the autopilot's address. Strangers (junk,
    other systems, spoofer) use one socket each. ``flight_s()`` gives the flight time in seconds (negative or
    None before the flight: no fault is active then).
    """

    def __init__(self, plan: FaultPlan, companion_port: int, flight_s: Callable[[], float | None],
                 host: str = "127.0.0.1", seed: int = 0) -> None:
        self.plan = plan
        self.host = host
        self.companion = (host, int(companion_port))
        self.flight_s = flight_s
        self.rng = random.Random(seed)
        self.stats = FaultStats()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ap_sock = self._udp()  # faces the autopilot
        self._co_sock = self._udp()  # faces the companion (the "autopilot" it sees)
        self._autopilot_addr: tuple[str, int] | None = None
        self._strangers: dict[str, socket.socket] = {}
        self._stranger_parsers: dict[str, Any] = {}
        for f in plan.of(FaultKind.JUNK, FaultKind.OTHER_SYSTEMS, FaultKind.SPOOFER):
            self._strangers[f.label] = self._udp()
            p = mavlink2.MAVLink(None)
            p.robust_parsing = True
            self._stranger_parsers[f.label] = p
            self.stats.received_by_stranger[f.label] = {}
        self._parse_up = mavlink2.MAVLink(None)  # autopilot -> companion
        self._parse_up.robust_parsing = True
        self._parse_down = mavlink2.MAVLink(None)  # companion -> autopilot
        self._parse_down.robust_parsing = True
        self._encoders: dict[tuple[int, int], _Encoder] = {}
        self._next_due: dict[tuple[str, str], float] = {}
        self._wild_left = {f.label: int(f.params["count"]) for f in plan.of(FaultKind.WILD_SAMPLE)}
        self._last_ap_boot: tuple[int, float] | None = None  # (autopilot time_boot_ms, host time.monotonic())

    def _udp(self) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((self.host, 0))
        s.setblocking(False)
        return s

    @property
    def autopilot_port(self) -> int:
        """The port the mock autopilot must send to."""
        return int(self._ap_sock.getsockname()[1])

    # ---- lifecycle -------------------------------------------------------------------------------
    def start(self) -> FaultRelay:
        self._thread = threading.Thread(target=self._run, name="fault-relay", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for s in (self._ap_sock, self._co_sock, *self._strangers.values()):
            s.close()

    def __enter__(self) -> FaultRelay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _count(self, table: dict[str, int], key: str, n: int = 1) -> None:
        with self._lock:
            table[key] = table.get(key, 0) + n

    # ---- main loop ---------------------------------------------------------------------------------
    def _now_s(self) -> float | None:
        t = self.flight_s()
        return None if t is None or t < 0 else t

    def _active(self, t: float | None, *kinds: FaultKind) -> list[Fault]:
        if t is None:
            return []
        return [f for f in self.plan.faults if f.kind in kinds and f.active(t)]

    def _run(self) -> None:
        socks = [self._ap_sock, self._co_sock, *self._strangers.values()]
        by_fd = {s.fileno(): label for label, s in self._strangers.items()}
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(socks, [], [], 0.005)
            except (OSError, ValueError):
                return
            t = self._now_s()
            for s in ready:
                while True:
                    try:
                        data, addr = s.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break
                    if s is self._ap_sock:
                        self._autopilot_addr = addr
                        self._up(data, t)
                    elif s is self._co_sock:
                        self._down(data, t)
                    else:
                        self._stranger_received(by_fd[s.fileno()], data)
            with contextlib.suppress(OSError):  # the companion is not listening (yet, or any more)
                self._inject(t)

    def _send_companion(self, sock: socket.socket, data: bytes) -> None:
        with contextlib.suppress(OSError):
            sock.sendto(data, self.companion)

    def _up(self, data: bytes, t: float | None) -> None:
        """autopilot -> companion."""
        if self._active(t, FaultKind.LINK_LOSS):
            with self._lock:
                self.stats.dropped += 1
            return
        nan = self._active(t, FaultKind.TELEMETRY_NAN)
        wild = [f for f in self.plan.of(FaultKind.WILD_SAMPLE)
                if t is not None and t >= f.start_s and self._wild_left[f.label] > 0]
        if nan or wild:
            data = self._modify(data, nan, wild)
        self._send_companion(self._co_sock, data)
        with self._lock:
            self.stats.forwarded_to_companion += 1

    def _modify(self, data: bytes, nan: list[Fault], wild: list[Fault]) -> bytes:
        msgs = self._parse_up.parse_buffer(data) or []
        if not msgs:
            return data
        out = []
        changed = False
        for m in msgs:
            mtype = m.get_type()
            if mtype == "ATTITUDE_QUATERNION" and m.get_srcComponent() == 1:
                self._last_ap_boot = (int(m.time_boot_ms), time.monotonic())
            for f in nan:
                if mtype in f.params["messages"]:
                    value = float(f.params["value"])
                    for name, ftype in zip(m.fieldnames, m.fieldtypes, strict=True):
                        if ftype == "float":
                            cur = getattr(m, name)
                            setattr(m, name, [value] * len(cur) if isinstance(cur, list) else value)
                    changed = True
                    self._count(self.stats.modified, f.label)
            for f in wild:
                if mtype == f.params["message"] and self._wild_left[f.label] > 0:
                    for k, v in f.params["fields"].items():
                        setattr(m, k, float(v))
                    self._wild_left[f.label] -= 1
                    changed = True
                    self._count(self.stats.modified, f.label)
                    log.info("fault %s: one %s sent with %s", f.label, mtype, f.params["fields"])
            out.append(repack(m))
        return b"".join(out) if changed else data

    def _down(self, data: bytes, t: float | None) -> None:
        """companion -> autopilot."""
        if self._active(t, FaultKind.LINK_LOSS):
            with self._lock:
                self.stats.dropped += 1
            return
        stranger = self._active(t, FaultKind.TIMESYNC_STRANGER)
        if stranger:
            for m in self._parse_down.parse_buffer(data) or []:
                if m.get_type() == "TIMESYNC" and m.tc1 == 0:  # a request: the stranger answers first
                    for f in stranger:
                        reply = mavlink2.MAVLink_timesync_message(self._stranger_ns(f), m.ts1)
                        self._send_companion(self._co_sock, self._encoder(f).pack(reply))
                        self._count(self.stats.injected, f.label)
        if self._autopilot_addr is not None:
            with contextlib.suppress(OSError):
                self._ap_sock.sendto(data, self._autopilot_addr)
            with self._lock:
                self.stats.forwarded_to_autopilot += 1

    def _stranger_received(self, label: str, data: bytes) -> None:
        for m in self._stranger_parsers[label].parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                with self._lock:
                    table = self.stats.received_by_stranger[label]
                    table[m.get_type()] = table.get(m.get_type(), 0) + 1

    # ---- injection --------------------------------------------------------------------------------
    def _encoder(self, f: Fault, system_id: int | None = None) -> _Encoder:
        key = (system_id or int(f.params.get("system_id", 1)), int(f.params.get("component_id", 1)))
        enc = self._encoders.get(key)
        if enc is None:
            enc = self._encoders[key] = _Encoder(*key)
        return enc

    def _due(self, f: Fault, stream: str, hz: float) -> bool:
        now = time.monotonic()
        key = (f.label, stream)
        due = self._next_due.get(key, 0.0)
        if now < due:
            return False
        self._next_due[key] = max(due + 1.0 / hz, now - 0.5 / hz) if due else now + 1.0 / hz
        return True

    def _stranger_ns(self, f: Fault) -> int:
        """The autopilot's boot time now (from its last ATTITUDE_QUATERNION) shifted by ``shift_s``, in ns."""
        base_ms, at = self._last_ap_boot or (0, time.monotonic())
        now_ns = int((base_ms / 1e3 + time.monotonic() - at) * 1e9)
        return max(1, now_ns + int(f.params["shift_s"] * 1e9))

    def _inject(self, t: float | None) -> None:
        if t is None:
            return
        for f in self.plan.faults:
            if not f.active(t):
                continue
            k = f.kind
            if k is FaultKind.JUNK and self._due(f, "junk", f.params["rate_hz"]):
                n = self.rng.randrange(1, 281)
                data = bytes(self.rng.randrange(256) for _ in range(n))
                if self.rng.random() < 0.25:
                    data = b"\xfd" + data[1:]
                self._strangers[f.label].sendto(data, self.companion)
                self._count(self.stats.injected, f.label)
            elif k is FaultKind.OTHER_SYSTEMS and self._due(f, "msg", f.params["rate_hz"]):
                msg = random_message(self.rng)
                enc = self._encoder(f, self.rng.randrange(2, 251))
                try:
                    data = enc.pack(msg)
                except Exception:  # pymavlink refused these values for this type
                    continue
                self._strangers[f.label].sendto(data, self.companion)
                self._count(self.stats.injected, f.label)
            elif k is FaultKind.SPOOFER:
                self._inject_spoofer(f)
            elif k is FaultKind.ROGUE_COMPONENT:
                self._inject_rogue(f, t)
            elif k is FaultKind.TIMESYNC_STRANGER and self._due(f, "timesync", f.params["rate_hz"]):
                req = mavlink2.MAVLink_timesync_message(0, self._stranger_ns(f))
                self._send_companion(self._co_sock, self._encoder(f).pack(req))
                self._count(self.stats.injected, f.label)

    def _inject_spoofer(self, f: Fault) -> None:
        sock, enc, m = self._strangers[f.label], self._encoder(f), mavlink2
        if self._due(f, "heartbeat", 1.0):
            hb = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0, m.MAV_STATE_ACTIVE, 3)
            sock.sendto(enc.pack(hb), self.companion)
        if self._due(f, "spoof", f.params["rate_hz"]):
            r = self.rng
            vpe = m.MAVLink_vision_position_estimate_message(
                int(time.monotonic() * 1e6), r.uniform(-500, 500), r.uniform(-500, 500), r.uniform(-200, 0),
                r.uniform(-3, 3), r.uniform(-3, 3), r.uniform(-3, 3), [0.01] * 21, 0)
            sock.sendto(enc.pack(vpe), self.companion)
            for target in ((1, 195), (0, 0)):
                cmd = m.MAVLink_command_long_message(target[0], target[1], m.MAV_CMD_REQUEST_MESSAGE, 0,
                                                     m.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
                sock.sendto(enc.pack(cmd), self.companion)
            self._count(self.stats.injected, f.label, 3)

    def _inject_rogue(self, f: Fault, t: float) -> None:
        enc, m, r = self._encoder(f), mavlink2, self.rng
        if self._due(f, "heartbeat", 1.0):
            hb = m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0,
                                             m.MAV_STATE_ACTIVE, 3)
            self._send_companion(self._co_sock, enc.pack(hb))
        if self._due(f, "telemetry", f.params["rate_hz"]):
            boot_ms = int(t * 1e3) + 3_600_000  # its own clock: an hour ahead of the flight's
            q = np.array([r.gauss(0, 1) for _ in range(4)])
            q = q / max(1e-9, float(np.linalg.norm(q)))
            att = m.MAVLink_attitude_quaternion_message(boot_ms, *[float(x) for x in q], r.uniform(-5, 5),
                                                        r.uniform(-5, 5), r.uniform(-5, 5), [0.0] * 4)
            pos = m.MAVLink_local_position_ned_message(boot_ms, r.uniform(-300, 300), r.uniform(-300, 300),
                                                       r.uniform(-150, 0), r.uniform(-40, 40),
                                                       r.uniform(-40, 40), r.uniform(-10, 10))
            self._send_companion(self._co_sock, enc.pack(att))
            self._send_companion(self._co_sock, enc.pack(pos))
            self._count(self.stats.injected, f.label, 2)

    def snapshot(self) -> FaultStats:
        with self._lock:
            s = self.stats
            return FaultStats(s.forwarded_to_companion, s.forwarded_to_autopilot, s.dropped, dict(s.injected),
                              dict(s.modified), {k: dict(v) for k, v in s.received_by_stranger.items()})
