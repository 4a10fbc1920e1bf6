"""``python -m sim_joints``: the same as the ``sim-joints`` command."""

from sim_joints.cli import main

raise SystemExit(main())
