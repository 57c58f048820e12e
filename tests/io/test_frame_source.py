"""Frame sources: the SITL TCP stream protocol (incl. malformed input) and OpenCV video files."""

from __future__ import annotations

import asyncio
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.errors import ConfigError, LinkError
from companion.io.frame_source import (
    LatestFrame,
    OpenCvFrameSource,
    SourceKind,
    TcpFrameSource,
    encode_frame_message,
    parse_header,
    parse_source_kind,
)


def _jpeg(value: int) -> bytes:
    img = np.full((24, 32, 3), value, np.uint8)
    img[4:8, 4:8] = 255 - value
    return cv2.imencode(".jpg", img)[1].tobytes()


def test_latest_frame_keeps_only_the_newest():
    from companion.io.frame_source import Frame

    slot = LatestFrame()
    for i in range(5):
        slot.put(Frame(i, i, np.zeros((2, 2, 3), np.uint8)))
    f = slot.take()
    assert f is not None and f.seq == 4 and slot.dropped == 4 and slot.take() is None


@pytest.mark.parametrize(
    "header,match",
    [
        (b"not json", "not JSON"),
        (b'{"v": 2}', "version"),
        (b'{"v": 1, "time_usec": -5, "seq": 0, "size": 10, "encoding": "jpeg"}', "time_usec"),
        (b'{"v": 1, "time_usec": 5, "seq": 0, "size": 10, "encoding": "png"}', "encoding"),
    ],
)
def test_bad_headers_are_named(header: bytes, match: str):
    with pytest.raises(LinkError, match=match):
        parse_header(header, "tcp://x:1")


def test_tcp_stream_delivers_frames_and_survives_garbage():
    async def main() -> tuple[list[int], int]:
        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            writer.write(encode_frame_message(1000, 0, _jpeg(10), 32, 24, {"k": 1}))
            # a corrupt message: a header promising a JPEG that is not one
            bad = b'{"v": 1, "time_usec": 2000, "seq": 1, "size": 4, "encoding": "jpeg"}'
            writer.write(struct.pack(">I", len(bad)) + bad + b"\x00\x01\x02\x03")
            await writer.drain()
            writer.close()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        slot = LatestFrame()
        src = TcpFrameSource(f"tcp://127.0.0.1:{port}", slot, reconnect_s=0.05)
        task = asyncio.create_task(src.run())
        seen: list[int] = []
        for _ in range(100):
            f = await slot.wait(0.05)
            if f is not None:
                seen.append(f.time_usec)
                assert f.rgb.shape == (24, 32, 3) and f.meta == {"k": 1}
            if src.errors >= 1 and seen:
                break
        task.cancel()
        server.close()
        return seen, src.errors

    seen, errors = asyncio.run(main())
    assert seen[0] == 1000 and errors >= 1  # the good frame arrived, the bad one was counted, no crash


def test_bad_sitl_url():
    with pytest.raises(ConfigError, match="tcp://HOST:PORT"):
        TcpFrameSource("udp://127.0.0.1", LatestFrame())
    with pytest.raises(ConfigError, match="camera.source"):
        parse_source_kind("webcam")


def test_video_file_source_stamps_and_paces(tmp_path: Path):
    path = tmp_path / "v.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (32, 24))
    for i in range(10):
        vw.write(np.full((24, 32, 3), i * 20, np.uint8))
    vw.release()
    slot = LatestFrame()
    src = OpenCvFrameSource(SourceKind.FILE, str(path), slot)
    frames = []
    src.start()
    try:
        for _ in range(200):
            f = slot.take()
            if f is not None:
                frames.append(f)
            if len(frames) >= 3 or (src._thread is not None and not src._thread.is_alive()):
                break
            asyncio.run(asyncio.sleep(0.01))
    finally:
        src.stop()
    assert frames and frames[0].rgb.shape == (24, 32, 3)
    t = [f.time_usec for f in frames]
    assert t == sorted(t)


def test_missing_device_is_a_config_error():
    with pytest.raises(ConfigError, match="cannot open"):
        OpenCvFrameSource(SourceKind.FILE, "/nonexistent/video.mp4", LatestFrame())
