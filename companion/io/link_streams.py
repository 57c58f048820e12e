"""The receive side: telemetry subscriptions (stamped in MAVSDK's callback), rates, origin and params.

The middle layer of :class:`companion.io.mavsdk_link.MavsdkLink`, split verbatim out of that module (issue 24).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import AsyncGenerator, Callable, Sequence
from typing import Any, TypeVar

from companion.core.frames import GeodeticPoint
from companion.core.origin import EkfOrigin
from companion.errors import LinkError
from companion.io.clock import ClockMapper
from companion.io.link_binding import _LinkBinding
from companion.io.link_types import (
    _CLOSED,
    TelemetryRates,
    _f,
    _u16,
)
from companion.io.telemetry import (
    AttitudeSample,
    ConnectionState,
    FlightState,
    GpsFixType,
    GpsInfoSample,
    GpsSample,
    HomeSample,
    ImuSample,
    PositionSample,
)

logger = logging.getLogger(__name__)

T = TypeVar("T")


class _LinkStreams(_LinkBinding):
    """Subscriptions, rates, origin and parameters of :class:`~companion.io.mavsdk_link.MavsdkLink`."""

    # ---- rates ---------------------------------------------------------------------------------
    async def set_rates(self, rates: TelemetryRates) -> dict[str, bool]:
        """Request each non-zero rate; a refusal is logged (PX4 may refuse some) and reported as False."""
        telemetry = self._require()
        loop = asyncio.get_running_loop()
        results: dict[str, bool] = {}
        for key, hz in rates.__dict__.items():
            if hz <= 0:
                continue
            name = key.removesuffix("_hz")
            fn = getattr(telemetry, f"set_rate_{name}")
            try:
                await loop.run_in_executor(None, fn, float(hz))
                results[name] = True
            except Exception as exc:  # TelemetryError(result, ...) from MAVSDK
                logger.warning("autopilot refused set_rate_%s(%g Hz): %s", name, hz, exc)
                results[name] = False
        self.rate_results = results
        return results

    # ---- subscriptions -------------------------------------------------------------------------
    def _offer(self, q: asyncio.Queue[Any], item: Any, stream: str) -> None:
        """Put ``item`` without blocking (runs on the loop); drop the oldest record when full."""
        if q.full():
            try:
                q.get_nowait()
                self.dropped[stream] = self.dropped.get(stream, 0) + 1
            except asyncio.QueueEmpty:
                pass
        q.put_nowait(item)

    async def _stream(
        self,
        stream: str,
        subscribe: Callable[[Callable[[Any, Any], None]], Any],
        unsubscribe: Callable[[Any], None],
        convert: Callable[[Any, int], T | None],
    ) -> AsyncGenerator[T, None]:
        loop = asyncio.get_running_loop()
        q: asyncio.Queue[Any] = asyncio.Queue(maxsize=self.config.queue_size)
        clock = self._clock

        def callback(data: Any, _user_data: Any) -> None:  # MAVSDK's callback thread
            arrival = clock()
            try:
                record = convert(data, arrival)
            except Exception:
                logger.exception("could not convert a %s update", stream)
                return
            if record is None:
                return
            with contextlib.suppress(RuntimeError):  # loop closed while MAVSDK still delivers
                loop.call_soon_threadsafe(self._offer, q, record, stream)

        handle = subscribe(callback)
        self._queues.add(q)
        try:
            while True:
                item = await q.get()
                if item is _CLOSED:
                    return
                yield item
        finally:
            self._queues.discard(q)
            unsubscribe(handle)

    def _outgoing_usec(self, time_usec: int) -> int:
        """An estimate's ``usec`` field: our clock mapped onto the autopilot's (module docstring); our own clock
        before the mapping exists (the autopilot, not synced, then stamps on arrival)."""
        t = self.autopilot_time_usec(time_usec)
        return int(time_usec) if t is None else t

    def _mapped(self, mapper: ClockMapper, autopilot_usec: int, arrival: int) -> int:
        if autopilot_usec > 0:
            return mapper.map(autopilot_usec, arrival)
        return arrival - self.config.latency_usec

    def attitude(self) -> AsyncGenerator[AttitudeSample, None]:
        """ATTITUDE_QUATERNION from the bound autopilot as :class:`AttitudeSample` (time mapped from
        ``time_boot_ms``)."""
        sub, unsub = self._direct_source("ATTITUDE_QUATERNION")
        mapper = ClockMapper(self.config.latency_usec, name="autopilot (ATTITUDE_QUATERNION)")

        def convert(f: dict[str, Any], arrival: int) -> AttitudeSample:
            ts = int(f.get("time_boot_ms") or 0) * 1000
            q = (_f(f, "q1"), _f(f, "q2"), _f(f, "q3"), _f(f, "q4"))
            return AttitudeSample(self._mapped(mapper, ts, arrival), q, ts or None)

        return self._stream("attitude", sub, unsub, convert)

    def position(self) -> AsyncGenerator[PositionSample, None]:
        """LOCAL_POSITION_NED from the bound autopilot as :class:`PositionSample` (time mapped from
        ``time_boot_ms``)."""
        sub, unsub = self._direct_source("LOCAL_POSITION_NED")
        mapper = ClockMapper(self.config.latency_usec, name="autopilot (LOCAL_POSITION_NED)")

        def convert(f: dict[str, Any], arrival: int) -> PositionSample:
            ts = int(f.get("time_boot_ms") or 0) * 1000
            return PositionSample(self._mapped(mapper, ts, arrival), (_f(f, "x"), _f(f, "y"), _f(f, "z")),
                                  (_f(f, "vx"), _f(f, "vy"), _f(f, "vz")), ts or None)

        return self._stream("position", sub, unsub, convert)

    def gps(self) -> AsyncGenerator[GpsSample, None]:
        """GPS_RAW_INT from the bound autopilot as :class:`GpsSample` (time mapped from its ``time_usec``;
        MAVLink's UINT16_MAX "unknown" becomes NaN)."""
        sub, unsub = self._direct_source("GPS_RAW_INT")
        mapper = ClockMapper(self.config.latency_usec, name="autopilot (GPS_RAW_INT)")

        def convert(f: dict[str, Any], arrival: int) -> GpsSample:
            ts = int(f.get("time_usec") or 0)
            return GpsSample(self._mapped(mapper, ts, arrival), _f(f, "lat") * 1e-7, _f(f, "lon") * 1e-7,
                             _f(f, "alt") * 1e-3, _u16(f, "eph", 1e-2), _u16(f, "epv", 1e-2), _u16(f, "vel", 1e-2),
                             _u16(f, "cog", 1e-2), _f(f, "h_acc") * 1e-3, _f(f, "v_acc") * 1e-3, ts or None,
                             int(f.get("fix_type") or 0))

        return self._stream("gps", sub, unsub, convert)

    def gps_info(self) -> AsyncGenerator[GpsInfoSample, None]:
        """Fix type and satellites (GPS_RAW_INT) as :class:`GpsInfoSample`; GPS_FIX_TYPE_STATIC/PPP (7, 8)
        count as a 3D fix."""
        sub, unsub = self._direct_source("GPS_RAW_INT")
        lat = self.config.latency_usec

        def convert(f: dict[str, Any], arrival: int) -> GpsInfoSample:
            fix = int(f.get("fix_type") or 0)
            return GpsInfoSample(arrival - lat, int(f.get("satellites_visible") or 0),
                                 GpsFixType(fix) if fix <= GpsFixType.RTK_FIXED else GpsFixType.FIX_3D)

        return self._stream("gps_info", sub, unsub, convert)

    def imu(self) -> AsyncGenerator[ImuSample, None]:
        """HIGHRES_IMU from the bound autopilot as :class:`ImuSample` (time mapped from its ``time_usec``)."""
        sub, unsub = self._direct_source("HIGHRES_IMU")
        mapper = ClockMapper(self.config.latency_usec, name="autopilot (HIGHRES_IMU)")

        def convert(f: dict[str, Any], arrival: int) -> ImuSample:
            ts = int(f.get("time_usec") or 0)
            return ImuSample(self._mapped(mapper, ts, arrival), (_f(f, "xacc"), _f(f, "yacc"), _f(f, "zacc")),
                             (_f(f, "xgyro"), _f(f, "ygyro"), _f(f, "zgyro")),
                             (_f(f, "xmag"), _f(f, "ymag"), _f(f, "zmag")), _f(f, "temperature"), ts or None)

        return self._stream("imu", sub, unsub, convert)

    def reset_counter(self) -> AsyncGenerator[tuple[int, int], None]:
        """ODOMETRY's ``reset_counter`` from the bound autopilot as (arrival time µs less latency, counter): PX4
        changes it at every EKF position or yaw reset (LOCAL_POSITION_NED carries none)."""
        sub, unsub = self._direct_source("ODOMETRY")
        lat = self.config.latency_usec

        def convert(f: dict[str, Any], arrival: int) -> tuple[int, int]:
            return arrival - lat, int(f.get("reset_counter") or 0)

        return self._stream("reset_counter", sub, unsub, convert)

    def home(self) -> AsyncGenerator[HomeSample, None]:
        """HOME_POSITION from the bound autopilot as :class:`HomeSample` (lat/lon degrees, AMSL altitude)."""
        sub, unsub = self._direct_source("HOME_POSITION")

        def convert(f: dict[str, Any], arrival: int) -> HomeSample | None:
            lat, lon, alt = _f(f, "latitude") * 1e-7, _f(f, "longitude") * 1e-7, _f(f, "altitude") * 1e-3
            if not all(math.isfinite(x) for x in (lat, lon, alt)):
                return None
            return HomeSample(lat, lon, alt, arrival)

        return self._stream("home", sub, unsub, convert)

    def origin(self) -> AsyncGenerator[EkfOrigin, None]:
        """GPS_GLOBAL_ORIGIN from the bound autopilot as :class:`~companion.core.origin.EkfOrigin` (its EKF origin:
        PX4 sends it when the origin is set or changes, and on request, :meth:`request_origin`)."""
        sub, unsub = self._direct_source("GPS_GLOBAL_ORIGIN")

        def convert(f: dict[str, Any], arrival: int) -> EkfOrigin | None:
            lat, lon, alt = _f(f, "latitude") * 1e-7, _f(f, "longitude") * 1e-7, _f(f, "altitude") * 1e-3
            if not all(math.isfinite(x) for x in (lat, lon, alt)) or not (-90 <= lat <= 90 and -180 <= lon <= 180):
                logger.warning("GPS_GLOBAL_ORIGIN ignored: not a position (%r, %r, %r)", lat, lon, alt)
                return None
            ts = int(f.get("time_usec") or 0)
            return EkfOrigin(GeodeticPoint(lat, lon, alt), arrival, ts or None)

        return self._stream("origin", sub, unsub, convert)

    def request_origin(self) -> None:
        """Ask the autopilot for GPS_GLOBAL_ORIGIN (MAV_CMD_REQUEST_MESSAGE through MAVSDK's telemetry plugin, which
        retries); the answer arrives on :meth:`origin` (from the bound autopilot only). Returns at once."""
        tel = self._require()

        def done(result: Any, _origin: Any, _user_data: Any) -> None:  # MAVSDK's callback thread
            if getattr(result, "name", "SUCCESS") != "SUCCESS":
                logger.debug("GPS_GLOBAL_ORIGIN request: %s", getattr(result, "name", result))

        tel.get_gps_global_origin_async(done)

    async def read_params(self, names: Sequence[str], timeout_s: float = 3.0) -> dict[str, float | None]:
        """The autopilot's parameters ``names`` (MAVSDK's param plugin: PARAM_REQUEST_READ, INT32 as PX4 encodes
        it), each as a number or None when it could not be read (unknown name, no answer within ``timeout_s``)."""
        if self._system is None:
            raise LinkError("autopilot link is not connected")
        from mavsdk.plugins.param import Param

        plugin = Param(self._system._system)
        loop = asyncio.get_running_loop()
        out: dict[str, float | None] = {}

        def read(name: str) -> float | None:
            for getter in (plugin.get_param_int, plugin.get_param_float):
                try:
                    return float(getter(name))
                except Exception as exc:  # ParamError(WRONG_TYPE | TIMEOUT | ...): try the other type, then give up
                    if "WRONG_TYPE" not in str(exc):
                        logger.debug("param %s not read: %s", name, exc)
                        return None
            return None

        try:
            for name in names:
                try:
                    out[name] = await asyncio.wait_for(loop.run_in_executor(None, read, name), timeout_s)
                except TimeoutError:
                    out[name] = None
        finally:
            plugin.destroy()
        return out

    @property
    def autopilot_kind(self) -> str | None:
        """"PX4" or "ARDUPILOTMEGA": what the bound autopilot's HEARTBEAT says; None before binding."""
        return self._autopilot_kind

    async def flight_state(self) -> AsyncGenerator[FlightState, None]:
        """Armed, in-air and flight mode combined; yields once all three are known, then on every change."""
        tel = self._require()
        from mavsdk.plugins.telemetry import FlightMode

        latest: dict[str, Any] = {}
        merged: asyncio.Queue[Any] = asyncio.Queue(maxsize=self.config.queue_size)
        self._queues.add(merged)

        async def pump(key: str, gen: AsyncGenerator[Any, None]) -> None:
            async for value in gen:
                self._offer(merged, (key, value), "flight_state")

        def plain(key: str) -> Callable[[Any, int], tuple[Any, int]]:
            return lambda v, arrival: (v, arrival)

        sources = {
            "armed": self._stream("armed", tel.subscribe_armed, tel.unsubscribe_armed, plain("armed")),
            "in_air": self._stream("in_air", tel.subscribe_in_air, tel.unsubscribe_in_air, plain("in_air")),
            "flight_mode": self._stream("flight_mode", tel.subscribe_flight_mode, tel.unsubscribe_flight_mode,
                                        plain("flight_mode")),
        }
        tasks = [asyncio.ensure_future(pump(k, g)) for k, g in sources.items()]
        last: FlightState | None = None
        try:
            while True:
                item = await merged.get()
                if item is _CLOSED:
                    return
                key, (value, arrival) = item
                latest[key] = value
                if len(latest) < 3:
                    continue
                mode = latest["flight_mode"]
                name = FlightMode(int(mode)).name if int(mode) in FlightMode._value2member_map_ else str(mode)
                state = FlightState(bool(latest["armed"]), bool(latest["in_air"]), name,
                                    arrival - self.config.latency_usec)
                if last is None or (state.armed, state.in_air, state.flight_mode) != (
                        last.armed, last.in_air, last.flight_mode):
                    last = state
                    yield state
        finally:
            self._queues.discard(merged)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for g in sources.values():
                await g.aclose()

    async def connection(self) -> AsyncGenerator[ConnectionState, None]:
        """MAVSDK's heartbeat-based connection state: the current state first, then every change
        (MAVSDK declares the autopilot lost after about 3 s without a HEARTBEAT)."""
        if self._system is None:
            raise LinkError("autopilot link is not connected")
        raw = self._system._system
        changes = self._stream("connection", raw.subscribe_is_connected, raw.unsubscribe_is_connected,
                               lambda c, arrival: ConnectionState(arrival, bool(c)))
        try:
            last = ConnectionState(self._clock(), bool(raw.is_connected()))
            yield last
            async for state in changes:
                if state.connected != last.connected:
                    last = state
                    yield state
        finally:
            await changes.aclose()
