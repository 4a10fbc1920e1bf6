"""The 1 kHz loop: the daemon's state machine over the buses, its clocks and its timing accounts.

* :mod:`tdarc_hil.loop.cycle`: The daemon's cycle, in three phases: read, update, write.
* :mod:`tdarc_hil.loop.daemon`: The 1 kHz control loop of one robot: its state machine, its
  requests and its shutdown.
* :mod:`tdarc_hil.loop.events`: What the daemon says: its states and faults, every cycle's
  sample, its events, its sinks.
* :mod:`tdarc_hil.loop.latency`: Why a cycle was late, and the garbage collector kept out of the 1
  kHz path.
* :mod:`tdarc_hil.loop.timing`: Loop timing: the clocks the loop runs on and windowed statistics of
  its timing.
* :mod:`tdarc_hil.loop.tracking`: Running tracking statistics per joint, cheap enough for the loop
  (a sink, no history).

Imports the control core, the model and :mod:`drivers`; knows nothing of telemetry
transports, sockets or the command line.
"""
