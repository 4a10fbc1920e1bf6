"""Telemetry and recording, kept off the control process's GIL: shared rings, the worker, Zenoh,
MCAP.

* :mod:`tdarc_hil.telemetry.contract`: The telemetry contract: keys, topics, schema ids, field
  lists, the ring records, the event kinds and the worker pipe's framing, defined once.
* :mod:`tdarc_hil.telemetry.foxglove_live`: The run, live, over the Foxglove WebSocket protocol:
  the recording's channels, as they happen.
* :mod:`tdarc_hil.telemetry.mcapwrite`: A small MCAP writer that adds a block of fixed-size
  messages in one numpy pass.
* :mod:`tdarc_hil.telemetry.recording`: MCAP recording of a run: the writer (in the telemetry
  worker) and the reader (``report``).
* :mod:`tdarc_hil.telemetry.ros2`: ROS 2 over Zenoh: the run as rmw_zenoh publishes it, for ROS
  2 nodes and tools.
* :mod:`tdarc_hil.telemetry.schemas`: The per-cycle messages of the loop: one definition for the
  recording and for live viewers.
* :mod:`tdarc_hil.telemetry.shm`: A single-producer single-consumer ring of fixed-size records in
  POSIX shared memory.
* :mod:`tdarc_hil.telemetry.sink`: Telemetry and recording of the control loop, kept off the
  control process's GIL.
* :mod:`tdarc_hil.telemetry.worker`: The telemetry worker process: shared rings in, Zenoh batches
  and an MCAP file out.
"""
