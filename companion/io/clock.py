"""The app's one clock: host monotonic time in integer microseconds.

Every ``time_usec`` inside the app (telemetry arrival, frame capture, estimates) is on this clock. On Linux it
is system-wide, so the SITL processes (camera stream, mock autopilot) stamp on it too.
"""

from __future__ import annotations

import time


def monotonic_usec() -> int:
    """``time.monotonic_ns() // 1000``."""
    return time.monotonic_ns() // 1000
