"""Which links and nodes a daemon runs, chosen from its options and config (the table of backends).

Serial, simulator and HIL differ only in what sits behind the serial port path: the same `ArduinoLink`
opens /dev/arduino, the simulator's pseudo-terminal, or simavr's. Everything above it runs unchanged.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from roverd import config as config_mod
from roverd import params, topics
from roverd.config import Config
from roverd.links.arduino import ArduinoLink
from roverd.links.host_power import HostPowerMonitor
from roverd.links.phone import PhoneLink
from roverd.nodes.drive import DriveNode
from roverd.nodes.fusion import FusionNode
from roverd.nodes.odometry import OdometryNode
from roverd.nodes.safety import Safety
from roverd.nodes.sonar import SonarNode
from roverd.record.writer import Recorder, WriterSettings

if TYPE_CHECKING:
    from roverd.bus import Bus
    from roverd.host import RunOptions, ServiceHost
    from roverd.runtime import Runtime
    from roverd.sim.service import Simulator

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Components:
    """What build made, for the tools and benches that drive or inspect a component."""

    safety: Safety
    arduino: ArduinoLink
    phone: PhoneLink | None
    odometry: OdometryNode
    drive: DriveNode
    sonar: SonarNode
    fusion: FusionNode
    recorder: Recorder
    simulator: Simulator | None


def build(host: ServiceHost, bus: Bus, cfg: Config, rt: Runtime, opts: RunOptions) -> Components:
    """Add to host the services and stop hooks of every component the options ask for; returns them."""
    source = "hil" if opts.hil else ("sim" if opts.sim else f"serial:{opts.serial or cfg.arduino.port}")
    log.info("event=build source=%s phones=%d", source, len(opts.phone_urls))

    clock = rt.clock
    safety = Safety(bus, clock=clock)
    rt.safety = safety
    host.add_service("safety", safety.run)

    port = opts.serial or cfg.arduino.port
    sim: Simulator | None = None
    phone: PhoneLink | None = None
    phone_urls = list(opts.phone_urls)
    phone_cfg = cfg.phone
    if opts.sim or opts.hil:
        # imported here: a daemon on its own Arduino and phone never loads the simulator (nor pyproj, its world's)
        from roverd.sim.service import site_declination_deg, start_simulator

        sim = start_simulator(host, bus, cfg.sim, hil=opts.hil, clock=clock)
        port = sim.serial_path
        if not phone_urls:
            phone_urls = [sim.phone_url]
            # The simulated phone is at the simulated site: refer its compass to that site's declination.
            phone_cfg = phone_cfg.model_copy(update={"magnetic_declination_deg": site_declination_deg(cfg.sim)})

    link = ArduinoLink(bus, cfg.arduino, port=port, clock=clock)
    host.add_service("arduino_link", link.run)
    host.add_hook("stop_motors", "arduino_zero_ack", link.stop_motors)
    host.add_hook("close_ports", "arduino_port", link.close)

    if phone_urls:
        phone = PhoneLink(bus, phone_cfg, phone_urls, clock=clock)
        host.add_service("phone_link", phone.run)

    power = HostPowerMonitor(bus, Path(cfg.host.power_supply_dir), cfg.host.power_poll_s, cfg.host.battery_warn_pct,
                             clock=clock)
    host.add_service("host_power", power.run)

    odometry = OdometryNode(bus, params.odometry(cfg))
    host.add_service("odometry", odometry.run)
    drive = DriveNode(bus, cfg, safety, rt, clock=clock)
    host.add_service("drive", drive.run)
    sonar = SonarNode(bus, cfg, safety)
    host.add_service("sonar", sonar.run)
    fusion = FusionNode(bus, cfg, clock=clock)
    host.add_service("fusion", fusion.run)

    recorder = Recorder(bus, list(topics.ALL), recorder_settings(cfg), config_toml=config_mod.to_toml(cfg),
                        clock=clock)
    rt.recorder = recorder
    host.add_service("recorder", recorder.run)
    host.add_hook("close_ports", "recorder", _closer(recorder))
    if opts.record:
        log.info("event=recording path=%s", recorder.start(opts.record))
    return Components(safety=safety, arduino=link, phone=phone, odometry=odometry, drive=drive, sonar=sonar,
                      fusion=fusion, recorder=recorder, simulator=sim)


def recorder_settings(cfg: Config) -> WriterSettings:
    """MCAP writer settings from the [record] section."""
    r = cfg.record
    return WriterSettings(chunk_size_bytes=r.chunk_size_kb * 1024, flush_interval_s=r.flush_interval_s,
                          compression=r.compression, rotate_mb=r.rotate_mb, rotate_s=r.rotate_s)


def _closer(recorder: Recorder) -> Callable[[], Awaitable[None]]:
    async def close() -> None:
        recorder.close()

    return close
