"""Controller for the firmware's hardware-in-the-loop harness (firmware/sim/hil.c, built by `make -C firmware hil`).

The harness runs the real firmware ELF in simavr at 16 MHz with UART0 on a pseudo-terminal, drives the encoder
lines, measures the R/C pulses and answers PING))) triggers. This module starts it, speaks its line protocol
(firmware/sim/README.md) and opens the pty. All times it reports are simulated time.
"""

from __future__ import annotations

import os
import select
import shutil
import subprocess
import termios
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

FIRMWARE_DIR = Path(__file__).resolve().parent.parent / "firmware"
DEFAULT_ELF = FIRMWARE_DIR / "build" / "roverd.elf"
DEFAULT_HARNESS = FIRMWARE_DIR / "build" / "roverd_hil"
TOOLS = ("avr-gcc", "simavr", "pkg-config", "gcc", "make")


class HarnessError(RuntimeError):
    """The harness did not answer, answered an error, or exited."""


@dataclass(frozen=True, slots=True)
class Pulses:
    """Last high-pulse widths (us) on pins 5 (left motor), 6 (right motor), 9 (servo) at sim_time_s."""

    left_us: float
    right_us: float
    servo_us: float
    sim_time_s: float


@dataclass(frozen=True, slots=True)
class IsrStats:
    """Encoder ISR (INT0 + INT1) cost in CPU cycles, entry to RETI, and edge-to-entry latency."""

    calls: int
    mean_cycles: float
    max_cycles: int
    mean_latency_cycles: float
    max_latency_cycles: int


def missing_tools() -> list[str]:
    """Names of the build/run tools (avr-gcc, simavr, ...) not on PATH."""
    return [t for t in TOOLS if shutil.which(t) is None]


