"""`python -m mavsitl.cli`: the same as the `mavsitl` command."""

import sys

from mavsitl.cli import main

sys.exit(main())
