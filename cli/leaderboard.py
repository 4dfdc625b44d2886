"""``btfbench leaderboard RESULT [RESULT ...] [--out board.md|board.html]``: merge image-space result files.

Each RESULT is a result file of ``btfbench evaluate --out`` (``results/*.json``), or a folder holding them (an
``--out`` folder, or any folder of collected ``*.json`` results from other runs or machines).  Prints one
Markdown table per dataset, sorted by mean FLIP (:mod:`btfbench.experiments.imageeval.leaderboard`); ``--out``
writes it instead, as Markdown (``.md``) or a self-contained HTML page (``.html``), atomically.  Results of
different protocol versions, or of one dataset with different data hashes, are refused with one line naming
two of the files, and nothing is written.
"""

from __future__ import annotations

from pathlib import Path

from btfbench.cli.checks import check_output

# btfbench.data.files and btfbench.experiments (numpy) are imported inside run(): `btfbench leaderboard --help`
# imports no numpy.

HELP = "merge image-space result files into one table per dataset, sorted by FLIP"

__all__ = ["HELP", "add_arguments", "run"]


def add_arguments(p) -> None:
    p.add_argument("result", nargs="+", help="result file, or a folder of them")
    p.add_argument("--out", default=None, metavar="BOARD", help="write board.md (Markdown) or board.html")
    p.add_argument("--force", action="store_true", help="replace an existing --out file")


def run(args) -> int:
    from btfbench.data.files import atomic_write_text
    from btfbench.experiments.imageeval.leaderboard import (leaderboard_tables, read_results, render_html,
                                                            render_markdown)

    out = None
    if args.out:
        suffix = Path(args.out).suffix.lower()
        if suffix not in (".md", ".html", ".htm"):
            raise ValueError(f"--out {args.out}: the board is written as .md or .html, not {suffix or 'no suffix'}")
        out = check_output(args.out, inputs=args.result, force=args.force, flag="--out", create_parents=False,
                           allow_inside=True, replaces="file")
    tables = leaderboard_tables(read_results(args.result))
    text = render_markdown(tables)
    if out is None:
        print(text, end="")
        return 0
    atomic_write_text(out, render_html(tables) if out.suffix.lower() in (".html", ".htm") else text,
                      overwrite=args.force)
    print(f"wrote {out} ({len(tables)} table(s), {sum(len(t['rows']) for t in tables)} result(s))")
    return 0
