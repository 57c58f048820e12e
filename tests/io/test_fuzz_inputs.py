"""Fuzz (hypothesis) of what comes in from outside: MAVLink telemetry and camera frames.

MAVLink: the link's real conversion of each raw message (``MavsdkLink.attitude()`` ... take the autopilot's
fields as libmav's JSON gives them: numbers, or null for a non-finite float), then the app's gate, smoother and
buffer (:class:`~companion.app.telemetry_intake.TelemetryIntake`), ``covariance_21`` and the
:class:`~companion.io.clock.ClockMapper`. Frames: the SITL stream's header parser and the JPEG decoder, on
random bytes and on real JPEGs cut and flipped, and a few random streams through the real TCP frame source.

The properties: nothing raises but the package's own errors (``ValidationError`` / ``LinkError``), and nothing
non-finite comes out (a pose the buffer returns, a covariance, a mapped time, a decoded image).
Together 10,040 examples holding more than 3 x 10^4 inputs (a telemetry example is up to 12 messages, a
clock one up to 60 time stamps), in a few tens of seconds.
"""

from __future__ import annotations

import asyncio
import math
import struct
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.app.telemetry_intake import TelemetryIntake
from companion.core.telemetry_filter import PositionSmoother
from companion.errors import LinkError, ValidationError
from companion.io.clock import ClockMapper
from companion.io.frame_source import (
    HEADER_LEN,
    LatestFrame,
    TcpFrameSource,
    decode_jpeg,
    encode_frame_message,
    parse_header,
)
from companion.io.mavsdk_link import LinkConfig, MavsdkLink, covariance_21
from companion.io.telemetry import AttitudeSample, PositionSample, TelemetryBuffer


