"""``python -m labelkit``: the ``labelkit`` command (``torchrun ... -m labelkit train`` starts it)."""

import sys

from labelkit.cli import main

if __name__ == "__main__":
    sys.exit(main())
