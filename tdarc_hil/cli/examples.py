"""The examples shown at the end of each sub-command's ``--help`` (unless the command module
has its own ``EPILOG``)."""

from __future__ import annotations

from typing import Final

EXAMPLES: Final = {
    "demo": """\
examples:
  tdarc-hil demo                                  S1 slow, 30 s, TDARC, report in out/demo
  tdarc-hil demo --scenario s2 --controller tdc --seconds 70 --out out/s2-tdc
  tdarc-hil demo --foxglove                       and watch it live in Foxglove on
                                                  ws://127.0.0.1:8765 (configs/foxglove/tdarc.json)
""",
    "run": """\
examples:
  tdarc-hil run                                   the daemon on can0/can1, DISARMED until
                                                  `tdarc-hil ctl arm`
  tdarc-hil run --torque-scale 0.1 --record first.mcap        a first armed run, at 10 %
  tdarc-hil run --channel vcan0,vcan1 --arm --seconds 30 --telemetry --foxglove
  tdarc-hil run --rt-priority 80 --mlockall --cpus 1          as the systemd unit runs it
""",
    "compare": """\
examples:
  tdarc-hil compare                               TDC, ARTDC and TDARC on S1 slow (30 s each)
  tdarc-hil compare --scenario s2 --json > s2.json
""",
    "report": """\
examples:
  tdarc-hil report out/demo/run.mcap              the tables, and plots in out/demo/run-report
  tdarc-hil report run.mcap --json --no-plots
""",
    "watch": """\
examples:
  tdarc-hil watch                                 the daemon started with --telemetry
  tdarc-hil watch --once --timeout 5              one view, for scripts (exit 1 if none)
  tdarc-hil watch --connect tcp/127.0.0.1:7461 --robot ccub
""",
    "paper": """\
examples:
  tdarc-hil paper fig1 --out out/paper            Fig. 1: the five TDC scenarios
  tdarc-hil paper fig2 --out out/paper            Fig. 2: TDARC against ARTDC
  tdarc-hil paper run --controller tdarc --kp 4 --kd 4 --L 0.005 --b 1 --T 10 --json
""",
    "paper fig1": """\
examples:
  tdarc-hil paper fig1                            out/paper/fig1.png and fig1.md
  tdarc-hil paper fig1 --scenarios my-fig1.toml --out out/mine
""",
    "paper fig2": """\
examples:
  tdarc-hil paper fig2                            out/paper/fig2.png and fig2.md
""",
    "paper run": """\
examples:
  tdarc-hil paper run                             TDARC, KP = KD = 4, L = 1 ms, b = 1, 10 s
  tdarc-hil paper run --controller artdc --kp 200 --kd 200 --L 0.005 --json
""",
    "bench": """\
examples:
  tdarc-hil bench --interface echo --seconds 10                the daemon's own cost
  tdarc-hil bench --interface virtual --rt-priority 80 --mlockall --json
""",
    "sweep": """\
examples:
  tdarc-hil sweep --help                          the sweep's own options and studies
""",
}
