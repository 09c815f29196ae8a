"""`python -m zformation` runs the command line."""

import sys

from zformation.cli import main

sys.exit(main())
