"""``python -m tests.helpers.signalled_run FRAMES [RUN ARGS...]``: ``tdarc-hil run --lockstep``
over python-can's virtual bus, against the emulator in a thread of the same process, for the
signal tests (a real process, real signals, the frames the daemon really sent).

A listener bus on each leg's channel keeps the daemon's last frames (SYNC, COMMAND, TORQUE);
``running`` is printed once an enabled TORQUE frame was seen; when ``main`` returns, the last
frames of each channel are written to FRAMES (JSON: channel -> [[id, hex], ...]) and the
process exits with ``main``'s code. A process that a signal kills writes no FRAMES.
"""

from __future__ import annotations

import collections
import json
import sys
import threading
from pathlib import Path

import can

from drivers import protocol as p
from sim_joints.emulator import Emulator
from tdarc_hil.base.errors import DecodeError
from tdarc_hil.cli.main import main
from tests.helpers.robot import scenario, virtual_robot

KEEP = 12


def _listen(channel: str, frames: collections.deque[tuple[int, str]], seen: threading.Event,
            stop: threading.Event) -> None:
    bus = can.Bus(channel=channel, interface="virtual", receive_own_messages=False)
    try:
        while not stop.is_set():
            msg = bus.recv(0.05)
            if msg is None:
                continue
            try:
                frame = p.decode(msg.arbitration_id, bytes(msg.data))
            except DecodeError:
                continue
            if isinstance(frame, p.SyncFrame | p.CommandFrame | p.TorqueFrame):
                frames.append((msg.arbitration_id, bytes(msg.data).hex()))
                if isinstance(frame, p.TorqueFrame) and frame.enable and not seen.is_set():
                    seen.set()
                    sys.stdout.write("running\n")
                    sys.stdout.flush()
    finally:
        bus.shutdown()


def run(out: Path, args: list[str]) -> int:
    cfg = virtual_robot("sig")
    channels = [leg.channel for leg in cfg.legs]
    frames = {c: collections.deque[tuple[int, str]](maxlen=KEEP) for c in channels}
    seen, stop = threading.Event(), threading.Event()
    threads = [threading.Thread(target=_listen, args=(c, frames[c], seen, stop), daemon=True)
               for c in channels]
    for t in threads:
        t.start()
    with Emulator(cfg, scenario(), lockstep=True, seed=0):
        code = main(["run", "--interface", "virtual", "--channel", ",".join(channels),
                     "--lockstep", "--arm", "--no-control-socket", "--no-mlockall", *args])
    stop.set()
    for t in threads:
        t.join()
    out.write_text(json.dumps({c: list(f) for c, f in frames.items()}))
    return code


if __name__ == "__main__":
    sys.exit(run(Path(sys.argv[1]), sys.argv[2:]))
