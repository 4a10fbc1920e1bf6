"""The kernel receive filters of the two sides of the joint-board protocol."""

from __future__ import annotations

from collections.abc import Iterable

from drivers import protocol as p
from drivers.bus.base import CAN_SFF_MASK, CanFilter
from tdarc_hil.base.errors import ConfigError


def daemon_filters(node_ids: Iterable[int]) -> list[CanFilter]:
    """Receive filters of the daemon on one bus: STATE, HEARTBEAT and EMCY of its boards,
    and the master's own frames (SYNC, COMMAND, TORQUE of any leg slot): own frames are not
    echoed, so one that arrives was sent by another master, which the daemon must see."""
    filters = [CanFilter(p.SYNC_ID), CanFilter(p.COMMAND_ID),
               CanFilter(p.TORQUE_BASE, CAN_SFF_MASK & ~(p.MAX_LEG_SLOTS - 1))]
    for node in node_ids:
        if not p.NODE_ID_MIN <= node <= p.NODE_ID_MAX:
            raise ConfigError(
                f"node id {node} out of range [{p.NODE_ID_MIN}, {p.NODE_ID_MAX}]"
            )
        filters += [
            CanFilter(p.STATE_BASE + node),
            CanFilter(p.HEARTBEAT_BASE + node),
            CanFilter(p.EMCY_BASE + node),
        ]
    return filters


def board_filters(leg_slots: Iterable[int] = (0,)) -> list[CanFilter]:
    """Receive filters of the board side: SYNC, COMMAND and the TORQUE frames of its legs.

    The emulator playing several boards of one leg on one bus needs the same filters as a
    single board: none of these frames is addressed by node id.
    """
    filters = [CanFilter(p.SYNC_ID), CanFilter(p.COMMAND_ID)]
    for slot in leg_slots:
        if not 0 <= slot < p.MAX_LEG_SLOTS:
            raise ConfigError(f"leg slot {slot} out of range [0, {p.MAX_LEG_SLOTS - 1}]")
        filters.append(CanFilter(p.TORQUE_BASE + slot))
    return filters
