"""PNG plots of a run in the manner of the paper's Figs. 5-7 and 9-10.

Every panel has its quantity and unit on the y axis. When the two legs ran identically (the
emulated cCub is symmetric and both legs follow the same trajectory, so they usually do) the
figures show one leg's panels and say that the other's are the same; when they differ (a fault
injected on one leg, different controllers, a real robot) both legs are drawn.

A figure is first a :class:`Figure`: the arrays it shows and where it goes, taken from the run
(:func:`run_figures`, :func:`compare_figures`); :func:`draw` turns one into its PNG. The
figures of a run draw in this process by default, or in a :class:`Plotter`'s processes, one
figure each, started before the run: they import matplotlib (about half a second) while the
run runs and draw the figures side by side on the machine's cores once it has ended. Told the
figures' layout ahead (:meth:`Plotter.prepare`: a figure without its arrays, e.g.
:func:`run_layouts`), they also build each figure's axes, labels, phase lines and ticks while
the run runs; only the data, the limits, the layout and the PNG are left for its end. Either
way the PNGs are the same, byte for byte: a figure is always built in those two steps, its
lines created empty and given their data afterwards.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import socket
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tdarc_hil.base.errors import MissingExtraError, OutputError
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
    """Title, lay out, write ``path`` (100 dpi) and close one figure; the path written.

    The layout is ``fig.tight_layout()``'s, run by its engine directly: ``tight_layout``
    leaves a placeholder engine behind, for which ``savefig`` draws the whole figure once
    more before drawing it (the same pixels either way)."""
    from matplotlib.layout_engine import TightLayoutEngine

    from tdarc_hil.base.outputs import atomic_output

    fig.suptitle(title)
    TightLayoutEngine().execute(fig)
    try:
        with atomic_output(path, what="plot") as f:  # complete or not at all, no symlink
            fig.savefig(f, dpi=100, format="png")
    finally:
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
    step = max(1, rec.n // MAX_POINTS)  # a long run is drawn from every step-th cycle
    gains = rec.view("gains")[::step]
    mirror = len(leg_names) == 2 and legs_mirror(rec)
    n_legs = 1 if mirror else gains.shape[1]
    arrays = {"t": rec.view("t_s")[::step], "gains": gains,
              "e_deg": np.degrees(rec.view("q_d") - rec.view("q"))[::step],
              "tau": rec.view("tau")[::step]}
    return _run_figures(scenario, out, title, leg_names, n_legs, mirror, arrays)


def run_layouts(scenario: Scenario, out: Path, title: str,
                leg_names: tuple[str, ...] = ("right", "left")) -> list[Figure]:
    """:func:`run_figures`' figures before the run, without their arrays, for
    :meth:`Plotter.prepare`: laid out for two legs that mirror each other (the emulated
    cCub's usually do); a run whose legs differ gets its figures built afresh."""
    mirror = len(leg_names) == 2
    return _run_figures(scenario, out, title, leg_names, 1 if mirror else len(leg_names),
                        mirror, None)


def _run_figures(scenario: Scenario, out: Path, title: str, leg_names: tuple[str, ...],
                 n_legs: int, mirror: bool,
                 arrays: dict[str, NDArray[Any]] | None) -> list[Figure]:
    from drivers.protocol import JOINTS_PER_LEG

    note = f" ({leg_names[1]} leg identical)" if mirror else ""
    names = scenario.joints.names[: JOINTS_PER_LEG * n_legs]  # the robot's joint table
    phases = tuple(ph.t0_s for ph in scenario.phases[1:])
    cols = slice(0, len(names))
    t = None if arrays is None else arrays["t"]
    figures = [
        Figure("joints", out / fname, f"{title}: {what}{note}", phases,
               {"t": t, "values": None if arrays is None else arrays[key][:, cols],
                "names": names, "rows": JOINTS_PER_LEG, "n_legs": n_legs, "ylabel": ylabel,
                "color": color})
        for key, ylabel, color, what, fname in (
            ("e_deg", "e = q_d - q (deg)", "tab:blue", "tracking error",
             "tracking_error.png"),
            ("tau", "tau (N m)", "tab:orange", "commanded torque", "torque.png"),
        )
    ]
    figures.append(Figure("gains", out / "gains.png",
                          f"{title}: switching-gain evolution{note}", phases,
                          {"t": t, "gains": None if arrays is None
                           else arrays["gains"][:, :n_legs],
                           "leg_names": leg_names[:n_legs]}))
    return figures


#: Where a figure's data are in :attr:`Figure.data` (the rest is its layout).
_ARRAYS = ("t", "values", "gains")
#: Ticks made per axis when a figure is prepared ahead (more than a panel here shows).
_TICKS_AHEAD = 16

#: Fills a built figure's empty lines with a figure's data.
_Fill = Callable[[Figure], None]


def layout_key(figure: Figure) -> str:
    """What a figure's drawing depends on besides its arrays and title: two figures with
    the same key are built the same way (:meth:`Plotter.prepare`)."""
    static = {k: v for k, v in figure.data.items() if k not in _ARRAYS}
    return repr((figure.kind, figure.phase_t0_s, sorted(static.items())))


def _build_joints(plt: Any, f: Figure) -> tuple[Any, _Fill]:
    d = f.data
    rows, n_legs = d["rows"], d["n_legs"]
    fig, axes = plt.subplots(rows, n_legs, figsize=(5.5 * n_legs + 0.5, 7), sharex=True,
                             squeeze=False)
    lines = []
    for j, name in enumerate(d["names"]):
        ax = axes[j % rows, j // rows]
        lines.append(ax.plot([], [], lw=0.6, color=d["color"])[0])
        ax.set_title(name, fontsize=9)
        ax.set_ylabel(d["ylabel"])
        ax.grid(True, alpha=0.3)
        _phase_lines(ax, f.phase_t0_s)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")

    def fill(g: Figure) -> None:
        for j, line in enumerate(lines):
            line.set_data(g.data["t"], g.data["values"][:, j])

    return fig, fill


def _build_gains(plt: Any, f: Figure) -> tuple[Any, _Fill]:
    leg_names = f.data["leg_names"]
    fig, axes = plt.subplots(3, len(leg_names), figsize=(5.5 * len(leg_names) + 0.5, 7),
                             sharex=True, squeeze=False)
    lines = []
    for li, leg in enumerate(leg_names):
        for row, label in enumerate(GAIN_LABELS):
            ax = axes[row, li]
            lines.append((li, row, ax.plot([], [], lw=0.8, color="tab:green")[0]))
            ax.set_title(f"{leg} leg: {label.split()[0]}", fontsize=9)
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
            _phase_lines(ax, f.phase_t0_s)
        axes[-1, li].set_xlabel("t (s)")

    def fill(g: Figure) -> None:
        for li, row, line in lines:
            line.set_data(g.data["t"], g.data["gains"][:, li, row])

    return fig, fill


#: Line colours of the three laws in the overlay plots.
LAW_COLOURS = {"tdc": "tab:gray", "artdc": "tab:blue", "tdarc": "tab:red"}
_LAWS = ("tdc", "artdc", "tdarc")


def compare_figures(series: dict[str, dict[str, Any]], scenario: Scenario, out: Path,
                    title: str, joints: tuple[int, ...] = (0, 1, 2)) -> list[Figure]:
    """The three laws overlaid, one panel per joint (the right leg by default): tracking
    error (Fig. 5), torque (Fig. 6) and the switching gains of ARTDC and TDARC (Fig. 7).

    ``series`` is ``{law: {"t_s", "e_deg", "tau_nm", "gains"}}`` as ``compare`` collects it.
    """
    return _compare_figures(series, [law for law in _LAWS if law in series], scenario, out,
                            title, joints)


def compare_layouts(scenario: Scenario, out: Path, title: str,
                    joints: tuple[int, ...] = (0, 1, 2)) -> list[Figure]:
    """:func:`compare_figures`' figures of the three laws before their runs, without their
    arrays, for :meth:`Plotter.prepare`."""
    return _compare_figures(None, list(_LAWS), scenario, out, title, joints)


def _compare_figures(series: dict[str, dict[str, Any]] | None, laws: list[str],
                     scenario: Scenario, out: Path, title: str,
                     joints: tuple[int, ...]) -> list[Figure]:
    phases = tuple(ph.t0_s for ph in scenario.phases[1:])
    t = None if series is None else {law: series[law]["t_s"] for law in laws}
    figures = [
        Figure("compare", out / fname, f"{title}: {what}", phases,
               {"laws": tuple(laws), "t": t,
                "values": None if series is None
                else {law: series[law][key][:, list(joints)] for law in laws},
                "names": [scenario.joints.names[j] for j in joints], "ylabel": ylabel})
        for key, ylabel, what, fname in (
            ("e_deg", "e (deg)", "tracking error (Fig. 5)", "compare_tracking_error.png"),
            ("tau_nm", "tau (N m)", "control input (Fig. 6)", "compare_torque.png"),
        )
    ]
    figures.append(Figure("compare_gains", out / "compare_gains.png",
                          f"{title}: switching gains (Fig. 7)", phases,
                          {"laws": tuple(laws), "t": t,
                           "gains": None if series is None
                           else {law: series[law]["gains"][:, 0] for law in laws}}))
    return figures


def _build_compare(plt: Any, f: Figure) -> tuple[Any, _Fill]:
    d = f.data
    names = d["names"]
    fig, axes = plt.subplots(len(names), 1, figsize=(11, 8), sharex=True, squeeze=False)
    lines = []
    for row, name in enumerate(names):
        ax = axes[row, 0]
        for law in d["laws"]:
            lines.append((law, row, ax.plot([], [], lw=0.6, color=LAW_COLOURS[law],
                                            label=law.upper(), alpha=0.85)[0]))
        ax.set_title(name, fontsize=9)
        ax.set_ylabel(d["ylabel"])
        ax.grid(True, alpha=0.3)
        _phase_lines(ax, f.phase_t0_s)
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1, 0].set_xlabel("t (s)")

    def fill(g: Figure) -> None:
        for law, row, line in lines:
            line.set_data(g.data["t"][law], g.data["values"][law][:, row])

    return fig, fill


def _build_compare_gains(plt: Any, f: Figure) -> tuple[Any, _Fill]:
    laws_run = f.data["laws"]
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    panels = ((2, "c", ("artdc", "tdarc")), (0, "beta0_hat (TDARC)", ("tdarc",)),
              (1, "beta1_hat (TDARC)", ("tdarc",)))
    lines = []
    for ax, (k, label, laws) in zip(axes, panels, strict=True):
        for law in laws:
            if law in laws_run:
                lines.append((law, k, ax.plot([], [], lw=0.8, color=LAW_COLOURS[law],
                                              label=law.upper())[0]))
        ax.set_title(f"right leg: {label}", fontsize=9)
        ax.grid(True, alpha=0.3)
        _phase_lines(ax, f.phase_t0_s)
    axes[0].legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("t (s)")

    def fill(g: Figure) -> None:
        for law, k, line in lines:
            line.set_data(g.data["t"][law], g.data["gains"][law][:, k])

    return fig, fill


_BUILD = {"joints": _build_joints, "gains": _build_gains, "compare": _build_compare,
          "compare_gains": _build_compare_gains}


class Prepared:
    """A figure built ahead of its data (:func:`prepare`): axes, labels, phase lines, empty
    lines and ticks; :func:`draw` completes it."""

    def __init__(self, plt: Any, layout: Figure) -> None:
        self.key = layout_key(layout)
        self.fig, self.fill = _BUILD[layout.kind](plt, layout)

    def discard(self, plt: Any) -> None:
        plt.close(self.fig)


def prepare(layout: Figure) -> Prepared:
    """Build ``layout``'s figure (a figure whose arrays may be None) ahead of its data, and
    the ticks its panels will need, so that :func:`draw` has the rest only to do."""
    prepared = Prepared(pyplot(), layout)
    for ax in prepared.fig.axes:
        ax.xaxis.get_major_ticks(_TICKS_AHEAD)
        ax.yaxis.get_major_ticks(_TICKS_AHEAD)
    return prepared


def draw(figure: Figure, prepared: Prepared | None = None) -> Path:
    """Draw one figure to its PNG in this process; the path written.

    ``prepared`` (:func:`prepare`) is used when it was built for this figure's layout
    (:func:`layout_key`), discarded otherwise. Either way the PNG is the same.

    Raises
    ------
    MissingExtraError
        matplotlib is not installed (``pip install 'tdarc-hil[plots]'``).
    """
    plt = pyplot()
    if prepared is not None and prepared.key != layout_key(figure):
        prepared.discard(plt)
        prepared = None
    if prepared is None:
        prepared = Prepared(plt, figure)
    prepared.fill(figure)
    axes = prepared.fig.axes
    for ax in axes:  # the limits of the data now in the lines, as plot() would have set them
        ax.relim()
    for ax in axes:
        ax.autoscale_view()
    return _finish(plt, prepared.fig, figure.title, figure.path)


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
    imported at once, then one message at a time until None or the end of the connection:
    ``("prepare", layout)`` builds that figure ahead (:func:`prepare`; no answer), a
    :class:`Figure` is drawn, with what was prepared for its path, and answered ("ok", path),
    ("missing", message), ("output", message: it could not be written) or ("error",
    message)."""
    try:
        pyplot()
        missing = None
    except MissingExtraError as err:
        missing = str(err)
    ahead: dict[str, Prepared] = {}
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        if isinstance(message, tuple):  # ("prepare", layout)
            layout: Figure = message[1]
            if missing is None:
                try:
                    ahead[str(layout.path)] = prepare(layout)
                except Exception as err:  # the figure is then built when it comes
                    log.warning("could not prepare %s: %s: %s", layout.path.name,
                                type(err).__name__, err)
            continue
        figure: Figure = message
        if missing is not None:
            answer: tuple[str, Any] = ("missing", missing)
        else:
            try:
                answer = ("ok", draw(figure, ahead.pop(str(figure.path), None)))
            except OutputError as err:  # the parent's error too: not drawn again there
                answer = ("output", str(err))
            except Exception as err:  # reported to the parent, which draws it itself
                answer = ("error", f"{type(err).__name__}: {err}")
        try:
            conn.send(answer)
        except OSError:  # the parent has gone (stopped, killed): nobody to answer
            return


class Plotter:
    """Processes that draw figures, started ahead of the figures' data: see the module
    docstring. A context manager; :meth:`close` is safe to call twice.

    They are one ``python -m tdarc_hil.analysis.plot_worker`` (not :mod:`multiprocessing`,
    which would import the caller's main module in it again), which imports matplotlib once
    and then forks the others, each on one end of its own socket pair: one import's CPU
    (about 0.4 s) instead of one per process, taken from what the run leaves idle.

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
        self._proc: subprocess.Popen[bytes] | None = None
        self._conns: list[Connection] = []
        self._given: set[int] = set()  # the processes handed a figure
        if not _installed("matplotlib"):
            workers = 0  # drawn here: the error names the extra as it always did
        theirs: list[socket.socket] = []
        try:
            for _ in range(workers):
                mine, other = socket.socketpair()
                theirs.append(other)
                self._conns.append(Connection(mine.detach()))
            if workers:
                fds = [str(t.fileno()) for t in theirs]
                self._proc = subprocess.Popen(
                    [sys.executable, "-m", "tdarc_hil.analysis.plot_worker", str(nice), *fds],
                    pass_fds=tuple(t.fileno() for t in theirs), stdin=subprocess.DEVNULL,
                    env=env)
        except BaseException:
            self.close()
            raise
        finally:
            for t in theirs:
                t.close()

    def draw(self, figures: Sequence[Figure]) -> list[Path]:
        """Draw ``figures`` in the processes, side by side; their PNGs, in order."""
        return self.submit(figures).result()

    def prepare(self, layouts: Sequence[Figure]) -> None:
        """Have the processes build these figures ahead of their data (:func:`prepare`),
        each in the process that :meth:`submit` will hand the figure of its place in the
        list to (their arrays may be None: e.g. :func:`run_layouts`). A figure submitted
        later with the same path and layout is then only filled in, laid out and written;
        one with another layout is built afresh. Without processes: nothing."""
        for i, layout in enumerate(layouts):
            if not self._conns:
                return
            try:
                self._conns[i % len(self._conns)].send(("prepare", layout))
            except OSError as err:  # submit() finds it gone and draws the figure here
                log.warning("plot process gone (%s)", err)

    def submit(self, figures: Sequence[Figure]) -> PlotJob:
        """Hand ``figures`` to the processes (in turn) and return at once."""
        sent: list[tuple[Figure, Connection | None]] = []
        for i, figure in enumerate(figures):
            conn = None
            if self._conns:
                k = i % len(self._conns)
                conn = self._conns[k]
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
        (never handed one: importing or idle) end at once (none handed one: killed)."""
        conns, self._conns = self._conns, []
        proc, self._proc = self._proc, None
        if proc is not None and not self._given:
            proc.kill()
        for k, conn in enumerate(conns):
            if k in self._given:
                with contextlib.suppress(OSError):
                    conn.send(None)
            else:
                conn.close()  # end of file: an idle process ends
        if proc is not None:
            try:
                proc.wait(CLOSE_TIMEOUT_S)  # it waits for the processes it forked
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for conn in conns:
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
            if status == "output":
                raise OutputError(body)
            if status != "ok":
                log.warning("plot process failed on %s (%s): drawing it here",
                            figure.path.name, body)
                body = draw(figure)
            paths.append(Path(body))
        return paths
