"""``python -m cell.cli``: the ``cell`` command line."""

import sys

from cell.cli import main

if __name__ == "__main__":
    sys.exit(main())
