"""The wheel's build hook: ship the compiled modules when they are built from this source.

``scripts/build_compiled.py`` compiles each module of :data:`tdarc_hil.base.compiled.MODULES`
(the control kernel, ``tdarc_hil/control/kernel.py``, among them) with mypyc beside its source
and stamps the SHA-256 of the source it compiled (``scripts/setup.sh`` runs it). This hook
runs the same script (it does nothing when the builds are up to date, and warns and builds
nothing without a C compiler, the Python headers or mypyc), then puts the compiled modules and
their stamps into the wheel, which is then a platform wheel for this interpreter
(``cp311-cp311-linux_x86_64``, say). Unless every module has a build from exactly its source
the wheel stays pure Python and they run interpreted where it is installed:
``tdarc_hil.base.compiled.status`` and ``tdarc-hil bench --json`` say which one runs.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import sysconfig
from pathlib import Path
from typing import Any

from hatchling.builders.hooks.plugin.interface import BuildHookInterface


class KernelBuildHook(BuildHookInterface):  # type: ignore[type-arg]
    PLUGIN_NAME = "custom"

    def initialize(self, version: str, build_data: dict[str, Any]) -> None:
        if self.target_name != "wheel" or version == "editable":
            return  # an editable install imports the build beside the source as it is
        script = Path(self.root) / "scripts" / "build_compiled.py"
        if not script.is_file():
            return  # an sdist without the script: a pure-Python wheel
        subprocess.run([sys.executable, str(script)], cwd=self.root, check=True)
        spec = importlib.util.spec_from_file_location("build_compiled", script)
        assert spec is not None and spec.loader is not None
        build = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(build)
        if not build.up_to_date():
            self.app.display_warning(
                "not every compiled module built from its source: a pure-Python wheel, whose"
                " control kernel runs interpreted (about 4x slower per sample)")
            return
        suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"  # this interpreter's only
        root = Path(self.root)
        for path in build.built():
            if path.name.endswith((suffix, ".sha256")):  # this interpreter's builds only
                build_data["force_include"][str(path)] = path.relative_to(root).as_posix()
        build_data["pure_python"] = False
        build_data["infer_tag"] = True
