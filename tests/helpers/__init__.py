"""Helpers shared by the test modules: no test lives here, and no test module is imported by
another.

==================================  ==========================================================
module                              what it gives a test
==================================  ==========================================================
:mod:`tests.helpers.configs`        a modified copy of ``configs/ccub.toml`` (a variant), the
                                    relaxed config of the vcan tests
:mod:`tests.helpers.robot`          the shipped robot on fresh virtual channels, the
                                    scenarios, the daemon against the emulator in lock-step
:mod:`tests.helpers.peers`          scripted peers: boards played by hand against the daemon,
                                    a control server polled as the loop polls it
:mod:`tests.helpers.vcan`           the vcan tests' child processes (daemon, emulator,
                                    candump), the capture read back, the daemon's state
:mod:`tests.helpers.sweep_tasks`    the functions of the ``function`` sweeps (Dask imports them)
:mod:`tests.helpers.drivebus`       a master and drives on one python-can virtual bus, the
                                    frames seen, candump-style transcripts of them
==================================  ==========================================================
"""
