"""``python -m btfbench.cli ...``: the same as the ``btfbench`` console script."""

import sys

from btfbench.cli import main

sys.exit(main())
