"""Which links and nodes a daemon runs, chosen from its options and config (the table of backends)."""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from roverd.app import Daemon

log = logging.getLogger(__name__)


def build(daemon: Daemon) -> None:
    """Add the services and stop hooks of every component the daemon's options ask for."""
    opts = daemon.options
    source = "hil" if opts.hil else ("sim" if opts.sim else f"serial:{opts.serial or daemon.config.arduino.port}")
    log.info("event=build source=%s phones=%d", source, len(opts.phone_urls))
