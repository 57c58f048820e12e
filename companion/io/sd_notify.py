"""systemd's service notification protocol (sd_notify(3)), without a dependency: one datagram per message.

Under a ``Type=notify`` unit systemd passes ``NOTIFY_SOCKET`` (a unix datagram socket's path, or ``@name`` for
an abstract one) and, with ``WatchdogSec=``, ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``, the process meant). The
app sends ``READY=1`` once it runs, ``WATCHDOG=1`` from its publish loop (so only while that loop is alive:
systemd kills and restarts the service when they stop for ``WatchdogSec``), ``STATUS=...`` (shown by
``systemctl status``) and ``STOPPING=1``. Without ``NOTIFY_SOCKET`` (a shell, SITL, tests) every call is a no-op.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)


class SystemdNotifier:
    """Sends sd_notify messages to ``NOTIFY_SOCKET``; a no-op when the process was not started by systemd.

    Args:
        environ: the environment to read (``os.environ`` by default).
        clock_s: monotonic seconds (for spacing the watchdog pings).
    """

    def __init__(self, environ: Mapping[str, str] | None = None, clock_s: Callable[[], float] = time.monotonic) -> None:
        env = os.environ if environ is None else environ
        self._clock_s = clock_s
        addr = env.get("NOTIFY_SOCKET", "")
        self.address: str | None = ("\0" + addr[1:] if addr.startswith("@") else addr) or None
        #: how often ``watchdog()`` pings: half of ``WATCHDOG_USEC`` (sd_watchdog_enabled(3)'s advice); None: off
        self.watchdog_interval_s: float | None = None
        usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_interval_s = int(usec) / 2e6
        self._sock: socket.socket | None = None
        self._last_ping_s: float | None = None
        self.ready_sent = False
        self._failed = False

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, message: str) -> bool:
        """Send one message (``KEY=VALUE`` lines); whether it went out. Errors are logged once, never raised."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(message.encode(), self.address)
            return True
        except OSError as exc:
            if not self._failed:  # systemd gone or the socket wrong: say so once, the app goes on
                log.warning("systemd notification to %r failed: %s", self.address.replace("\0", "@"), exc)
                self._failed = True
            return False

    def ready(self, status: str | None = None) -> None:
        """``READY=1`` (once): the service has started."""
        if not self.ready_sent:
            self.ready_sent = self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> None:
        self.notify(f"STATUS={text}")

    def watchdog(self) -> None:
        """``WATCHDOG=1``, at most once per :attr:`watchdog_interval_s` (call it from the loop that must live)."""
        if self.watchdog_interval_s is None:
            return
        now = self._clock_s()
        if self._last_ping_s is None or now - self._last_ping_s >= self.watchdog_interval_s:
            self._last_ping_s = now
            self.notify("WATCHDOG=1")

    def stopping(self) -> None:
        self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
