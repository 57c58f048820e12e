"""Pure maths: frames, camera, skeleton, heatmaps, search, graph. No I/O, no asyncio."""
