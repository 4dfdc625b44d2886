"""Write docs/benchmarks.md from the benchmark records in benchmarks/results/.

    python benchmarks/bench_render.py --json benchmarks/results/bench_render.json   # one record per benchmark
    python benchmarks/make_page.py                                                   # the page, from every record
    python benchmarks/make_page.py --check                                           # exit 1 if the page is stale

Each record (``benchmarks/harness.py``, schema ``btfbench-benchmark/1``) holds the command that produced it, the
machine (CPU, cores, memory, GPU or none), the library versions, the load average before and after, wall time,
peak memory, the tables the script added and everything it printed; the page shows all of them, one section per
benchmark, in name order.  Nothing on the page is typed by hand.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
PAGE = ROOT / "docs" / "benchmarks.md"
SCHEMA = "btfbench-benchmark/1"

HEADER = """# Benchmarks

Measured numbers from the scripts in `benchmarks/`. Each section below is one run of one script, written by
that script with `--json benchmarks/results/NAME.json` and turned into this page by
`python benchmarks/make_page.py`; the section names the command, the machine it ran on and the library versions.
Benchmarks report ratios against a baseline measured in the same run, because absolute times depend on the
machine and on what else it was doing (the load average before and after is given for that reason).
"""


def _cell(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "" if v is None else str(v).replace("|", "\\|")


def _table(columns, rows) -> list[str]:
    lines = ["| " + " | ".join(_cell(c) for c in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in rows]
    return lines


def section(rec: dict) -> str:
    """The markdown section of one record."""
    m = rec["machine"]
    out = [f"## {rec['benchmark']}", "", rec["title"], "", "```", rec["command"], "```", ""]
    facts = [("CPU", m.get("cpu")), ("cores", f"{m.get('usable_cores')} usable of {m.get('cores')}"),
             ("memory", f"{m.get('memory_gib')} GiB"), ("GPU", m.get("gpu")), ("OS", m.get("os")),
             ("Python", m.get("python")),
             ("versions", ", ".join(f"{k} {v}" for k, v in sorted(rec.get("versions", {}).items()))),
             ("load average", f"{rec['load_average'].get('start')} before, {rec['load_average'].get('end')} after"),
             ("wall", f"{rec['wall_s']:.1f} s"),
             ("peak RSS", f"{rec['peak_rss_gib']:.2f} GiB (largest child process {rec['peak_rss_children_gib']:.2f} GiB)"),
             ("exit status", rec.get("exit_status", 0))]
    out += _table(["", ""], facts) + [""]
    for t in rec.get("tables", []):
        out += [f"**{t['title']}**", ""] + _table(t["columns"], t["rows"]) + [""]
    text = rec.get("output", "").rstrip()
    if text:
        out += ["<details><summary>Printed output</summary>", "", "```text", text, "```", "", "</details>", ""]
    return "\n".join(out)


def load_records(folder: Path) -> list[dict]:
    """Every ``*.json`` record in ``folder``, by benchmark name; a file of another schema is an error."""
    records = []
    for path in sorted(folder.glob("*.json")):
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise SystemExit(f"{path}: not a readable benchmark record ({e})")
        if not isinstance(rec, dict) or rec.get("schema") != SCHEMA:
            raise SystemExit(f"{path}: not a {SCHEMA} record")
        records.append(rec)
    return sorted(records, key=lambda r: (r["benchmark"], r["command"]))


def page(records: list[dict]) -> str:
    """The whole page."""
    body = [HEADER]
    if not records:
        body.append("No benchmark records yet: run a script with `--json benchmarks/results/NAME.json`.\n")
    body += [section(r) for r in records]
    return "\n".join(body).rstrip() + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=RESULTS, help="folder of records (default benchmarks/results)")
    ap.add_argument("--out", type=Path, default=PAGE, help="page to write (default docs/benchmarks.md)")
    ap.add_argument("--check", action="store_true", help="do not write; exit 1 if the page differs")
    args = ap.parse_args(argv)
    text = page(load_records(args.results))
    if args.check:
        current = args.out.read_text() if args.out.exists() else ""
        if current != text:
            print(f"{args.out} is stale: run python benchmarks/make_page.py", file=sys.stderr)
            return 1
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(f".{args.out.name}.partial")
    tmp.write_text(text)
    tmp.replace(args.out)
    print(f"wrote {args.out} from {len(load_records(args.results))} record(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
