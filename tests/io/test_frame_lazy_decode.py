"""The SITL stream's frames are decoded by whoever reads ``Frame.rgb`` (the pipeline's worker), not on arrival:
the arrival check reads the JPEG's headers only, a frame the slot replaces is never decoded, and the image read
later is the one the stream sent."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np
import pytest

from companion.errors import LinkError
from companion.io.frame_source import (
    Frame,
    LatestFrame,
    TcpFrameSource,
    decode_jpeg,
    encode_frame_message,
    jpeg_size_px,
)


def _jpeg(value: int, w: int = 32, h: int = 24, progressive: bool = False) -> bytes:
    img = np.full((h, w, 3), value, np.uint8)
    img[4:8, 4:8] = 255 - value
    params = [cv2.IMWRITE_JPEG_PROGRESSIVE, 1] if progressive else []
    return cv2.imencode(".jpg", img, params)[1].tobytes()


@pytest.mark.parametrize("progressive", [False, True])
def test_jpeg_size_reads_the_frame_header(progressive: bool) -> None:
    assert jpeg_size_px(_jpeg(10, 64, 48, progressive)) == (64, 48)


@pytest.mark.parametrize("cut", [b"", b"\xff\xd8junk", b"\xff\xd8\xff\xd9", b"\x00" * 40])
def test_jpeg_size_refuses_what_is_not_a_whole_jpeg(cut: bytes) -> None:
    assert jpeg_size_px(cut) is None
    good = _jpeg(10)
    assert jpeg_size_px(good[:100]) is None  # truncated: no end-of-image marker
    assert jpeg_size_px(good[:20] + good[-2:]) is None  # segments cut short before the frame header


def test_frame_decodes_on_first_read_only() -> None:
    data = _jpeg(40)
    f = Frame(7, 3, None, data, {"k": 1})
    assert not f.decoded
    rgb = f.rgb
    assert f.decoded and f.rgb is rgb and np.array_equal(rgb, decode_jpeg(data, "x")) and rgb.shape == (24, 32, 3)
    bad = Frame(8, 4, None, data[:-40] + b"\x00" * 38 + b"\xff\xd9")  # headers whole, the scan zeroed
    try:
        img = bad.rgb  # OpenCV may decode a damaged scan into some image; if not, a one-line LinkError
    except LinkError as exc:
        assert "frame 4" in str(exc)
    else:
        assert img.shape == (24, 32, 3)
    with pytest.raises(ValueError, match="frame 5"):
        Frame(9, 5, None, None)


def test_stream_frames_arrive_undecoded_and_replaced_ones_are_never_decoded() -> None:
    frames = [_jpeg(10 * k) for k in range(5)]

    async def main() -> tuple[LatestFrame, Frame | None, int]:
        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            writer.write(b"".join(encode_frame_message(1000 + k, k, j, 32, 24, {}) for k, j in enumerate(frames)))
            await writer.drain()
            await asyncio.sleep(1.0)
            writer.close()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        slot = LatestFrame()
        puts: list[Frame] = []
        put = slot.put

        def spy(frame: Frame) -> None:
            puts.append(frame)
            put(frame)

        slot.put = spy  # type: ignore[method-assign]
        src = TcpFrameSource(f"tcp://127.0.0.1:{port}", slot, reconnect_s=0.05)
        task = asyncio.create_task(src.run())
        for _ in range(200):
            if slot.received >= 5:
                break
            await asyncio.sleep(0.01)
        newest = slot.take()
        task.cancel()
        server.close()
        assert all(not f.decoded for f in puts)  # nothing decoded on arrival
        return slot, newest, src.errors

    slot, newest, errors = asyncio.run(main())
    assert errors == 0 and slot.received == 5 and newest is not None and newest.seq == 4
    assert slot.dropped == 4  # replaced unseen, never decoded
    assert newest.jpeg == frames[4] and np.array_equal(newest.rgb, decode_jpeg(frames[4], "x"))