def build(targets: tuple[str, ...] = ("all", "hil"), timeout_s: float = 300.0) -> None:
    """Run `make -C firmware <targets>`; raises HarnessError with the output on failure."""
    proc = subprocess.run(
        ["make", "-C", str(FIRMWARE_DIR), *targets],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    if proc.returncode != 0:
        raise HarnessError(f"make {' '.join(targets)} failed:\n{proc.stdout}\n{proc.stderr}")


def open_pty_raw(path: str, flush: bool = True) -> int:
    """Open a pty slave non-blocking in raw mode (8N1, no echo, no line discipline); returns the fd.

    The harness keeps the slave open itself, so bytes sent while no client had it open are still queued;
    flush drops them, as a real USB serial port would have lost them.
    """
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    tty.setraw(fd, termios.TCSANOW)
    if flush:
        termios.tcflush(fd, termios.TCIFLUSH)
    return fd


class HilHarness:
    """One running harness process; use as a context manager or call stop()."""

    def __init__(
        self,
        elf: Path = DEFAULT_ELF,
        harness: Path = DEFAULT_HARNESS,
        realtime: bool = True,
        reply_timeout_s: float = 10.0,
    ) -> None:
        """Start the harness on `elf` (MCU held until go()); realtime paces simulated time to wall time."""
        args = [str(harness), *(["--realtime"] if realtime else []), str(elf)]
        # Its own session: a Ctrl-C in the terminal signals the whole foreground process group, and a harness
        # that died with it would close the Arduino's port before the daemon's staged stop has commanded zero
        # speed. It ends when its controller does (quit, or EOF on its stdin).
        self._proc = subprocess.Popen(  # noqa: S603 - fixed binary, our own arguments
            args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True
        )
        self._timeout_s = reply_timeout_s
        self._buf = b""
        first = self._line()
        if not first.startswith("pty "):
            raise HarnessError(f"unexpected first line {first!r}")
        self.pty_path = first.split(" ", 1)[1]
        if self._line() != "ready":
            raise HarnessError("harness not ready")

    def __enter__(self) -> HilHarness:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # --- line protocol -------------------------------------------------------------------------------

    def _line(self) -> str:
        assert self._proc.stdout is not None
        fd = self._proc.stdout.fileno()
        deadline = time.monotonic() + self._timeout_s
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise HarnessError("harness reply timed out")
            ready, _, _ = select.select([fd], [], [], left)
            if ready:
                chunk = os.read(fd, 4096)
                if not chunk:
                    raise HarnessError(f"harness exited (rc {self._proc.poll()})")
                self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode().strip()

    def command(self, line: str) -> str:
        """Send one command line and return the reply line; raises HarnessError on an error reply."""
        assert self._proc.stdin is not None
        try:
            self._proc.stdin.write(line.encode() + b"\n")
            self._proc.stdin.flush()
        except BrokenPipeError as exc:
            raise HarnessError("harness exited") from exc
        reply = self._line()
        if reply.startswith("crashed"):
            raise HarnessError(f"firmware {reply}")
        if reply.startswith("error"):
            raise HarnessError(reply)
        return reply

    def _values(self, line: str, word: str) -> list[str]:
        reply = self.command(line)
        parts = reply.split()
        if not parts or parts[0] != word:
            raise HarnessError(f"expected {word!r}, got {reply!r}")
        return parts[1:]

    # --- API -----------------------------------------------------------------------------------------

    def go(self) -> None:
        """Let the MCU run (open the pty first, or the HELLO sent at boot is lost)."""
        self.command("go")

    def hold(self) -> None:
        """Stop executing the MCU (simulated time stands still)."""
        self.command("hold")

    def set_realtime(self, on: bool) -> None:
        """Pace simulated time to wall time (on) or run as fast as the host allows (off)."""
        self.command(f"pace {1 if on else 0}")

    def set_edges(self, left_eps: float, right_eps: float, count: int = 0) -> None:
        """Encoder A edges per second per wheel (signed, + = forward); count > 0 stops after that many each."""
        self.command(f"edges {left_eps} {right_eps} {int(count)}")

    def edge_counts(self) -> tuple[int, int, bool]:
        """Signed A edges made so far (left, right) and whether a generator is still running."""
        left, right, busy = self._values("count?", "count")
        return int(left), int(right), busy == "1"

    def set_echo(self, echo_us: int) -> None:
        """Answer each PING))) trigger with an echo of echo_us microseconds (0: never answer)."""
        self.command(f"echo {int(echo_us)}")

    def pulses(self) -> Pulses:
        """The last pulse widths on pins 5, 6 and 9 and the current simulated time."""
        left, right, servo, t_us = (float(v) for v in self._values("pulses?", "pulses"))
        return Pulses(left, right, servo, t_us * 1e-6)

    def pulse_log(self, pin: int, count: int = 50) -> list[tuple[float, float]]:
        """The last `count` (<= 256) pulses on pin 5, 6 or 9 as (rise time s, width us), oldest first."""
        vals = [float(v) for v in self._values(f"log {pin} {count}", "log")[1:]]
        return [(vals[i] * 1e-6, vals[i + 1]) for i in range(0, len(vals), 2)]

    def last_rx(self) -> tuple[float, int]:
        """Simulated time (s) the firmware's RX interrupt last stored a byte, and the bytes given to the UART."""
        t_us, n = self._values("rx?", "rx")
        return float(t_us) * 1e-6, int(n)

    def sim_time_s(self) -> float:
        """Current simulated time in seconds."""
        return float(self._values("time?", "time")[0]) * 1e-6

    def pings(self) -> tuple[int, float]:
        """PING))) triggers seen so far and the last trigger's width in us."""
        n, width = self._values("pings?", "pings")
        return int(n), float(width)

    def isr_stats(self) -> IsrStats:
        """Encoder ISR cycle counts measured by simavr since start."""
        n, mean, mx, lat, lat_max = self._values("isr?", "isr")
        return IsrStats(int(n), float(mean), int(mx), float(lat), int(lat_max))

    def speed(self) -> tuple[float, float]:
        """(simulated s, wall s spent running) since start: their ratio is the simulation speed."""
        sim_s, wall_s = self._values("speed?", "speed")
        return float(sim_s), float(wall_s)

    def reset_mcu(self) -> None:
        """External reset of the MCU (as DTR does): the firmware reboots with MCUSR = EXTRF."""
        self.command("reset")

    def wait_sim_time(self, t_s: float, timeout_s: float = 30.0) -> float:
        """Block until simulated time reaches t_s (s); returns it. Raises HarnessError after timeout_s wall."""
        deadline = time.monotonic() + timeout_s
        while True:
            now = self.sim_time_s()
            if now >= t_s:
                return now
            if time.monotonic() > deadline:
                raise HarnessError(f"simulated time stuck at {now:.3f} s (waiting for {t_s:.3f} s)")
            time.sleep(0.01)

    def stop(self) -> None:
        """Quit the harness (safe to call twice)."""
        if self._proc.poll() is None:
            try:
                self.command("quit")
            except HarnessError:
                pass
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        for f in (self._proc.stdin, self._proc.stdout):
            if f is not None:
                f.close()
