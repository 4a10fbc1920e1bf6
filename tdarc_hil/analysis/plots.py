"""PNG plots of a run in the manner of the paper's Figs. 5-7 and 9-10.

Every panel has its quantity and unit on the y axis. When the two legs ran identically (the
emulated cCub is symmetric and both legs follow the same trajectory, so they usually do) the
figures show one leg's panels and say that the other's are the same; when they differ (a fault
injected on one leg, different controllers, a real robot) both legs are drawn.

A figure is first a :class:`Figure`: the arrays it shows and where it goes, taken from the run
(:func:`run_figures`, :func:`compare_figures`); :func:`draw` turns one into its PNG. The
figures of a run draw in this process by default, or in a :class:`Plotter`'s processes, one
figure each, started before the run: they import matplotlib (about half a second) while the
run runs and draw the figures side by side on the machine's cores once it has ended. Either
way the PNGs are the same, byte for byte.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import socket
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tdarc_hil.base.errors import MissingExtraError
from tdarc_hil.base.extras import require

if TYPE_CHECKING:  # a plotter's process imports numpy and matplotlib only
    from tdarc_hil.analysis.record import RunRecorder
    from tdarc_hil.model.scenario import Scenario

log = logging.getLogger(__name__)

#: Panel labels of the gains figure, in :data:`tdarc_hil.analysis.record.GAIN_NAMES` order.
#: ``c`` (and so each beta) is an acceleration: ``alpha Mbar c sig(s)`` is the robust torque.
GAIN_LABELS = ("beta0_hat (rad/s^2)", "beta1_hat (rad/s^2 / ||xi||)", "c (rad/s^2)")
#: Two legs' traces that differ by less than this (relative to their peak) are "the same".
MIRROR_RTOL = 1e-6
#: Points per line at most; longer runs are decimated for the plots.
MAX_POINTS = 200_000
#: Niceness of a :class:`Plotter`'s processes: they take the CPU the run leaves idle.
PLOTTER_NICE = 10
#: How long :meth:`Plotter.close` waits for a process to end before it kills it, s.
CLOSE_TIMEOUT_S = 10.0


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend (no display needed)."""
    require("matplotlib", "plotting").use("Agg")
    return require("matplotlib.pyplot", "plotting")


@dataclass(frozen=True)
class Figure:
    """One PNG to draw: ``kind`` names the drawing (``"joints"``, ``"gains"``,
    ``"compare"``, ``"compare_gains"``), ``data`` its arrays and labels."""

    kind: str
    path: Path
    title: str
    phase_t0_s: tuple[float, ...]  #: where the scenario's phases after the first begin, s
    data: dict[str, Any]


def _finish(plt: Any, fig: Any, title: str, path: Path) -> Path:
    """Title, lay out, write ``path`` (100 dpi) and close one figure; the path written."""
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _phase_lines(ax: Any, phase_t0_s: Sequence[float]) -> None:
    for t0 in phase_t0_s:
        ax.axvline(t0, color="0.6", lw=0.6, ls="--")


def _same(a: NDArray[Any], b: NDArray[Any]) -> bool:
    peak = max(float(np.max(np.abs(a), initial=0.0)), float(np.max(np.abs(b), initial=0.0)))
    return bool(np.all(np.abs(a - b) <= MIRROR_RTOL * peak + 1e-12))


def legs_mirror(rec: RunRecorder) -> bool:
    """Whether both legs ran identically: positions, set-points, torques and gains."""
    n = rec.view("q").shape[1] // 2
    gains = rec.view("gains")
    if gains.shape[1] != 2 or rec.n == 0:
        return False
    return all(_same(rec.view(k)[:, :n], rec.view(k)[:, n:]) for k in ("q", "q_d", "tau")) \
        and _same(gains[:, 0], gains[:, 1])


