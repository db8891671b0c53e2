"""`python -m tuning.cli ARGS` runs cfc-tune, as the installed script does."""

import sys

from . import tune_main

if __name__ == "__main__":
    sys.exit(tune_main())
