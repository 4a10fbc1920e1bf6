"""One leg's drive link from its config: the protocols a leg may name and :func:`make_link`.

The protocol modules import :mod:`drivers.drive` (the seam); this module imports them all, so
that the seam itself knows none of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

from drivers import cia402, odrive
from drivers.drive import DriveLink
from drivers.tdarc_link import TdarcLink
from tdarc_hil.base.errors import ConfigError
from tdarc_hil.base.inputs import Table

__all__ = ["PROTOCOLS", "link_of", "make_link"]


#: The protocols a leg may name (``protocol = "..."`` in the robot config).
PROTOCOLS: Final = ("tdarc", "cia402", "odrive")


def make_link(protocol: str, table: Table | None, *, node_ids: Sequence[int], leg: str,
              period_s: float, leg_slot: int = 0) -> DriveLink:
    """The link of one leg, from its ``protocol`` and its protocol table (``[legs.cia402]``,
    ``[legs.odrive]``; None for ``tdarc``, whose node ids are the joints' ``node_id``).

    This is the one place a config loader and the daemon's cycle need: it checks the
    protocol's keys (ConfigError naming key, value and limit) and builds the link.
    """
    if protocol not in PROTOCOLS:
        raise ConfigError(f"{leg}: protocol = {protocol!r}: must be one of"
                          f" {', '.join(PROTOCOLS)}")
    if protocol == "tdarc":
        return TdarcLink(node_ids, leg_slot=leg_slot, leg=leg)
    if table is None:
        raise ConfigError(f"{leg}: protocol = {protocol!r} needs its [{protocol}] table")
    if protocol == "cia402":
        return cia402.Cia402Link(cia402.load_config(table, len(node_ids)), leg=leg)
    return odrive.OdriveLink(odrive.load_config(table, len(node_ids), period_s), leg=leg)


def link_of(config: cia402.Cia402Config | odrive.OdriveConfig, *, leg: str) -> DriveLink:
    """A fresh link of one drive leg from its checked protocol config (what
    :func:`make_link` built it from: the robot config keeps the config, each daemon its
    own link)."""
    if isinstance(config, cia402.Cia402Config):
        return cia402.Cia402Link(config, leg=leg)
    return odrive.OdriveLink(config, leg=leg)
