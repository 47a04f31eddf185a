# SPDX-License-Identifier: GPL-3.0-or-later
"""``python -m detp_bake``: the headless command line. ``bake`` runs in a child process
(detp_addon.supervise: a crash reading a corrupt .blend is exit 2, not a segfault)."""
import os
import sys

if sys.argv[1:2] == ["bake"] and not os.environ.get("DETP_BAKE_PHASE_FILE"):
    from .detp_addon.supervise import supervise

    sys.exit(supervise(__package__, sys.argv[1:]))

from .operators.cli import main

sys.exit(main())
