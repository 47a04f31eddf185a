# SPDX-License-Identifier: GPL-3.0-or-later
"""``python -m detp_bake``: the headless command line."""
import sys

from .operators.cli import main

sys.exit(main())
