"""The bus layer: one small interface, a module per backend, and the receive filters.

:class:`CanBus` is all the daemon and the board emulator see of a CAN bus::

    with open_bus("socketcan", "vcan0", filters=daemon_filters([1, 2, 3])) as bus:
        bus.send(*make_sync_frame(counter))          # -> bool, never blocks
        frame = bus.recv(timeout_s=0.0005)           # -> RxFrame | None
        frames = bus.drain()                         # everything already queued
        bus.state, bus.stats                         # BusState, BusStats counters

In the manner of python-can's ``BusABC`` and ``can/interfaces/``: :mod:`drivers.bus.base` holds
the frame types, the counters, the registry of open buses and waiting, and knows no backend;
each backend is a module of its own, and this package opens the one the config names
(:func:`open_bus`):

* :class:`RawSocketBus` (:mod:`~drivers.bus.socketcan`): ``socket.AF_CAN`` / ``CAN_RAW``
  directly, for SocketCAN (``can0``, ``vcan0``). The default for ``interface="socketcan"``: it
  skips python-can's :class:`can.Message` objects, the cost that matters at 1 kHz
  (``drivers/README.md``).
* :class:`PythonCanBus` (:mod:`~drivers.bus.pythoncan`): through python-can, for
  ``interface="virtual"`` (the channel is any string; frames cross threads) and, on request,
  ``"socketcan"``. On ``virtual`` it runs on :mod:`drivers.bus.virtual`, python-can's bus with
  a descriptor to wait on and a cheap copy per receiver.
* :class:`InProcessBus` (:mod:`~drivers.bus.inprocess`): the buses of one
  :class:`InProcessNetwork`, for lock-step runs in one thread (the demo, ``compare``, the
  emulator tests): a frame is one tuple appended to each receiver's queue, with no copy, no
  lock and no thread. Nothing arrives while its owner does not wait: a wait gives the other
  side's *service* (the emulator's lock-step step) its turn.

Waiting on several buses: :func:`wait_any` (``select`` where every bus has a file descriptor,
:meth:`CanBus.fileno`: sockets, and the virtual bus's eventfd; each bus's own
:meth:`CanBus.wait` otherwise).

Behaviour common to both
------------------------
* **Sending never blocks.** A full transmit queue (``ENOBUFS``, ``EAGAIN``; python-can's
  "Transmit buffer full") is counted in :attr:`BusStats.tx_dropped` and ``send`` returns
  ``False``; it is never retried. The caller sends fresh values next cycle.
* **Own frames are not echoed** (``CAN_RAW_RECV_OWN_MSGS`` off, python-can
  ``receive_own_messages=False``). Local loopback stays on, so other processes on the same
  host (the emulator on ``vcan0``) do see them.
* **Kernel receive filters**: pass :func:`daemon_filters` or :func:`board_filters`; only
  11-bit data frames match (the filter masks include the EFF and RTR flags).
* **Error frames** never reach the caller: they update :attr:`CanBus.state`
  (:class:`BusState`, from the controller-state bits and bus-off of SocketCAN error frames)
  and the counters of :attr:`CanBus.stats`. RTR and extended-id frames that get through a
  filterless bus are counted in :attr:`BusStats.rx_ignored` and dropped.
* **Receive time** is ``time.monotonic_ns()`` taken right after the frame is read
  (:attr:`RxFrame.stamp_ns`): the daemon measures staleness on ``CLOCK_MONOTONIC``.
  The kernel's ``SO_TIMESTAMP`` is ``CLOCK_REALTIME`` and is not used; the monotonic stamp
  includes the wake-up latency of the reader, which errs on the safe side for staleness.
* **A down interface is an error**, at open (``/sys/class/net/<ch>/flags`` and
  ``operstate``) and on use (``ENETDOWN``): :class:`~tdarc_hil.base.errors.InterfaceDownError`
  ``"vcan0 is down (...)"`` with the command that brings it up. A missing interface is a
  :class:`~tdarc_hil.base.errors.BusError` ``"no such CAN interface vcan9"``.
* ``close()`` is idempotent; the buses are context managers. Using a closed bus is a
  :class:`~tdarc_hil.base.errors.BusError`.
* **Open buses are known**: every bus, once constructed, is in a registry of the process
  until it is closed (:func:`unclosed_buses`); the test suite fails a test that leaves one
  open. The registry holds its buses weakly: one dropped without ``close()`` is collected,
  not kept alive by the registry; a warning is logged and :func:`collected_unclosed` names it,
  so that the suite's check still sees the leak. It costs one dict entry and a
  finalizer per open bus, touched at open and close only.
* The kernel receive filters are :mod:`drivers.bus.filters`; the interface checks and the
  sysfs counters :mod:`drivers.bus.netdev`.
"""

