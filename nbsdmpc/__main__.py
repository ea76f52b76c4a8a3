"""`python -m nbsdmpc` is the `nbsdmpc` command."""

import sys

from nbsdmpc.cli import main

sys.exit(main())
