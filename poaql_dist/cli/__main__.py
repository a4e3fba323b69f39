"""`python -m poaql_dist.cli`: the `poaql` command."""

import sys

from poaql_dist.cli import main

sys.exit(main())