from __future__ import annotations

from collections.abc import Sequence

from drivers.bus.base import (
    CAN_EFF_FLAG,
    CAN_EFF_MASK,
    CAN_ERR_ACK,
    CAN_ERR_BUSERROR,
    CAN_ERR_BUSOFF,
    CAN_ERR_CNT,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_OVERFLOW,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_CRTL_RX_WARNING,
    CAN_ERR_CRTL_TX_OVERFLOW,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_CRTL_TX_WARNING,
    CAN_ERR_FLAG,
    CAN_ERR_LOSTARB,
    CAN_ERR_MASK,
    CAN_ERR_PROT,
    CAN_ERR_RESTARTED,
    CAN_ERR_TRX,
    CAN_ERR_TX_TIMEOUT,
    CAN_RTR_FLAG,
    CAN_SFF_MASK,
    DRAIN_MAX_FRAMES,
    WAIT_SLICE_S,
    BusState,
    BusStats,
    CanBus,
    CanFilter,
    RxFrame,
    collected_unclosed,
    interpret_error_frame,
    unclosed_buses,
    wait_any,
)
from drivers.bus.filters import board_filters, daemon_filters
from drivers.bus.inprocess import InProcessBus, InProcessNetwork
from drivers.bus.netdev import check_interface, sysfs_link_frames
from drivers.bus.pythoncan import PythonCanBus
from drivers.bus.socketcan import RawSocketBus
from tdarc_hil.base.errors import ConfigError

__all__ = [
    "CAN_EFF_FLAG",
    "CAN_EFF_MASK",
    "CAN_ERR_ACK",
    "CAN_ERR_BUSERROR",
    "CAN_ERR_BUSOFF",
    "CAN_ERR_CNT",
    "CAN_ERR_CRTL",
    "CAN_ERR_CRTL_ACTIVE",
    "CAN_ERR_CRTL_RX_OVERFLOW",
    "CAN_ERR_CRTL_RX_PASSIVE",
    "CAN_ERR_CRTL_RX_WARNING",
    "CAN_ERR_CRTL_TX_OVERFLOW",
    "CAN_ERR_CRTL_TX_PASSIVE",
    "CAN_ERR_CRTL_TX_WARNING",
    "CAN_ERR_FLAG",
    "CAN_ERR_LOSTARB",
    "CAN_ERR_MASK",
    "CAN_ERR_PROT",
    "CAN_ERR_RESTARTED",
    "CAN_ERR_TRX",
    "CAN_ERR_TX_TIMEOUT",
    "CAN_RTR_FLAG",
    "CAN_SFF_MASK",
    "DRAIN_MAX_FRAMES",
    "WAIT_SLICE_S",
    "BusState",
    "BusStats",
    "CanBus",
    "CanFilter",
    "InProcessBus",
    "InProcessNetwork",
    "PythonCanBus",
    "RawSocketBus",
    "RxFrame",
    "board_filters",
    "check_interface",
    "collected_unclosed",
    "daemon_filters",
    "interpret_error_frame",
    "open_bus",
    "sysfs_link_frames",
    "unclosed_buses",
    "wait_any",
]


def open_bus(
    interface: str,
    channel: str,
    *,
    filters: Sequence[CanFilter] | None = None,
    backend: str = "auto",
) -> CanBus:
    """Open the bus named by the config's ``[bus] interface`` and a leg's ``channel``.

    Parameters
    ----------
    interface:
        ``"socketcan"`` or ``"virtual"``.
    channel:
        ``can0``, ``vcan0``...; any string for ``virtual``.
    filters:
        Receive filters, typically :func:`daemon_filters` or :func:`board_filters`.
    backend:
        ``"auto"`` (raw sockets for socketcan, python-can for virtual), ``"raw"`` or
        ``"python-can"``.
    """
    if backend not in ("auto", "raw", "python-can"):
        raise ConfigError(f"bus backend {backend!r} unknown; use 'auto', 'raw' or 'python-can'")
    if interface == "socketcan" and backend in ("auto", "raw"):
        return RawSocketBus(channel, filters=filters)
    if interface == "virtual" and backend == "raw":
        raise ConfigError("the raw socket backend needs interface 'socketcan', not 'virtual'")
    return PythonCanBus(interface, channel, filters=filters)
