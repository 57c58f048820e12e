"""Binding to the autopilot component: HEARTBEAT, TIMESYNC (the autopilot's clock), trust, MAVLink direct.

The lower layer of :class:`companion.io.mavsdk_link.MavsdkLink`, split verbatim out of that module (issue 24);
see its docstring for TIMESYNC and whom the telemetry comes from.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from companion.errors import LinkError, ValidationError
from companion.io.clock import ClockMapper, monotonic_usec
from companion.io.link_types import (
    AUTOPILOT_TYPES,
    LinkConfig,
    LinkTrust,
    claims_autopilot,
)
from companion.io.mavlink_gate import UdpGate

logger = logging.getLogger(__name__)


class _LinkBinding:
    """State, HEARTBEAT binding, TIMESYNC and trust of :class:`~companion.io.mavsdk_link.MavsdkLink`."""

    def __init__(self, config: LinkConfig | None = None, *, clock: Callable[[], int] = monotonic_usec) -> None:
        self.config = config or LinkConfig()
        self._clock = clock
        self._mavsdk: Any = None
        self._system: Any = None
        self._telemetry: Any = None
        self._mocap: Any = None
        self._server_utility: Any = None
        self._direct: Any = None  # mavsdk.plugins.mavlink_direct.MavlinkDirect
        self.gate: UdpGate | None = None
        self._watch_handles: list[Any] = []
        self._queues: set[asyncio.Queue[Any]] = set()
        self.dropped: dict[str, int] = {}
        self.rate_results: dict[str, bool] = {}
        # who we hear (written in MAVSDK's callback threads, read by trust())
        self._trust_lock = threading.Lock()
        self._bound: tuple[int, int] | None = None
        self._bound_event = threading.Event()
        self._autopilot_kind: str | None = None
        self._last_heard: int | None = None
        self._last_heartbeat: int | None = None
        self._foreign: dict[str, int] = {}
        self._rogues: list[tuple[int, int]] = []
        self._stranger_ts: int | None = None
        self._stranger_ts_from: tuple[int, int] | None = None
        self._genuine_ts: int | None = None
        # the autopilot's clock (offset and rate) from its TIMESYNC messages; fed in MAVSDK's callback thread,
        # read at send time on the loop: see the module docstring
        self._ap_clock = ClockMapper(self.config.latency_usec, name="autopilot (TIMESYNC)",
                                     min_rate_span_usec=1_000_000)  # answered once a second of rate is fitted
        self._ap_clock_lock = threading.Lock()
        self.timesync_answers_sent = 0

    def _require(self) -> Any:
        if self._telemetry is None:
            raise LinkError("autopilot link is not connected")
        return self._telemetry

    # ---- binding to the autopilot component ------------------------------------------------------
    async def _find_system(self, deadline: float) -> Any:
        """The configured autopilot system (or MAVSDK's first autopilot), None at the deadline."""
        assert self._mavsdk is not None
        want = self.config.autopilot_system_id
        if want == 0:
            return await self._mavsdk.first_autopilot(timeout_s=max(0.1, deadline - time.monotonic()))
        while time.monotonic() < deadline:
            for system in await self._mavsdk.get_systems():
                if await system.get_system_id() == want and await system.has_autopilot():
                    return system
            await asyncio.sleep(0.05)
        return None

    def _is_bound(self, m: Any) -> bool:
        """Whether raw message ``m`` comes from the bound autopilot; counts (and logs once) the others."""
        ids = (int(m.system_id), int(m.component_id))
        if ids == self._bound:
            self._last_heard = self._clock()
            return True
        key = f"{ids[0]}/{ids[1]} {m.message_name}"
        with self._trust_lock:
            n = self._foreign.get(key, 0) + 1
            self._foreign[key] = n
        if n == 1:
            logger.warning("ignoring %s from %d/%d: not the autopilot %s (counted in LinkTrust.foreign)",
                           m.message_name, ids[0], ids[1], f"{self._bound[0]}/{self._bound[1]}" if self._bound else "-")
        return False

    def _on_heartbeat(self, m: Any, _user_data: Any) -> None:  # MAVSDK's callback thread
        arrival = self._clock()
        ids = (int(m.system_id), int(m.component_id))
        try:
            fields = json.loads(m.fields_json)
        except ValueError:
            return
        if self._bound is None:
            want = self.config.autopilot_component_id
            if claims_autopilot(fields) and (want == 0 or ids[1] == want):
                self._bound = ids
                self._autopilot_kind = AUTOPILOT_TYPES[int(fields["autopilot"])]
                self._bound_event.set()
                logger.info("bound to autopilot %d/%d (%s, MAV_TYPE %d)", ids[0], ids[1],
                            AUTOPILOT_TYPES[int(fields["autopilot"])], int(fields["type"]))
            return
        if self._is_bound(m):
            self._last_heartbeat = arrival
            if self.config.timesync:  # ask the autopilot's time once per HEARTBEAT (1 Hz on PX4)
                self._send_timesync(0, arrival * 1000)
        elif claims_autopilot(fields) and ids not in self._rogues:
            with self._trust_lock:
                self._rogues.append(ids)
            logger.warning("component %d/%d claims to be an autopilot too: ignored", *ids)

    def _on_timesync(self, m: Any, _user_data: Any) -> None:  # MAVSDK's callback thread
        arrival = self._clock()
        try:
            fields = json.loads(m.fields_json)
            tc1, ts1 = int(fields.get("tc1", 0)), int(fields.get("ts1", 0))
        except (ValueError, TypeError, AttributeError):
            return
        if self._bound is None:
            return
        if self._is_bound(m):
            remote_ns = tc1 if tc1 != 0 else ts1  # an answer: its time in tc1; a request: in ts1
            if remote_ns > 0:
                with self._ap_clock_lock:
                    self._ap_clock.map(remote_ns // 1000, arrival)
            if tc1 != 0:
                self._genuine_ts = arrival
            elif ts1 > 0 and self.config.timesync:  # a request: answer on the mapped clock, once its rate is
                # measured (a clock assumed at rate 1 first, then corrected, would teach the autopilot's
                # TIMESYNC filter a skew it then unlearns for seconds)
                with self._ap_clock_lock:
                    fitted = self._ap_clock.rate_fitted
                now = self.autopilot_time_usec(self._clock()) if fitted else None
                if now is not None:
                    self._send_timesync(now * 1000, ts1)
                    self.timesync_answers_sent += 1
        elif tc1 != 0:  # an answer from someone else: never in the mapping, reported (LinkTrust.timesync_suspect)
            with self._trust_lock:
                first = self._stranger_ts_from is None
                self._stranger_ts, self._stranger_ts_from = arrival, (int(m.system_id), int(m.component_id))
            if first:
                logger.warning("TIMESYNC answer from %d/%d, not the autopilot: ignored; reported as suspect "
                               "until the autopilot's next answer", *self._stranger_ts_from)

    def _send_timesync(self, tc1_ns: int, ts1_ns: int) -> None:
        """TIMESYNC to the bound autopilot through mavlink_direct (MAVSDK's callback thread or the loop)."""
        direct = self._direct
        if direct is None or self._telemetry is None or not self.connected:  # not before connect() bound it
            return
        from mavsdk.plugins.mavlink_direct import MavlinkDirectError, MavlinkMessage

        bound = self._bound or (0, 0)
        # zero fields are left out: the message's default, and MAVSDK's JSON setter logs a failure for a 0
        # written to an int64 field
        fields = json.dumps({k: v for k, v in (("tc1", int(tc1_ns)), ("ts1", int(ts1_ns)),
                                               ("target_system", bound[0]), ("target_component", bound[1])) if v})
        try:
            direct.send_message(MavlinkMessage("TIMESYNC", 0, 0, bound[0], bound[1], fields))
        except MavlinkDirectError as exc:
            logger.warning("TIMESYNC not sent: %s", exc)

    def autopilot_time_usec(self, time_usec: int) -> int | None:
        """Our clock (µs) -> the autopilot's (µs since its boot) by the TIMESYNC-fitted offset and rate, or None
        before the autopilot's first TIMESYNC message (module docstring)."""
        with self._ap_clock_lock:
            t = self._ap_clock.to_remote(int(time_usec))
        return t if t is not None and t > 0 else None

    @property
    def autopilot_clock(self) -> tuple[float | None, int | None]:
        """(rate, offset µs) of the autopilot's clock as the link's TIMESYNC mapper estimates it."""
        with self._ap_clock_lock:
            return self._ap_clock.rate, self._ap_clock.offset_usec

    def set_system_status(self, mav_state: int) -> bool:
        """The ``system_status`` (MAV_STATE: 3 STANDBY, 4 ACTIVE, ...) our HEARTBEAT reports from now on.

        MAVSDK's own HEARTBEAT always says 0 (MAV_STATE_UNINIT) and its API cannot change it; the app's gate
        (:mod:`companion.io.mavlink_gate`: udpin/udpout, tcpin/tcpout and serial URLs), which carries every byte MAVSDK
        sends, rewrites the field. Without the gate (``[connection.gate] enabled = false``) MAVSDK's 0 goes out:
        returns False then.
        """
        if not 0 <= int(mav_state) <= 8:
            raise ValidationError(f"MAV_STATE must be within 0..8, got {mav_state}")
        if self.gate is None:
            return False
        self.gate.system_status = int(mav_state)
        return True

    def trust(self) -> LinkTrust:
        """Who the link hears now (see :class:`LinkTrust`)."""
        with self._trust_lock:
            return LinkTrust(self._bound, self._last_heard, self._last_heartbeat, dict(self._foreign),
                             tuple(self._rogues), self._stranger_ts, self._stranger_ts_from, self._genuine_ts)

    def _direct_source(self, message: str) -> tuple[Callable[[Callable[[Any, Any], None]], Any], Callable[[Any], None]]:
        """(subscribe, unsubscribe) of ``message`` from the bound autopilot only, as a dict of its fields."""
        if self._direct is None or self._bound is None:
            raise LinkError("autopilot link is not connected")
        direct = self._direct

        def subscribe(callback: Callable[[Any, Any], None]) -> Any:
            def filtered(m: Any, user_data: Any) -> None:
                if not self._is_bound(m):
                    return
                try:
                    fields = json.loads(m.fields_json)
                except ValueError:
                    logger.warning("unreadable %s fields from the autopilot: %.80r", message, m.fields_json)
                    return
                callback(fields, user_data)

            return direct.subscribe_message(message, filtered)

        return subscribe, direct.unsubscribe_message

    @property
    def connected(self) -> bool:
        return self._system is not None and bool(self._system._system.is_connected())
