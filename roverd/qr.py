"""The page link as a QR code on the terminal, so a phone gets in by scanning instead of typing the token."""

from __future__ import annotations

import contextlib
import ipaddress
import socket
import sys
from typing import IO

# Explicit black on white: the code scans the same on dark and light terminal themes. Each character holds two
# rows of modules (upper half block, lower half block, full block or space), so the code stays square.
ANSI_ON = "\x1b[30;47m"
_OFF = "\x1b[0m"
_GLYPH = {(False, False): " ", (True, False): "\u2580", (False, True): "\u2584", (True, True): "\u2588"}
QUIET_ZONE = 2  # modules; scanners want some light border, the standard's 4 makes the code needlessly big


def render(text: str) -> str:
    """text as a QR code in terminal characters (ANSI colours, two modules per character row)."""
    import segno  # imported here: only a start on a terminal draws a code (the import is ~6 ms of CPU)

    qr = segno.make(text, error="m")
    rows = [[bool(m) for m in row] for row in qr.matrix_iter(scale=1, border=QUIET_ZONE)]
    if len(rows) % 2:
        rows.append([False] * len(rows[0]))
    lines = []
    for top, bottom in zip(rows[0::2], rows[1::2], strict=True):
        lines.append(ANSI_ON + "".join(_GLYPH[t, b] for t, b in zip(top, bottom, strict=True)) + _OFF)
    return "\n".join(lines)


def lan_address() -> str | None:
    """This machine's address on the network its default route uses (no packet is sent), or None."""
    with contextlib.suppress(OSError), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("192.0.2.1", 9))  # TEST-NET-1: connect() on UDP only picks the route and source address
        address: str = s.getsockname()[0]
        return address
    return None


def phone_url(host: str, port: int, token: str) -> str:
    """The page link another device can open: a wildcard bind is named by this machine's LAN address."""
    if host in ("0.0.0.0", "::", ""):
        host = lan_address() or "127.0.0.1"
    with contextlib.suppress(ValueError):
        if ipaddress.ip_address(host).version == 6:
            host = f"[{host}]"
    return f"http://{host}:{port}/#token={token}"


def print_if_terminal(host: str, port: int, token: str, out: IO[str] | None = None) -> bool:
    """Print the page link's QR code when out (default: stderr, else stdout) is a terminal; True if printed."""
    if out is not None:
        stream = out
    else:
        stream = next((s for s in (sys.stderr, sys.stdout) if s is not None and s.isatty()), sys.stderr)
    if stream is None or not stream.isatty():
        return False  # a journal or a pipe: the event=serving line already carries the link
    url = phone_url(host, port, token)
    note = ""
    with contextlib.suppress(ValueError):
        if ipaddress.ip_address(host).is_loopback:
            note = " (this laptop only: api.host = \"0.0.0.0\" lets a phone reach it)"
    print(render(url), file=stream)
    print(f"scan to open {url}{note}", file=stream, flush=True)
    return True
