"""``tdarc-hil watch``: a live terminal view of a running daemon's Zenoh telemetry.

A separate process that subscribes to ``tdarc/<robot>/**`` as any user's subscriber would
(client mode, connecting to the daemon's loopback endpoint, scouting off): per joint the error,
its RMS over the last second and the torque, per leg the adaptive gains, the loop's timing and
the state machine. It declares subscribers only and never publishes.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

from tdarc_hil.base.errors import ConfigError, TelemetryError
from tdarc_hil.cli import argtypes
from tdarc_hil.telemetry.contract import (
    DEFAULT_PORT,
    SCHEMA_GAINS,
    SCHEMA_LOOP,
    SCHEMA_STATE,
    SCHEMA_STATUS,
    robot_keys,
    schema_family,
)
from tdarc_hil.telemetry.sink import zenoh_config

NAME = "watch"
HELP = "live terminal view of a running daemon's telemetry (Zenoh subscriber)"
_CLEAR = "\x1b[H\x1b[2J"
_STATUS, _LOOP, _STATE, _GAINS = (schema_family(s) for s in (SCHEMA_STATUS, SCHEMA_LOOP,
                                                              SCHEMA_STATE, SCHEMA_GAINS))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="*",
                        help="robot name (default: the first one heard)")
    parser.add_argument("--connect", default=f"tcp/127.0.0.1:{DEFAULT_PORT}",
                        metavar="ENDPOINT",
                        help=f"the daemon's Zenoh endpoint (default tcp/127.0.0.1:{DEFAULT_PORT})")
    parser.add_argument("--zenoh-config", type=Path, default=None, metavar="PATH",
                        help="a Zenoh config file used as it is instead of --connect"
                             " (default: none, the loopback-only client of --connect)")
    parser.add_argument("--once", action="store_true",
                        help="print one view as soon as everything has been heard, then exit")
    parser.add_argument("--seconds", type=argtypes.seconds(argtypes.MAX_RUN_S), default=None,
                        help="stop after this long (default: until Ctrl-C)")
    parser.add_argument("--timeout", type=argtypes.seconds(argtypes.MAX_WAIT_S), default=10.0,
                        help="with --once: give up after this long without a full view")
    parser.add_argument("--refresh", type=argtypes.bounded(0.01, 60.0, lo_open=False),
                        default=0.25, help="redraw period (s)")


class View:
    """The latest telemetry of one robot, fed by Zenoh callbacks (thread-safe)."""

    def __init__(self, robot: str = "*", window: int = 1000):
        self.robot = robot
        self._lock = threading.Lock()
        self.status: dict[str, Any] | None = None
        self.loop: dict[str, Any] | None = None
        self.state: dict[str, dict[str, Any]] = {}
        self.gains: dict[str, dict[str, Any]] = {}
        self.errors: dict[str, collections.deque[list[float]]] = {}
        self.window = window
        self.received = 0
        self.bad = 0
        #: time.monotonic() of the last message of this robot (None: nothing yet)
        self.last_rx: float | None = None

    def feed(self, key: str, payload: bytes) -> None:
        parts = key.split("/")
        try:
            msg = json.loads(payload)
        except ValueError:
            self.bad += 1
            return
        if len(parts) < 3 or parts[0] != "tdarc":
            return
        with self._lock:
            if self.robot == "*":
                self.robot = parts[1]
            if parts[1] != self.robot:
                return
            self.received += 1
            self.last_rx = time.monotonic()
            family = schema_family(str(msg.get("schema", "")))
            if family == _STATUS:
                self.status = msg
            elif family == _LOOP:
                self.loop = msg
            elif family == _STATE and len(parts) == 4:
                self.state[parts[2]] = msg
                i = msg["fields"].index("e_rad")
                errs = self.errors.setdefault(parts[2], collections.deque(maxlen=self.window))
                errs.extend(row[i] for row in msg["samples"])
            elif family == _GAINS and len(parts) == 4:
                self.gains[parts[2]] = msg

    def complete(self) -> bool:
        """Status with frame counters, loop, and state and gains of every leg, all heard."""
        with self._lock:
            if self.status is None or self.loop is None:
                return False
            legs = self.status.get("legs", {})
            return bool(legs) and all(leg in self.state and leg in self.gains
                                      and info.get("counters") for leg, info in legs.items())

    def render(self, now: float | None = None) -> str:
        """The view, headed by the age of the last sample (STALE beyond :data:`STALE_S`)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            age = None if self.last_rx is None else now - self.last_rx
            body = render(self.robot, self.status, self.loop, self.state, self.gains,
                          {k: list(v) for k, v in self.errors.items()})
        return age_line(age) + body


#: Seconds without a message after which the view is marked stale (the worker publishes the
#: loop statistics at 10 Hz and the status at 2 Hz, so a live daemon is never this quiet).
STALE_S = 1.0


def age_line(age_s: float | None) -> str:
    """``last sample 0.1 s ago``, or a STALE warning: the values below are old."""
    if age_s is None:
        return "last sample: none yet\n"
    if age_s > STALE_S:
        return (f"STALE: last sample {age_s:.1f} s ago (daemon stopped, or telemetry lost?);"
                " the values below are that old\n")
    return f"last sample {age_s:.1f} s ago\n"


def _one_line(err: Exception) -> str:
    """A Zenoh error without its Rust source location."""
    return str(err).split("  at ")[0].strip().rstrip(".!") or type(err).__name__


