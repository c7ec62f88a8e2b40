"""`python -m fastrot`: the same command line as `fastrot`."""

import sys

from fastrot.cli import main

sys.exit(main())
