"""The simulated camera: frames rendered before the flight are the frames rendered during it, and the camera
server streams them to the companion's SITL frame source at their exposure times."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np

from companion.io.frame_source import LatestFrame, TcpFrameSource, monotonic_usec
from sitl.scenario import load_scenario
from sitl.sim_camera import CameraServer, SimCamera, frame_times_usec, prerender, render_frame

SCENARIO = Path(__file__).resolve().parents[1] / "fixtures" / "scenario_ci.toml"


def test_frame_times_cover_the_duration_at_the_frame_rate():
    assert frame_times_usec(10.0, 350_000) == [0, 100_000, 200_000, 300_000]
    assert frame_times_usec(4.0, 1_000_000) == [0, 250_000, 500_000, 750_000, 1_000_000]


def test_prerendered_frames_equal_the_frames_rendered_in_process():
    scenario = load_scenario(str(SCENARIO))
    frames = prerender(scenario, 300_000, workers=2)  # worker processes
    assert [f.t_usec for f in frames] == frame_times_usec(scenario.camera.fps, 300_000)
    camera = SimCamera(scenario)
    for f in frames:
        g = render_frame(camera, f.t_usec)
        assert f.jpeg == g.jpeg  # same world, same pixels
        assert f.meta == g.meta and f.meta["flight_usec"] == f.t_usec
        assert f.render_ms > 0.0


def test_server_streams_the_prerendered_frames_stamped_at_exposure():
    scenario = load_scenario(str(SCENARIO))
    camera = SimCamera(scenario)
    frames = prerender(scenario, 500_000, workers=1)

    async def main() -> tuple[list[int], list[dict], CameraServer]:
        t0 = monotonic_usec()
        server = CameraServer(camera, "127.0.0.1", 0, t0, lambda: monotonic_usec() - t0, frames)
        await server.start()
        assert server._server is not None
        port = server._server.sockets[0].getsockname()[1]
        slot = LatestFrame()
        src = TcpFrameSource(f"tcp://127.0.0.1:{port}", slot, reconnect_s=0.05)
        task = asyncio.create_task(src.run())
        stamps: list[int] = []
        metas: list[dict] = []
        deadline = time.monotonic() + 5.0
        while len(stamps) < 3 and time.monotonic() < deadline:
            f = await slot.wait(0.05)
            if f is not None:
                stamps.append(f.time_usec - t0)
                metas.append(f.meta)
                assert f.rgb.shape == (camera.cam.height_px, camera.cam.width_px, 3)
        task.cancel()
        await server.stop()
        return stamps, metas, server

    stamps, metas, server = asyncio.run(main())
    assert len(stamps) >= 3
    by_time = {f.t_usec: f for f in frames}
    for s, m in zip(stamps, metas, strict=True):
        assert s in by_time and m == by_time[s].meta  # exactly a pre-rendered frame, stamped at its exposure
    # the server took them from the cache: its render costs are the pre-render's
    assert set(server.render_ms) <= {f.render_ms for f in frames}
    assert np.all(np.diff(stamps) > 0)