def fuzz(n: int) -> Any:
    return settings(max_examples=n, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ---- MAVLink ----------------------------------------------------------------------------------------
#: a float field as libmav's JSON carries it: a float32 value, or null (how it writes NaN/inf); NaN and inf as
#: well, in case another binding passes them through
floats32 = st.one_of(st.floats(width=32), st.none())
uint32 = st.integers(0, 2**32 - 1)
uint64 = st.integers(0, 2**64 - 1)


def _converters() -> dict[str, Any]:
    """The link's own per-message conversions, taken from a link that is never connected."""
    link = MavsdkLink(LinkConfig(url="udpin://127.0.0.1:14540", latency_usec=2000), clock=lambda: 1)
    link._direct_source = lambda message: (None, None)  # type: ignore[method-assign,assignment,return-value]
    link._stream = lambda name, sub, unsub, convert: convert  # type: ignore[method-assign,assignment,misc]
    return {"attitude": link.attitude(), "position": link.position(), "gps": link.gps(), "imu": link.imu(),
            "gps_info": link.gps_info(), "home": link.home(), "reset_counter": link.reset_counter()}


attitude_fields = st.fixed_dictionaries({"time_boot_ms": uint32}, optional={
    "q1": floats32, "q2": floats32, "q3": floats32, "q4": floats32})
position_fields = st.fixed_dictionaries({"time_boot_ms": uint32}, optional={
    k: floats32 for k in ("x", "y", "z", "vx", "vy", "vz")})
gps_fields = st.fixed_dictionaries({"time_usec": uint64}, optional={
    "lat": st.integers(-(2**31), 2**31 - 1), "lon": st.integers(-(2**31), 2**31 - 1),
    "alt": st.integers(-(2**31), 2**31 - 1), "eph": st.integers(0, 65535), "epv": st.integers(0, 65535),
    "vel": st.integers(0, 65535), "cog": st.integers(0, 65535), "h_acc": uint32, "v_acc": uint32,
    "fix_type": st.integers(0, 255), "satellites_visible": st.integers(0, 255)})
imu_fields = st.fixed_dictionaries({"time_usec": uint64}, optional={
    k: floats32 for k in ("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro", "xmag", "ymag", "zmag", "temperature")})


def _finite_pose(buf: TelemetryBuffer, t: int) -> None:
    look = buf.pose_at(t)
    if look.ok:
        assert look.T_world_body is not None
        assert np.all(np.isfinite(look.T_world_body.as_matrix()))
        if look.vel_ned_m_s is not None:
            assert all(math.isfinite(v) for v in look.vel_ned_m_s)


@fuzz(1500)
@given(st.lists(st.one_of(st.tuples(st.just("attitude"), attitude_fields),
                          st.tuples(st.just("position"), position_fields)), min_size=1, max_size=12),
       st.lists(st.integers(0, 200_000), min_size=12, max_size=12))
def test_telemetry_through_the_link_conversion_gate_and_buffer(msgs: list[tuple[str, dict]], gaps: list[int]) -> None:
    conv = _converters()
    buf = TelemetryBuffer()
    intake = TelemetryIntake(buf, PositionSmoother(), clock=lambda: 10**9)
    arrival = 10**9
    for (kind, fields), gap in zip(msgs, gaps, strict=False):
        arrival += gap
        rec = conv[kind](fields, arrival)
        assert isinstance(rec.time_usec, int)
        if isinstance(rec, AttitudeSample):
            intake.on_attitude(rec)
        else:
            assert isinstance(rec, PositionSample)
            intake.on_position(rec)
        _finite_pose(buf, arrival - 2000)
        decision = intake.guard(arrival)
        if decision.inflation_6x6 is not None:
            assert np.all(np.isfinite(decision.inflation_6x6))


@fuzz(2000)
@given(st.one_of(st.tuples(st.just("gps"), gps_fields), st.tuples(st.just("imu"), imu_fields),
                 st.tuples(st.just("gps_info"), gps_fields),
                 st.tuples(st.just("home"), st.fixed_dictionaries({}, optional={
                     "latitude": st.integers(-(2**31), 2**31 - 1), "longitude": st.integers(-(2**31), 2**31 - 1),
                     "altitude": st.integers(-(2**31), 2**31 - 1)})),
                 st.tuples(st.just("reset_counter"), st.fixed_dictionaries({}, optional={
                     "reset_counter": st.integers(0, 255)}))))
def test_other_messages_convert_without_crashing(msg: tuple[str, dict]) -> None:
    kind, fields = msg
    rec = _converters()[kind](fields, 10**9)
    buf = TelemetryBuffer()
    if rec is not None and not isinstance(rec, tuple):
        buf.add(rec)  # IMU/GPS/home records are stored as they are; none may break the buffer
    _finite_pose(buf, 10**9)


@fuzz(1500)
@given(st.one_of(
    st.none(),
    st.lists(st.floats(), min_size=0, max_size=40),
    st.lists(st.lists(st.floats(allow_nan=True), min_size=6, max_size=6), min_size=6, max_size=6),
))
def test_covariance_21_is_finite_or_refused(cov: Any) -> None:
    try:
        out = covariance_21("fuzz", cov)
    except ValidationError:
        return
    assert len(out) in (1, 21)
    if len(out) == 21:
        assert all(math.isfinite(x) for x in out)
    else:
        assert cov is None and math.isnan(out[0])


@fuzz(1000)
@given(st.lists(st.tuples(uint32, st.integers(0, 10**7)), min_size=1, max_size=60))
def test_clock_mapper_on_any_timestamps(samples: list[tuple[int, int]]) -> None:
    m = ClockMapper(latency_usec=1000)
    arrival = 10**12
    for remote_ms, gap in samples:
        arrival += gap
        mapped = m.map(remote_ms * 1000, arrival)
        assert isinstance(mapped, int) and mapped <= arrival - 1000
        assert m.rate is not None and math.isfinite(m.rate) and 0.8 <= m.rate <= 1.25


# ---- frames -----------------------------------------------------------------------------------------
def _jpeg(w: int = 64, h: int = 48) -> bytes:
    img = np.zeros((h, w, 3), np.uint8)
    cv2.circle(img, (w // 2, h // 2), min(w, h) // 3, (200, 120, 40), -1)
    return bytes(cv2.imencode(".jpg", img)[1].tobytes())


JPEG = _jpeg()


@fuzz(2000)
@given(st.one_of(
    st.binary(max_size=600),
    st.tuples(st.integers(0, len(JPEG)), st.lists(st.tuples(st.integers(0, len(JPEG) - 1), st.integers(0, 255)),
                                                   max_size=8)).map(
        lambda cut: bytes(_mutate(JPEG, *cut))),
))
def test_decode_jpeg_gives_an_image_or_a_link_error(data: bytes) -> None:
    try:
        rgb = decode_jpeg(data, "fuzz")
    except LinkError:
        return
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.size > 0


def _mutate(data: bytes, cut: int, flips: list[tuple[int, int]]) -> bytearray:
    b = bytearray(data)
    for i, v in flips:
        b[i] = v
    return b[:cut] if cut > 0 else b


json_scalars = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(), st.text(max_size=8))
headers = st.one_of(
    st.binary(max_size=200),
    st.dictionaries(st.sampled_from(["v", "time_usec", "seq", "size", "encoding", "width", "height", "meta"]),
                    json_scalars, max_size=8).map(lambda d: __import__("json").dumps(d).encode()),
    st.fixed_dictionaries({"v": st.just(1), "time_usec": json_scalars, "seq": json_scalars, "size": json_scalars,
                           "encoding": st.sampled_from(["jpeg", "raw", None])}).map(
        lambda d: __import__("json").dumps(d).encode()),
)


@fuzz(2000)
@given(headers)
def test_parse_header_gives_a_valid_header_or_a_link_error(raw: bytes) -> None:
    try:
        h = parse_header(raw, "fuzz")
    except LinkError:
        return
    for k in ("time_usec", "seq", "size"):
        assert isinstance(h[k], int) and h[k] >= 0


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(
    st.binary(min_size=1, max_size=64),
    st.tuples(st.integers(0, 10**12), st.integers(0, 10**6), st.sampled_from([JPEG, JPEG[:100], b"\xff\xd8junk"])).map(
        lambda t: encode_frame_message(t[0], t[1], t[2], 64, 48, {"note": "fuzz"})),
    headers.map(lambda raw: HEADER_LEN.pack(len(raw)) + raw),
    st.just(struct.pack("<I", 2**31)),
), min_size=1, max_size=5))
def test_tcp_frame_source_survives_any_stream(chunks: list[bytes]) -> None:
    """Random streams through the real TCP frame source: it never raises, and only decodable frames reach the
    slot (good frames are sent after the junk, on a new connection, and must arrive)."""
    good = encode_frame_message(123, 7, JPEG, 64, 48, {})

    async def main() -> None:
        conns = 0

        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            nonlocal conns
            conns += 1
            writer.write(b"".join(chunks) if conns == 1 else good)
            await writer.drain()
            writer.close()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        slot = LatestFrame()
        src = TcpFrameSource(f"tcp://127.0.0.1:{port}", slot, reconnect_s=0.0)
        task = asyncio.ensure_future(src.run())
        frame = None
        for _ in range(200):
            await asyncio.sleep(0.005)
            f = slot.take()
            while f is not None:
                assert f.rgb.dtype == np.uint8 and f.rgb.size > 0 and f.time_usec >= 0
                frame = f
                f = slot.take()
            if frame is not None and frame.seq == 7 and conns >= 2:
                break
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        server.close()
        await server.wait_closed()
        assert frame is not None and frame.seq == 7

    asyncio.run(main())
