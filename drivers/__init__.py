"""CAN access for tdarc-hil: the joint-board protocol, the bus layer and bus-load budgets.

* :mod:`drivers.protocol`: ids, codes, scalings and the ``struct`` codec, shared by the
  daemon and the board emulator.
* :mod:`drivers.dbc`: generator of ``joint_board.dbc``, the contract for outside tools.
* :mod:`drivers.bus`: the small bus interface, a module per backend (raw SocketCAN,
  python-can, in-process) and the receive filters.
* :mod:`drivers.busload`: wire time per cycle with worst-case bit stuffing.
"""
