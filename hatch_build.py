"""The wheel's build hook: ship the compiled control kernel when it is built from this source.

``scripts/build_kernel.py`` compiles ``tdarc_hil/control/kernel.py`` with mypyc beside it and
stamps the SHA-256 of the source it compiled (``scripts/setup.sh`` runs it). This hook runs
the same script (it does nothing when the build is up to date, and warns and builds nothing
without a C compiler, the Python headers or mypyc), then puts the compiled modules and their
stamp into the wheel, which is then a platform wheel for this interpreter
(``cp311-cp311-linux_x86_64``, say). Without a build from exactly this source the wheel stays
pure Python and the kernel runs interpreted where it is installed: ``kernel.describe()`` and
``tdarc-hil bench --json`` say which one runs.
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
        script = Path(self.root) / "scripts" / "build_kernel.py"
        if not script.is_file():
            return  # an sdist without the script: a pure-Python wheel
        subprocess.run([sys.executable, str(script)], cwd=self.root, check=True)
        spec = importlib.util.spec_from_file_location("build_kernel", script)
        assert spec is not None and spec.loader is not None
        build = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(build)
        if not build.up_to_date():
            self.app.display_warning(
                "no compiled control kernel built from this kernel.py: a pure-Python wheel,"
                " whose kernel runs interpreted (about 4x slower per sample)")
            return
        suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"  # this interpreter's only
        for path in [*(p for p in build.built() if p.name.endswith(suffix)), build.STAMP]:
            build_data["force_include"][str(path)] = f"tdarc_hil/control/{path.name}"
        build_data["pure_python"] = False
        build_data["infer_tag"] = True