def run_figures(rec: RunRecorder, scenario: Scenario, out: Path, title: str,
                leg_names: tuple[str, ...] = ("right", "left")) -> list[Figure]:
    """Tracking error and torque per joint, and the switching gains per leg, of one run."""
    from drivers.protocol import JOINTS_PER_LEG

    step = max(1, rec.n // MAX_POINTS)  # a long run is drawn from every step-th cycle
    t = rec.view("t_s")[::step]
    gains = rec.view("gains")[::step]
    mirror = len(leg_names) == 2 and legs_mirror(rec)
    n_legs = 1 if mirror else gains.shape[1]
    note = f" ({leg_names[1]} leg identical)" if mirror else ""
    names = scenario.joints.names[: JOINTS_PER_LEG * n_legs]  # the robot's joint table
    phases = tuple(ph.t0_s for ph in scenario.phases[1:])
    cols = slice(0, len(names))
    figures = [
        Figure("joints", out / fname, f"{title}: {what}{note}", phases,
               {"t": t, "values": values[:, cols], "names": names, "rows": JOINTS_PER_LEG,
                "n_legs": n_legs, "ylabel": ylabel, "color": color})
        for values, ylabel, color, what, fname in (
            (np.degrees(rec.view("q_d") - rec.view("q"))[::step], "e = q_d - q (deg)",
             "tab:blue", "tracking error", "tracking_error.png"),
            (rec.view("tau")[::step], "tau (N m)", "tab:orange", "commanded torque",
             "torque.png"),
        )
    ]
    figures.append(Figure("gains", out / "gains.png",
                          f"{title}: switching-gain evolution{note}", phases,
                          {"t": t, "gains": gains[:, :n_legs],
                           "leg_names": leg_names[:n_legs]}))
    return figures


def _draw_joints(plt: Any, f: Figure) -> None:
    d = f.data
    rows, n_legs, values = d["rows"], d["n_legs"], d["values"]
    fig, axes = plt.subplots(rows, n_legs, figsize=(5.5 * n_legs + 0.5, 7), sharex=True,
                             squeeze=False)
    for j, name in enumerate(d["names"]):
        ax = axes[j % rows, j // rows]
        ax.plot(d["t"], values[:, j], lw=0.6, color=d["color"])
        ax.set_title(name, fontsize=9)
        ax.set_ylabel(d["ylabel"])
        ax.grid(True, alpha=0.3)
        _phase_lines(ax, f.phase_t0_s)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    _finish(plt, fig, f.title, f.path)


def _draw_gains(plt: Any, f: Figure) -> None:
    d = f.data
    gains, leg_names = d["gains"], d["leg_names"]
    fig, axes = plt.subplots(3, len(leg_names), figsize=(5.5 * len(leg_names) + 0.5, 7),
                             sharex=True, squeeze=False)
    for li, leg in enumerate(leg_names):
        for row, label in enumerate(GAIN_LABELS):
            ax = axes[row, li]
            ax.plot(d["t"], gains[:, li, row], lw=0.8, color="tab:green")
            ax.set_title(f"{leg} leg: {label.split()[0]}", fontsize=9)
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
            _phase_lines(ax, f.phase_t0_s)
        axes[-1, li].set_xlabel("t (s)")
    _finish(plt, fig, f.title, f.path)


#: Line colours of the three laws in the overlay plots.
LAW_COLOURS = {"tdc": "tab:gray", "artdc": "tab:blue", "tdarc": "tab:red"}
_LAWS = ("tdc", "artdc", "tdarc")


def compare_figures(series: dict[str, dict[str, Any]], scenario: Scenario, out: Path,
                    title: str, joints: tuple[int, ...] = (0, 1, 2)) -> list[Figure]:
    """The three laws overlaid, one panel per joint (the right leg by default): tracking
    error (Fig. 5), torque (Fig. 6) and the switching gains of ARTDC and TDARC (Fig. 7).

    ``series`` is ``{law: {"t_s", "e_deg", "tau_nm", "gains"}}`` as ``compare`` collects it.
    """
    phases = tuple(ph.t0_s for ph in scenario.phases[1:])
    laws = [law for law in _LAWS if law in series]
    figures = [
        Figure("compare", out / fname, f"{title}: {what}", phases,
               {"t": {law: series[law]["t_s"] for law in laws},
                "values": {law: series[law][key][:, list(joints)] for law in laws},
                "names": [scenario.joints.names[j] for j in joints], "ylabel": ylabel})
        for key, ylabel, what, fname in (
            ("e_deg", "e (deg)", "tracking error (Fig. 5)", "compare_tracking_error.png"),
            ("tau_nm", "tau (N m)", "control input (Fig. 6)", "compare_torque.png"),
        )
    ]
    figures.append(Figure("compare_gains", out / "compare_gains.png",
                          f"{title}: switching gains (Fig. 7)", phases,
                          {"t": {law: series[law]["t_s"] for law in laws},
                           "gains": {law: series[law]["gains"][:, 0] for law in laws}}))
    return figures


def _draw_compare(plt: Any, f: Figure) -> None:
    d = f.data
    names = d["names"]
    fig, axes = plt.subplots(len(names), 1, figsize=(11, 8), sharex=True, squeeze=False)
    for row, name in enumerate(names):
        ax = axes[row, 0]
        for law, values in d["values"].items():
            ax.plot(d["t"][law], values[:, row], lw=0.6, color=LAW_COLOURS[law],
                    label=law.upper(), alpha=0.85)
        ax.set_title(name, fontsize=9)
        ax.set_ylabel(d["ylabel"])
        ax.grid(True, alpha=0.3)
        _phase_lines(ax, f.phase_t0_s)
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1, 0].set_xlabel("t (s)")
    _finish(plt, fig, f.title, f.path)


def _draw_compare_gains(plt: Any, f: Figure) -> None:
    d = f.data
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    panels = ((2, "c", ("artdc", "tdarc")), (0, "beta0_hat (TDARC)", ("tdarc",)),
              (1, "beta1_hat (TDARC)", ("tdarc",)))
    for ax, (k, label, laws) in zip(axes, panels, strict=True):
        for law in laws:
            if law in d["gains"]:
                ax.plot(d["t"][law], d["gains"][law][:, k], lw=0.8, color=LAW_COLOURS[law],
                        label=law.upper())
        ax.set_title(f"right leg: {label}", fontsize=9)
        ax.grid(True, alpha=0.3)
        _phase_lines(ax, f.phase_t0_s)
    axes[0].legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    _finish(plt, fig, f.title, f.path)


_DRAW = {"joints": _draw_joints, "gains": _draw_gains, "compare": _draw_compare,
         "compare_gains": _draw_compare_gains}


def draw(figure: Figure) -> Path:
    """Draw one figure to its PNG in this process; the path written.

    Raises
    ------
    MissingExtraError
        matplotlib is not installed (``pip install 'tdarc-hil[plots]'``).
    """
    _DRAW[figure.kind](pyplot(), figure)
    return figure.path


def draw_all(figures: Sequence[Figure], plotter: Plotter | None = None) -> list[Path]:
    """The figures' PNGs, drawn by ``plotter`` or, without one, here one after the other."""
    if plotter is not None:
        return plotter.draw(figures)
    return [draw(f) for f in figures]


def plot_run(rec: RunRecorder, scenario: Scenario, out: Path, title: str,
             leg_names: tuple[str, ...] = ("right", "left"),
             plotter: Plotter | None = None) -> list[Path]:
    """Tracking error and torque per joint, and the switching gains per leg; returns the PNGs.

    Raises
    ------
    MissingExtraError
        matplotlib is not installed (``pip install 'tdarc-hil[plots]'``).
    """
    return draw_all(run_figures(rec, scenario, out, title, leg_names), plotter)


def plot_compare(series: dict[str, dict[str, Any]], scenario: Scenario, out: Path,
                 title: str, joints: tuple[int, ...] = (0, 1, 2),
                 plotter: Plotter | None = None) -> list[Path]:
    """:func:`compare_figures` drawn; returns the PNGs."""
    return draw_all(compare_figures(series, scenario, out, title, joints), plotter)


def _installed(module: str) -> bool:
    """Whether ``module`` can be imported here, without importing it."""
    if module in sys.modules:
        return sys.modules[module] is not None
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def serve(conn: Connection) -> None:
    """A :class:`Plotter` process's loop (:mod:`tdarc_hil.analysis.plot_worker`): matplotlib
    imported at once, then one figure per message until None or the end of the connection;
    answers ("ok", path), ("missing", message) or ("error", message) to each."""
    try:
        pyplot()
        missing = None
    except MissingExtraError as err:
        missing = str(err)
    while True:
        try:
            figure = conn.recv()
        except (EOFError, OSError):
            return
        if figure is None:
            return
        if missing is not None:
            conn.send(("missing", missing))
            continue
        try:
            conn.send(("ok", draw(figure)))
        except Exception as err:  # reported to the parent, which draws the figure itself
            conn.send(("error", f"{type(err).__name__}: {err}"))


class Plotter:
    """Processes that draw figures, started ahead of the figures' data: see the module
    docstring. A context manager; :meth:`close` is safe to call twice.

    Each is ``python -m tdarc_hil.analysis.plot_worker`` on one end of a socket pair (not
    :mod:`multiprocessing`, which would import the caller's main module in it again).

    Parameters
    ----------
    workers
        Processes (one figure each at a time); the figures of a run are three. With none,
        the figures are drawn in this process.
    nice
        Their niceness (added to this process's, before their imports): they use the CPU
        the run leaves idle.
    """

    def __init__(self, workers: int = 3, *, nice: int = PLOTTER_NICE) -> None:
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
        self._workers: list[tuple[subprocess.Popen[bytes], Connection]] = []
        self._given: set[int] = set()  # the processes handed a figure
        if not _installed("matplotlib"):
            workers = 0  # drawn here: the error names the extra as it always did
        try:
            for _ in range(workers):
                mine, theirs = socket.socketpair()
                try:
                    proc = subprocess.Popen(
                        [sys.executable, "-m", "tdarc_hil.analysis.plot_worker",
                         str(theirs.fileno()), str(nice)],
                        pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, env=env)
                except BaseException:
                    mine.close()
                    raise
                finally:
                    theirs.close()
                self._workers.append((proc, Connection(mine.detach())))
        except BaseException:
            self.close()
            raise

    def draw(self, figures: Sequence[Figure]) -> list[Path]:
        """Draw ``figures`` in the processes, side by side; their PNGs, in order."""
        return self.submit(figures).result()

    def submit(self, figures: Sequence[Figure]) -> PlotJob:
        """Hand ``figures`` to the processes (in turn) and return at once."""
        sent: list[tuple[Figure, Connection | None]] = []
        for i, figure in enumerate(figures):
            conn = None
            if self._workers:
                k = i % len(self._workers)
                conn = self._workers[k][1]
                self._given.add(k)
                try:
                    conn.send(figure)
                except OSError as err:
                    log.warning("plot process gone (%s): drawing %s here", err,
                                figure.path.name)
                    conn = None
            sent.append((figure, conn))
        return PlotJob(sent)

    def close(self) -> None:
        """End the processes: one handed a figure finishes drawing it first; the others
        (never handed one: importing or idle) are killed at once."""
        workers, self._workers = self._workers, []
        for k, (proc, conn) in enumerate(workers):
            if k in self._given:
                with contextlib.suppress(OSError):
                    conn.send(None)
            else:
                proc.kill()
        for proc, conn in workers:
            try:
                proc.wait(CLOSE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            conn.close()

    def __enter__(self) -> Plotter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PlotJob:
    """Figures handed to a :class:`Plotter`: :meth:`result` waits for their PNGs."""

    def __init__(self, sent: Sequence[tuple[Figure, Connection | None]]) -> None:
        self._sent = list(sent)

    def result(self) -> list[Path]:
        """The PNGs, in the figures' order, once drawn.

        A figure no process took, or one a process failed to draw (or ended before it
        answered), is drawn here, so that its error, if any, is raised as drawing it here
        would raise it.

        Raises
        ------
        MissingExtraError
            matplotlib is not installed.
        """
        paths: list[Path] = []
        for figure, conn in self._sent:
            if conn is None:  # no process to draw it
                paths.append(draw(figure))
                continue
            status: str = "error"
            body: Any = "the process ended"
            with contextlib.suppress(EOFError, OSError):
                status, body = conn.recv()
            if status == "missing":
                raise MissingExtraError(body)
            if status != "ok":
                log.warning("plot process failed on %s (%s): drawing it here",
                            figure.path.name, body)
                body = draw(figure)
            paths.append(Path(body))
        return paths
