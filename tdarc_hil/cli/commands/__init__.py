"""The sub-commands of ``tdarc-hil``, one module each, listed in
:data:`tdarc_hil.cli.main.COMMANDS`.

* :mod:`tdarc_hil.cli.commands.bench`: ``tdarc-hil bench``: measure the real-time loop on this
  machine (see :mod:`tdarc_hil.bench`).
* :mod:`tdarc_hil.cli.commands.busload`: ``tdarc-hil busload [--config CONFIG] [--json]``:
  worst-case CAN bus load per bus.
* :mod:`tdarc_hil.cli.commands.compare`: ``tdarc-hil compare``: TDC, ARTDC and TDARC on one
  scenario, the paper's comparison.
* :mod:`tdarc_hil.cli.commands.ctl`: ``tdarc-hil ctl``: arm, disarm, clear or query a running
  daemon over its UNIX socket.
* :mod:`tdarc_hil.cli.commands.demo`: ``tdarc-hil demo``: daemon and emulator in one process,
  lock-step, over in-process buses.
* :mod:`tdarc_hil.cli.commands.export`: ``tdarc-hil export unit|layout|configs DEST``: the shipped
  files, out of an installed wheel.
* :mod:`tdarc_hil.cli.commands.monitor`: ``tdarc-hil monitor``: the boards' frames decoded live,
  listen-only.
* :mod:`tdarc_hil.cli.commands.paper`: ``tdarc-hil paper``: the academic example of the paper
  (Figs. 1 and 2, single runs).
* :mod:`tdarc_hil.cli.commands.report`: ``tdarc-hil report RUN.mcap``: the Table I/II metrics and
  Figs. 5-7, 9-10 of a recording.
* :mod:`tdarc_hil.cli.commands.run`: ``tdarc-hil run``: the daemon (systemd ``Type=notify``), over
  SocketCAN or a virtual bus.
* :mod:`tdarc_hil.cli.commands.sweep`: ``tdarc-hil sweep``: run a sweep spec (stability maps, Monte
  Carlo) on Dask or in-process.
* :mod:`tdarc_hil.cli.commands.watch`: ``tdarc-hil watch``: a live terminal view of a running
  daemon's Zenoh telemetry.
"""
