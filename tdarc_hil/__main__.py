"""``python -m tdarc_hil``: the same as the ``tdarc-hil`` command."""

import sys

from tdarc_hil.cli.main import main

sys.exit(main())
