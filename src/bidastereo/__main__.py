"""``python -m bidastereo``: the same command line as the ``bidastereo`` script."""

import sys

from .apps.cli import main

if __name__ == "__main__":
    sys.exit(main())
