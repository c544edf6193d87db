"""`python -m experiments.cli ...` is the `paco` command (where the console script is not on PATH)."""

import sys

from experiments.cli import main

sys.exit(main())
