"""``python -m lengthbench.cli``: the ``lengthbench`` command (also under ``torchrun``)."""

import sys

from lengthbench.cli.main import main

sys.exit(main())