def _f(v: Any, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def _last(msg: dict[str, Any]) -> dict[str, Any]:
    return dict(zip(msg["fields"], msg["samples"][-1], strict=True)) if msg["samples"] else {}


def render(
    robot: str,
    status: dict[str, Any] | None,
    loop: dict[str, Any] | None,
    state: dict[str, dict[str, Any]],
    gains: dict[str, dict[str, Any]],
    errors: dict[str, list[Any]],
) -> str:
    """The text of one view (pure: the tests check it)."""
    lines = []
    st = status or {}
    t = st.get("t_ns")
    lines.append(f"tdarc-hil watch: robot {robot}  state {st.get('state', '?')}"
                 f"  cycle {_f(st.get('cycle'), 'd')}"
                 f"  t {_f(None if t is None else t * 1e-9, '.3f')} s"
                 f"  scenario {st.get('scenario', '?')}"
                 f"{' (lock-step)' if st.get('lockstep') else ''}"
                 + (f"  TORQUE SCALE {st['torque_scale']:g}"
                    if st.get("torque_scale", 1.0) != 1.0 else ""))
    if loop:
        lat, comp = loop.get("lateness_us", {}), loop.get("compute_us", {})
        tel = loop.get("telemetry", {})
        lines.append(
            f"loop: lateness p50 {_f(lat.get('p50'), '.1f')} p99 {_f(lat.get('p99'), '.1f')}"
            f" max {_f(lat.get('max'), '.1f')} us | compute p50 {_f(comp.get('p50'), '.1f')}"
            f" p99 {_f(comp.get('p99'), '.1f')} us | overruns {_f(loop.get('overruns'), 'd')}"
            f" | {_f(loop.get('cycles_per_s'), '.0f')} cycles/s"
            f" | telemetry drops {tel.get('ring_dropped', '-')}")
    else:
        lines.append("loop: (nothing heard yet)")
    fault = st.get("fault")
    if fault:
        lines.append(f"FAULT {fault.get('reason')}: {fault.get('message')}"
                     f" (cycle {fault.get('cycle')})")
    legs_info = st.get("legs", {})
    for leg in sorted(set(state) | set(gains) | set(legs_info)):
        info = legs_info.get(leg, {})
        g = _last(gains[leg]) if leg in gains else {}
        lines.append("")
        lines.append(
            f"leg {leg} ({info.get('controller', '?')}, {info.get('channel', '?')}):"
            f" beta0_hat {_f(g.get('beta0_hat'), '.3g')}  beta1_hat {_f(g.get('beta1_hat'), '.3g')}"
            f"  c {_f(g.get('c'), '.3g')}  |s| {_f(g.get('s_norm'), '.3g')}"
            f"  |xi| {_f(g.get('xi_norm'), '.3g')}")
        lines.append(f"  {'joint':<16}{'q (deg)':>10}{'q_d (deg)':>11}{'e (deg)':>10}"
                     f"{'RMS e 1 s':>11}{'tau (N m)':>11}")
        if leg in state:
            msg = state[leg]
            s = _last(msg)
            errs = errors.get(leg, [])
            for j, name in enumerate(msg.get("joints", [])):
                q, qd, e, tau = (s.get(k, [math.nan] * (j + 1))[j]
                                 for k in ("q_rad", "q_d_rad", "e_rad", "tau_nm"))
                col = [row[j] for row in errs if row[j] is not None]
                rms = math.degrees(math.sqrt(sum(x * x for x in col) / len(col))) if col \
                    else math.nan
                lines.append(f"  {name:<16}{_deg(q):>10}{_deg(qd):>11}{_deg(e, '.4f'):>10}"
                             f"{_f(rms, '.4f'):>11}{_f(tau, '.3f'):>11}")
        counters = info.get("counters", {})
        if counters:
            lines.append("  frames: " + ", ".join(
                f"{k} {v}" for k, v in counters.items() if v or k == "state_frames"))
    if status is None:
        lines.append("status: (nothing heard yet)")
    return "\n".join(lines) + "\n"


def _deg(v: Any, fmt: str = ".3f") -> str:
    return "-" if v is None else format(math.degrees(v), fmt)


def subscribe(view: View, connect: str, config_file: Path | None) -> tuple[Any, Any]:
    """Open a client session and subscribe the view to ``tdarc/<robot>/**``."""
    import zenoh

    cfg = zenoh_config(mode="client", connect=[connect], config_file=config_file)
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as err:
        raise TelemetryError(f"cannot reach {connect}: {_one_line(err)} (is the daemon"
                             " running with --telemetry, on this port?)") from err
    key = robot_keys(view.robot)

    def on_sample(sample: Any) -> None:
        view.feed(str(sample.key_expr), sample.payload.to_bytes())

    try:
        sub = session.declare_subscriber(key, on_sample)
    except BaseException:
        session.close()  # type: ignore[no-untyped-call]
        raise
    return session, sub


def run(args: argparse.Namespace) -> int:
    if args.seconds is not None and not args.seconds > 0:
        raise ConfigError(f"--seconds {args.seconds} must be > 0")
    view = View(args.robot)
    session, sub = subscribe(view, args.connect, args.zenoh_config)
    try:
        t0 = time.monotonic()
        if args.once:
            while not view.complete():
                if time.monotonic() - t0 > args.timeout:
                    print(view.render(), end="")
                    print(f"tdarc-hil watch: no complete view from {args.connect} within"
                          f" {args.timeout:g} s ({view.received} messages heard)",
                          file=sys.stderr)
                    return 1
                time.sleep(0.05)
            print(view.render(), end="")
            return 0
        # a terminal is redrawn in place; a pipe or file gets one plain view per refresh
        clear = _CLEAR if sys.stdout.isatty() else ""
        try:
            while args.seconds is None or time.monotonic() - t0 < args.seconds:
                sys.stdout.write(clear + view.render() + ("" if clear else "\n"))
                sys.stdout.flush()
                time.sleep(args.refresh)
        except KeyboardInterrupt:
            pass
        return 0
    finally:
        sub.undeclare()
        session.close()
