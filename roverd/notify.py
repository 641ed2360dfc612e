"""systemd's notify protocol (sd_notify): a few datagrams to $NOTIFY_SOCKET; nothing when it is unset.

The `sdnotify` package is unmaintained and the protocol is four lines of socket code, so it lives here.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)


class Notifier:
    """Sends READY=1, STATUS=..., WATCHDOG=1 and STOPPING=1 to systemd when it asked for them."""

    def __init__(self, env: dict[str, str] | None = None) -> None:
        env = dict(os.environ) if env is None else env
        self.address = env.get("NOTIFY_SOCKET") or None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        self.watchdog_s: float | None = None
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_s = int(usec) / 1e6
        self._sock: socket.socket | None = None

    @property
    def enabled(self) -> bool:
        """True when systemd gave us a socket to talk to."""
        return self.address is not None

    def send(self, *fields: str) -> bool:
        """Send `KEY=VALUE` lines in one datagram; returns False (and logs) if it could not be sent."""
        if self.address is None:
            return False
        addr = self.address
        if addr.startswith("@"):  # abstract namespace socket
            addr = "\0" + addr[1:]
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto("\n".join(fields).encode(), addr)
        except OSError as exc:
            log.warning("event=notify_failed error=%s", exc)
            return False
        return True

    def ready(self, status: str) -> bool:
        """Tell systemd we are serving."""
        return self.send("READY=1", f"STATUS={status}")

    def status(self, status: str) -> bool:
        """Update the one-line status shown by `systemctl status`."""
        return self.send(f"STATUS={status}")

    def watchdog(self) -> bool:
        """Pet the watchdog; call it only while the daemon is healthy."""
        return self.send("WATCHDOG=1")

    def stopping(self) -> bool:
        """Tell systemd the stop has begun."""
        return self.send("STOPPING=1", "STATUS=stopping")

    def close(self) -> None:
        """Close the socket (safe to call twice)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
