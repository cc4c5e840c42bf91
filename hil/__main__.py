"""``python -m hil``: the same command line as the ``hil`` entry point."""

import sys

from hil.cli import main

if __name__ == "__main__":
    sys.exit(main())
