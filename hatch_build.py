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

import hashlib
import subprocess
import sys
import sysconfig
from pathlib import Path
from typing import Any

from hatchling.builders.hooks.plugin.interface import BuildHookInterface

NAME = "_kernel_compiled"


class KernelBuildHook(BuildHookInterface):  # type: ignore[type-arg]
    PLUGIN_NAME = "custom"

    def initialize(self, version: str, build_data: dict[str, Any]) -> None:
        if self.target_name != "wheel" or version == "editable":
            return  # an editable install imports the build beside the source as it is
        root = Path(self.root)
        package = root / "tdarc_hil" / "control"
        script = root / "scripts" / "build_kernel.py"
        if script.is_file():
            subprocess.run([sys.executable, str(script)], cwd=root, check=True)
        stamp = package / f"{NAME}.sha256"
        suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
        modules = sorted(package.glob(f"{NAME}*{suffix}"))
        digest = hashlib.sha256((package / "kernel.py").read_bytes()).hexdigest()
        if (not stamp.is_file() or stamp.read_text().strip() != digest
                or not (package / f"{NAME}{suffix}").is_file()):
            self.app.display_warning(
                "no compiled control kernel built from this kernel.py: a pure-Python wheel,"
                " whose kernel runs interpreted (about 4x slower per sample)")
            return
        for path in [*modules, stamp]:
            build_data["force_include"][str(path)] = f"tdarc_hil/control/{path.name}"
        build_data["pure_python"] = False
        build_data["infer_tag"] = True
