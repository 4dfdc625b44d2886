"""``python -m btfbench.cli ...``: the same as the ``btfbench`` console script."""

from btfbench.cli import entry

entry()
