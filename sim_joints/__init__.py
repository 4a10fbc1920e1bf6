"""sim_joints: the cCub joint emulator that plays the boards behind the CAN bus.

============================  ================================================================
module                        concept
============================  ================================================================
:mod:`sim_joints.physics`     MuJoCo model of the cCub lower body (:class:`CcubPhysics`)
:mod:`sim_joints.boards`      one joint board as a pure state machine (:class:`JointBoard`)
:mod:`sim_joints.boardcore`   that state machine, once, and the drives' sub-step (compiled)
:mod:`sim_joints.injection`   fault injection on the frames the boards send
:mod:`sim_joints.emulator`    boards + physics on the legs' buses, lock-step or real time
:mod:`sim_joints.ports`       the legs' buses, the boards on each, the wait on several buses
:mod:`sim_joints.core`        boards, physics and faults: the steps of a period both clocks share
:mod:`sim_joints.lockstep`    the lock-step clock: one period per SYNC of every bus
:mod:`sim_joints.realtime`    the real-time clock: fixed sub-steps on the monotonic clock
:mod:`sim_joints.testing`     driving the emulator without its loop, faults at run time (tests)
:mod:`sim_joints.cli`         the ``sim-joints`` command (also ``python -m sim_joints``)
============================  ================================================================

The package imports nothing itself, so that ``import sim_joints.boards`` stays free of
MuJoCo; the wire format is :mod:`drivers.protocol`'s, shared with the daemon.
"""
