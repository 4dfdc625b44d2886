"""``btfbench run CONFIG [--out DIR] [--force] [--quick]``: run an experiment config
(:func:`btfbench.experiments.runner.run`): the paper's table and figures plus the beyond-the-paper studies,
written with ``REPORT.md`` under ``--out``.
"""

from __future__ import annotations

HELP = "run an experiment config (TOML) and write tables, figures and a report"
USES_JAX = True


def add_arguments(p) -> None:
    p.add_argument("config", help="path or name of a config in experiments/ (table1, quick)")
    p.add_argument("--out", default=None)
    p.add_argument("--force", action="store_true", help="refit even when a cached fit exists")
    p.add_argument("--quick", action="store_true", help="small materials, finishes in minutes")


def run(args) -> int:
    from btfbench.experiments import runner

    runner.run(args.config, out=args.out, force=args.force, quick=args.quick)
    return 0
