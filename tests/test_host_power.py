"""The host's battery from Linux's power-supply class: trees laid out as the kernel lays out
/sys/class/power_supply (one value per file), the monitor's warning, and the state document's `host` block."""

from __future__ import annotations

import asyncio
import json
import logging
import math
import urllib.request
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roverd.api.state import HOST_POWER_STALE_S, build_state
from roverd.bus import Bus
from roverd.clock import VirtualClock
from roverd.config import Config
from roverd.links.host_power import HostPowerMonitor, read_host_power
from roverd.messages import HostPower
from roverd.runtime import Runtime
from roverd.topics import HOST_POWER
from tests.daemon import DaemonProcess


def supply(root: Path, name: str, **files: str | bytes) -> Path:
    entry = root / name
    entry.mkdir(parents=True)
    for key, value in files.items():
        (entry / key).write_bytes(value if isinstance(value, bytes) else f"{value}\n".encode())
    return entry


def test_a_laptop_on_its_battery(tmp_path: Path) -> None:
    # a ThinkPad as the kernel shows it: the battery in uWh, the charger unplugged, a mouse's battery beside
    supply(tmp_path, "AC", type="Mains", online="0")
    supply(tmp_path, "BAT0", type="Battery", status="Discharging", present="1", capacity="59",
           energy_now="29500000", energy_full="50000000", energy_full_design="57000000")
    supply(tmp_path, "hidpp_battery_0", type="Battery", scope="Device", status="Discharging", capacity="5")
    power = read_host_power(tmp_path, t=12.0)
    assert power == HostPower(t=12.0, battery_pct=59.0, charging=False, on_mains=False, batteries=1)


def test_two_batteries_weigh_by_their_size_and_one_charging_means_charging(tmp_path: Path) -> None:
    supply(tmp_path, "ADP1", type="Mains", online="1")
    supply(tmp_path, "BAT0", type="Battery", status="Charging", energy_now="10000000", energy_full="20000000")
    supply(tmp_path, "BAT1", type="Battery", status="Full", energy_now="60000000", energy_full="60000000")
    power = read_host_power(tmp_path, t=0.0)
    assert power.battery_pct == pytest.approx(100.0 * 70 / 80, abs=0.05)  # not the mean of 50 % and 100 %
    assert power.charging is True and power.on_mains is True and power.batteries == 2


def test_a_battery_in_charge_units_or_only_a_capacity_still_reads(tmp_path: Path) -> None:
    supply(tmp_path, "BAT0", type="Battery", status="Not charging", charge_now="1500000", charge_full="2000000")
    assert read_host_power(tmp_path, 0.0).battery_pct == pytest.approx(75.0)
    assert read_host_power(tmp_path, 0.0).charging is False
    other = tmp_path / "other"
    supply(other, "battery", type="Battery", status="Unknown", capacity="42")  # a phone-like driver
    power = read_host_power(other, 0.0)
    assert power.battery_pct == 42.0 and power.charging is None and power.on_mains is None


def test_no_battery_is_unknown_not_zero(tmp_path: Path) -> None:
    # a desktop (a charger only) and a Pi on a plain supply (nothing at all), and a directory that is not there
    supply(tmp_path, "AC", type="Mains", online="1")
    power = read_host_power(tmp_path, 0.0)
    assert math.isnan(power.battery_pct) and power.batteries == 0 and power.on_mains is True
    for root in (tmp_path / "empty", tmp_path / "missing"):
        if root.name == "empty":
            root.mkdir()
        power = read_host_power(root, 0.0)
        assert math.isnan(power.battery_pct) and power.charging is None and power.on_mains is None


@pytest.mark.parametrize("bad", ["abc", "-5", "250", "", "9" * 300, b"\xff\xfe", b"59\x00"])
def test_a_value_that_is_not_the_kernels_is_unknown(tmp_path: Path, bad: str | bytes) -> None:
    supply(tmp_path, "BAT0", type="Battery", status="Discharging", capacity=bad)
    power = read_host_power(tmp_path, 0.0)
    assert math.isnan(power.battery_pct) and power.batteries == 1


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(files=st.dictionaries(st.sampled_from(["type", "scope", "status", "capacity", "energy_now", "energy_full",
                                              "charge_now", "charge_full", "online"]),
                             st.binary(max_size=40) | st.sampled_from([b"Battery", b"Mains", b"0", b"1", b"100"]),
                             max_size=9))
