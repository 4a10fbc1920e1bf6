"""The optional parts of the install and the one-line error when one is missing.

A control PC needs ``pip install tdarc-hil`` only: the daemon, ``ctl``, ``watch``, ``monitor``,
``report`` (tables), ``busload`` and ``export``. Some parts need more, each an extra of the
package::

    tdarc-hil[emulator]   mujoco       the cCub emulator: demo, compare, sim-joints
    tdarc-hil[plots]      matplotlib   the PNG plots of demo, report and paper
    tdarc-hil[dbc]        cantools     regenerating drivers/joint_board.dbc and drivers/odrive.dbc
    tdarc-hil[cia402]     canopen      the CANopen set-up of CiA 402 drives (drivers/cia402.py)
    tdarc-hil[foxglove]   websockets   the live Foxglove server (run/demo --foxglove)
    tdarc-hil[sweep]      dask         parameter sweeps on Dask distributed
    tdarc-hil[all]        all of them

Modules that need one import it through :func:`require`, which raises
:class:`MissingExtraError` naming the extra instead of a bare ``ModuleNotFoundError``.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Final

from tdarc_hil.base.errors import MissingExtraError

#: Top-level module -> the extra of ``tdarc-hil`` that installs it.
EXTRA_OF: Final = {"mujoco": "emulator", "matplotlib": "plots", "cantools": "dbc",
                   "canopen": "cia402", "websockets": "foxglove", "dask": "sweep"}


def install_hint(module: str) -> str:
    """``pip install 'tdarc-hil[emulator]'`` for ``mujoco``, and so on."""
    return f"pip install 'tdarc-hil[{EXTRA_OF[module.partition('.')[0]]}]'"


def require(module: str, what: str) -> ModuleType:
    """Import ``module`` (``mujoco``, ``matplotlib.pyplot``...) for ``what``, or name the extra.

    Raises
    ------
    MissingExtraError
        The module's distribution is not installed (an import error inside it propagates).
    """
    top = module.partition(".")[0]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name not in (top, module):
            raise
        raise MissingExtraError(
            f"{what} needs {top}, which is not installed: {install_hint(top)}") from err
