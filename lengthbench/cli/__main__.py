"""``python -m lengthbench.cli``: the ``lengthbench`` command (also under ``torchrun``)."""

import sys

from lengthbench.cli.app import main

sys.exit(main())
