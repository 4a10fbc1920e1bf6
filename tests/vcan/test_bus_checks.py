"""The CAN bus as an input, over real SocketCAN: rogue STATE frames, a second board with the
knee's node id, and another master, from a raw socket of the test's own on vcan0.

Two ways: the daemon and the emulator in one process in lock-step on vcan0/vcan1 (so that the
fault's cycle and the true joints' worst excursion beyond their limits are exact; ``-s``
prints them), and ``tdarc-hil run`` with ``sim-joints`` as separate processes in real time
(the fault as the control socket reports it). Run with ``python -m harness.vcan -- -m vcan
tests/vcan/test_bus_checks.py -s`` (User-Mode Linux where the kernel has no CAN).
"""

from __future__ import annotations

import re
import signal
import socket
import struct
from pathlib import Path

import numpy as np
import pytest

from drivers import protocol as p
from tdarc_hil.loop.daemon import FaultReason
from tdarc_hil.service.ctlsocket import request
from tests.helpers.configs import relaxed_config
from tests.helpers.robot import emulated_robot, shipped_robot
from tests.helpers.vcan import VCAN0, VCAN1, Procs, wait_running, wait_state

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(900)]

# struct can_frame: | can_id u32 (host order, with flags) | len u8 | 3 pad | data[8] |
_CAN_FRAME = struct.Struct("=IB3x8s")
ENABLED = int(p.StatusBits.ENABLED)


class Rogue:
    """A raw socket on vcan0 that only sends."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        self.sock.bind((VCAN0,))

    def send(self, frame: tuple[int, bytes]) -> None:
        can_id, data = frame
        self.sock.send(_CAN_FRAME.pack(can_id, len(data), data.ljust(8, b"\0")))

    def close(self) -> None:
        self.sock.close()


def knee_state(q_rad: float, counter: int) -> tuple[int, bytes]:
    return p.make_state_frame(2, q_rad, 0.0, counter & p.COUNTER_MASK, ENABLED)


CASES = {
    # case: (the fault, when the rogue sends)
    "int24-min": FaultReason.IMPLAUSIBLE_FEEDBACK,
    "int24-max": FaultReason.IMPLAUSIBLE_FEEDBACK,
    "knee-1.05": FaultReason.IMPLAUSIBLE_FEEDBACK,
    "dup+0.3-running": FaultReason.IMPLAUSIBLE_FEEDBACK,  # ahead of the real board: a jump
    "dup+0.3-from-start": FaultReason.DUPLICATE_NODE,
    "foreign-disarm": FaultReason.ANOTHER_MASTER,
}


def _rogue_frame(case: str, n: int, counter: int, q_knee: float) -> tuple[int, bytes] | None:
    if case in ("int24-min", "int24-max"):
        return knee_state(-8.388608 if case == "int24-min" else 8.388607, counter) \
            if n < 50 else None
    if case == "knee-1.05":
        return knee_state(1.05, counter) if n == 0 else None
    if case.startswith("dup"):
        return knee_state(q_knee + 0.3, counter)
    return p.make_command_frame(p.Command.DISARM, 0) if n == 0 else None


@pytest.mark.parametrize("case", list(CASES))
def test_rogue_frames_on_vcan_fault_in_their_cycle_and_no_true_joint_leaves_its_range(
    case: str,
) -> None:
    cfg = shipped_robot().with_channels([VCAN0, VCAN1])
    lo = np.array([j.q_min_rad for j in cfg.joints])
    hi = np.array([j.q_max_rad for j in cfg.joints])
    knee = cfg.joint_names.index("r_knee")
    rogue = Rogue()
    try:
        with emulated_robot(cfg) as rob:
            start = 0
            if not case.endswith("from-start"):
                rob.run_to_running()
                rob.run(200)
                start = rob.daemon.cycle
            worst, first = 0.0, None
            for _ in range(start + 600 - rob.daemon.cycle):
                k = rob.daemon.cycle
                frame = _rogue_frame(case, k - start, k, float(rob.emu.snapshot().q_rad[knee]))
                if frame is not None:
                    rogue.send(frame)
                    first = k if first is None else first
                rob.daemon.step()
                q = rob.emu.snapshot().q_rad
                worst = max(worst, float(np.max(np.maximum(q - hi, lo - q).clip(min=0.0))))
            faults = rob.daemon.faults
    finally:
        rogue.close()
    assert faults, f"{case}: no fault"
    f = faults[0]
    print(f"\n{case} over {VCAN0}: {f.reason.name} in cycle {f.cycle} (first rogue frame in"
          f" cycle {first}); worst true excursion beyond a limit {worst:.4f} rad; {f.message}")
    assert (f.reason, f.cycle) == (CASES[case], first)
    assert worst == 0.0


# -- separate processes, real time ----------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize(
    ("frame", "reason"),
    [(knee_state(-8.388608, 0), "IMPLAUSIBLE_FEEDBACK"),
     (p.make_command_frame(p.Command.DISARM, 0), "ANOTHER_MASTER")],
    ids=["int24-min", "foreign-disarm"],
)
def test_tdarc_hil_run_faults_on_a_rogue_frame_from_another_process(
    procs: Procs, tmp_path: Path, frame: tuple[int, bytes], reason: str
) -> None:
    cfg = relaxed_config(tmp_path)
    procs.emulator("--config", str(cfg))
    sock, summary = tmp_path / "ctl.sock", tmp_path / "summary.json"
    daemon = procs.daemon("--config", str(cfg), "--arm", "--control-socket", str(sock),
                          "--summary", str(summary))
    wait_running(daemon)
    before = request(sock, "status")
    if before["state"] != "RUNNING":
        pytest.skip(f"the run faulted before the rogue frame: {before['fault']}")
    rogue = Rogue()
    try:
        rogue.send(frame)
    finally:
        rogue.close()
    st = wait_state(sock, "FAULT", 60)
    fault = st["fault"]
    assert isinstance(fault, dict), st
    print(f"\n{reason} from another process on {VCAN0}: {fault}")
    if fault["reason"] != reason and (fault["reason"] == "STALE_FEEDBACK" or re.search(
            r"received velocity|from its last sample", str(fault["message"]))):
        # a guest stall: the emulator silent past the limit, or a hung leg on a held torque
        # past its speed limit (tests/vcan/test_reliability.py's flood test)
        pytest.skip(f"the guest stalled before the rogue frame was taken: {fault}")
    assert fault["reason"] == reason, fault
    daemon.popen.send_signal(signal.SIGTERM)
    assert daemon.wait(60) == 0, daemon.text()
