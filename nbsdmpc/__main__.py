"""`python -m nbsdmpc` is the `nbsdmpc` command."""

import sys

from .cli import main

sys.exit(main())
