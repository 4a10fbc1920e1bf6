"""harness: what runs the tests where this machine cannot, and what the tests drive there.

==================================  ==============================================================
module                              job
==================================  ==============================================================
:mod:`harness.vcan`                 the ``vcan``-marked tests on real SocketCAN: natively, or
                                    inside User-Mode Linux (``python -m harness.vcan``)
:mod:`harness.systemd_sandbox`      the shipped systemd unit's sandbox under a real systemd in a
                                    fresh PID and mount namespace (``tests/test_systemd.py``)
:mod:`harness.sandbox_probe`        what a process may do inside that sandbox, as one JSON line
==================================  ==============================================================

Tools, not tests: pytest collects nothing here (``testpaths = ["tests"]``); the tests of the
harness itself are ``tests/test_harness.py`` and ``tests/test_systemd.py``. Nothing of
``tdarc_hil``, ``drivers`` or ``sim_joints`` imports it.
"""
