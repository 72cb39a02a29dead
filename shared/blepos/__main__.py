"""`python -m blepos` is the `blepos` command."""

import sys

from blepos.tools.cli import main

sys.exit(main())
