"""The set-up of a robot's CiA 402 drives before the daemon's loop starts (blocking).

A CiA 402 drive is configured once, by SDO, with the ``canopen`` package
(:func:`drivers.cia402.configure`: NMT pre-operational, mode 10, interpolation period,
heartbeat, the PDO mapping, NMT start). canopen runs its own notifier thread on the bus, which
the cycle must not share: each leg's network is connected, its drives configured one after the
other, and the network disconnected before the daemon opens its own bus (the drives keep
their configuration; the cycle's PDOs then go through the daemon's codec). ODrive axes and
the project's own boards need no set-up from the master.
"""

from __future__ import annotations

import logging
import time

from drivers import cia402
from tdarc_hil.base.extras import require
from tdarc_hil.model.config import RobotConfig

__all__ = ["set_up_drives"]

log = logging.getLogger(__name__)


def set_up_drives(cfg: RobotConfig) -> None:
    """Configure every CiA 402 drive of ``cfg`` over its leg's bus (``cfg.bus.interface``,
    the leg's channel), leg after leg; returns once every drive is OPERATIONAL.

    Raises
    ------
    ConfigError
        From :func:`drivers.cia402.configure` (a drive's rated torque differs from the
        config's, a drive did not start); canopen's SDO and NMT errors pass, naming the
        object.
    """
    legs = [leg for leg in cfg.legs if isinstance(leg.drive, cia402.Cia402Config)]
    if not legs:
        return
    canopen = require("canopen", "the CiA 402 set-up")
    interface = cfg.bus.interface.value
    for leg in legs:
        drive = leg.drive
        assert isinstance(drive, cia402.Cia402Config)
        started = time.monotonic()
        network = canopen.Network()
        network.connect(interface=interface, channel=leg.channel)
        try:
            for joint, node_id in enumerate(drive.node_ids):
                node = network.add_node(node_id, str(cia402.EDS_PATH))
                cia402.configure(node, drive, joint, cfg.period_s)
        finally:
            network.disconnect()
        log.info("leg %s: %d CiA 402 drives set up on %s in %.2f s", leg.name,
                 len(drive.node_ids), leg.channel, time.monotonic() - started)
