"""The battery of the computer roverd runs on, read from Linux's power-supply class (/sys/class/power_supply).

On the rover that computer is the laptop that rides on it (HARDWARE.md): when its battery runs out the
daemon dies, the Arduino's watchdog stops the motors and the driver loses the rover, so the page shows the
battery beside the device links. The rover itself has no sense of its motor battery (no divider on the Uno).

Each supply is a directory of one-value text files (the kernel's ABI, sysfs-class-power): `type` (Battery,
Mains, USB, ...), `scope` ("Device" for a peripheral's own battery: a wireless mouse's is not ours), `status`
(Charging, Discharging, Full, Not charging, Unknown), `capacity` (percent), `energy_now`/`energy_full` (uWh) or
`charge_now`/`charge_full` (uAh), `online` (a charger: 1 when plugged in). Several batteries (some laptops have
two) are one level weighted by their size. Whatever a file lacks or holds that is not a sane value is
unknown, never a guess: on a desktop or a Pi on a plain supply there is no battery and the level is NaN.
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass
from pathlib import Path

from roverd.bus import Bus
from roverd.clock import MONOTONIC, Clock
from roverd.messages import HostPower
from roverd.topics import HOST_POWER

log = logging.getLogger(__name__)

POWER_SUPPLY_DIR = Path("/sys/class/power_supply")
_MAX_FILE_BYTES = 256  # one value per file; a longer one is not the kernel's
_MAX_SUPPLIES = 32
_CHARGER_TYPES = frozenset({"Mains", "USB", "USB_C", "USB_PD", "USB_PD_DRP", "Wireless"})


def _read(entry: Path, name: str) -> str | None:
    try:
        with (entry / name).open("rb") as handle:
            data = handle.read(_MAX_FILE_BYTES + 1)
    except OSError:  # absent, unreadable, or a driver that answers an error (a battery being removed)
        return None
    if len(data) > _MAX_FILE_BYTES:
        return None
    try:
        return data.decode("ascii").strip()
    except UnicodeDecodeError:
        return None


def _number(entry: Path, name: str) -> float | None:
    text = _read(entry, name)
    if text is None:
        return None
    try:
        value = float(int(text))
    except ValueError:
        return None
    return value if value >= 0 else None


@dataclass(frozen=True, slots=True)
class _Battery:
    percent: float  # 0-100, or NaN
    weight: float  # its full capacity, or NaN
    unit: str | None  # of weight: "energy" (uWh) or "charge" (uAh)
    status: str | None


def _battery(entry: Path) -> _Battery:
    percent, weight, unit = math.nan, math.nan, None
    for kind in ("energy", "charge"):
        now, full = _number(entry, f"{kind}_now"), _number(entry, f"{kind}_full")
        if now is not None and full is not None and full > 0:
            percent, weight, unit = min(100.0, 100.0 * now / full), full, kind
            break
    if math.isnan(percent):
        capacity = _number(entry, "capacity")
        if capacity is not None and capacity <= 100:
            percent = capacity
    return _Battery(percent, weight, unit, _read(entry, "status"))


def read_host_power(root: Path, t: float) -> HostPower:
    """The host's batteries and chargers under `root` (a power_supply directory) as one `host/power` message."""
    try:
        entries = sorted(root.iterdir())[:_MAX_SUPPLIES]
    except OSError:
        entries = []
    batteries: list[_Battery] = []
    charger_seen, on_mains = False, False
    for entry in entries:
        kind = _read(entry, "type")
        if kind == "Battery" and _read(entry, "scope") != "Device":
            batteries.append(_battery(entry))
        elif kind in _CHARGER_TYPES:
            online = _number(entry, "online")
            if online is not None:
                charger_seen = True
                on_mains = on_mains or online > 0
    known = [b for b in batteries if math.isfinite(b.percent)]
    if known and len({b.unit for b in known}) == 1 and known[0].unit is not None:  # sizes in one unit
        percent = sum(b.percent * b.weight for b in known) / sum(b.weight for b in known)
    elif known:
        percent = sum(b.percent for b in known) / len(known)
    else:
        percent = math.nan
    statuses = {b.status for b in batteries}
    charging: bool | None
    if "Charging" in statuses:
        charging = True
    elif statuses & {"Discharging", "Full", "Not charging"}:
        charging = False
    else:
        charging = None
    return HostPower(t=t, battery_pct=round(percent, 1) if math.isfinite(percent) else math.nan,
                     charging=charging, on_mains=on_mains if charger_seen else None, batteries=len(batteries))


class HostPowerMonitor:
    """Publishes `host/power` every period; warns once when the battery falls below warn_pct off the mains."""

    def __init__(self, bus: Bus, root: Path = POWER_SUPPLY_DIR, period_s: float = 10.0, warn_pct: float = 15.0,
                 clock: Clock = MONOTONIC) -> None:
        self._topic = bus.get(HOST_POWER)
        self._root = root
        self._period_s = period_s
        self._warn_pct = warn_pct
        self._clock = clock
        self._warned = False

    def check(self, power: HostPower) -> None:
        """Warn once per fall below the threshold off the charger; charging, or 5 points above it, re-arms it."""
        low = power.battery_pct < self._warn_pct and power.charging is not True
        if low and not self._warned:
            self._warned = True
            log.warning("event=host_battery_low battery_pct=%.0f warn_pct=%.0f detail=%s", power.battery_pct,
                        self._warn_pct, "the computer running roverd is low on battery: when it runs out the "
                        "daemon stops and the Arduino's watchdog stops the motors")
        elif self._warned and (power.charging is True or power.battery_pct >= self._warn_pct + 5.0):
            self._warned = False

    async def run(self) -> None:
        """Read and publish, then again every period (a thread: a laptop's ACPI battery can take ms to answer)."""
        while True:
            power = await asyncio.to_thread(read_host_power, self._root, self._clock.now())
            self.check(power)
            self._topic.publish(power)
            await self._clock.sleep(self._period_s)