def test_any_file_contents_give_a_reading_in_range_or_unknown(tmp_path_factory: pytest.TempPathFactory,
                                                              files: dict[str, bytes]) -> None:
    root = tmp_path_factory.mktemp("ps")
    supply(root, "X", **files)
    power = read_host_power(root, 0.0)
    assert math.isnan(power.battery_pct) or 0.0 <= power.battery_pct <= 100.0
    assert power.charging in (True, False, None) and power.on_mains in (True, False, None)


def test_the_monitor_publishes_every_period_and_warns_once_per_fall(tmp_path: Path,
                                                                     caplog: pytest.LogCaptureFixture) -> None:
    bat = supply(tmp_path, "BAT0", type="Battery", status="Discharging", capacity="40")
    clock = VirtualClock()
    bus = Bus()
    seen: list[HostPower] = []
    bus.get(HOST_POWER).listen("test", seen.append)
    monitor = HostPowerMonitor(bus, tmp_path, period_s=10.0, warn_pct=15.0, clock=clock)

    def level(pct: int, status: str = "Discharging") -> None:
        (bat / "capacity").write_text(f"{pct}\n")
        (bat / "status").write_text(f"{status}\n")

    async def drive() -> None:
        task = asyncio.create_task(monitor.run())
        for pct, status in [(40, "Discharging"), (14, "Discharging"), (12, "Discharging"), (13, "Charging"),
                            (16, "Discharging"), (11, "Discharging")]:
            level(pct, status)
            await clock.sleep(10.0)
        task.cancel()

    with caplog.at_level(logging.WARNING, logger="roverd.links.host_power"):
        clock.run(drive())
    assert [p.t for p in seen] == pytest.approx([10.0 * k for k in range(len(seen))])
    assert len(seen) >= 6
    warnings = [r for r in caplog.records if "host_battery_low" in r.getMessage()]
    # below 15 % at 14: one warning (not again at 12); charging re-arms it; 11 % off the charger warns again
    assert [int(float(r.getMessage().split("battery_pct=")[1].split()[0])) for r in warnings] == [14, 11]


def test_the_state_document_has_the_hosts_battery_and_forgets_an_old_reading() -> None:
    clock = VirtualClock()
    bus = Bus()
    runtime = Runtime(config=Config(), bus=bus, clock=clock)
    assert build_state(bus, runtime)["host"] == {"battery_pct": None, "charging": None, "on_mains": None,
                                                  "low": False}
    bus.get(HOST_POWER).publish(HostPower(t=0.0, battery_pct=12.345, charging=False, on_mains=False, batteries=1))
    assert build_state(bus, runtime)["host"] == {"battery_pct": 12.3, "charging": False, "on_mains": False,
                                                  "low": True}
    bus.get(HOST_POWER).publish(HostPower(t=0.0, battery_pct=12.0, charging=True, on_mains=True, batteries=1))
    assert build_state(bus, runtime)["host"]["low"] is False  # charging: not a warning
    clock.advance_to(HOST_POWER_STALE_S + 1.0)
    assert build_state(bus, runtime)["host"]["battery_pct"] is None


def test_the_daemon_reports_its_computers_battery_and_warns_when_low(tmp_path: Path) -> None:
    supply(tmp_path / "ps", "AC", type="Mains", online="0")
    supply(tmp_path / "ps", "BAT0", type="Battery", status="Discharging", energy_now="6000000",
           energy_full="50000000")
    conf = tmp_path / "roverd.toml"
    conf.write_text(f'[host]\npower_supply_dir = "{tmp_path / "ps"}"\n')
    daemon = DaemonProcess(["-m", "roverd", "run", "--sim", "--config", str(conf), "--port", "0"],
                           env={"ROVERD_TOKEN": ""})
    try:
        base = daemon.url(timeout_s=60)
        request = urllib.request.Request(base + "api/state", headers={"Authorization": f"Bearer {daemon.token()}"})
        with urllib.request.urlopen(request, timeout=10) as answer:
            host = json.loads(answer.read())["host"]
        assert host == {"battery_pct": 12.0, "charging": False, "on_mains": False, "low": True}
        daemon.wait_for(r"event=host_battery_low battery_pct=12 ")
    finally:
        assert daemon.stop() == 0
