"""The service shell around the loop: buses opened, real time set up, control socket, systemd.

* :mod:`tdarc_hil.service.ctlsocket`: Local control of a running daemon over a UNIX stream socket
  (mode 0660, no network).
* :mod:`tdarc_hil.service.inprocess`: The daemon and the emulator together in one process, in
  lock-step.
* :mod:`tdarc_hil.service.monitor`: Listen-only bring-up view of the joint boards: every frame
  decoded, nothing sent.
* :mod:`tdarc_hil.service.rt`: Real-time set-up of the control process: SCHED_FIFO, mlockall, CPU
  affinity, timer slack.
* :mod:`tdarc_hil.service.runner`: The daemon's shell: open the buses, set up real time, serve
  control, run the loop, stop safely.
* :mod:`tdarc_hil.service.session`: One run's resources (buses, control socket, telemetry,
  daemon), opened in one order and closed in one order on every exit path.
* :mod:`tdarc_hil.service.sdnotify`: systemd's notify protocol (``Type=notify``): READY, WATCHDOG,
  STATUS, STOPPING.
"""
