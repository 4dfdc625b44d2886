"""Run the reliability suite and write its table of cases per class: ``docs/reference/reliability.md``.

    python tests/reliability/table.py [--out docs/reference/reliability.md] [-- PYTEST ARGS]

Every test module of ``tests/reliability`` is one class of bad input or fault (:data:`CLASSES`); the page lists,
per class, what it covers, the cases tried (test items, each parametrized case counted) and their outcomes as
pytest reports them.  The page is written only by this script (the command is named on it), so its numbers are
those of the last run.  Exit code: pytest's (0 when every case passed).
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
COMMAND = "python tests/reliability/table.py"

#: test module -> (class, what its cases check).  A module missing here is listed under its own name.
CLASSES = {
    "test_force": ("--force and output paths",
                   "--force replaces only a store, fit, page, run or angle folder btfbench marked, or a file of the "
                   "expected type; never an unrelated folder, a device or a FIFO; no output is the input, inside it "
                   "or holds it"),
    "test_paths": ("paths from configs and data",
                   "run and material names are plain file names (no ../, /, hidden names); run --out takes only a "
                   "run folder, marked incomplete until done, started clean when it held another run"),
    "test_signals": ("signals",
                     "SIGINT/SIGTERM stop a jitted loop, an XLA compile and a klobe fit within the grace period; "
                     "a second signal at once; Ctrl-C to a Dask fit's process group (slow); exit 130/143, one "
                     "line, temporaries removed"),
    "test_interrupt": ("signals during writes", "Ctrl-C and SIGTERM during a store's write leave nothing behind"),
    "test_nonfinite": ("non-finite and degenerate input",
                       "NaN/Inf data refused at load by fit, score, convert, synthesize and render (with or without "
                       "the hash check); fits with NaN/Inf parameters refused by score, render and view"),
    "test_options": ("options by type and range",
                     "--solver, --tol, --max-iter, --holdout, --seed, --workers, --scheduler; synthesize sizes, "
                     "dims, textons and origin; render/view --tiling and --exposure; convert --components; more "
                     "parameters per texel than lights"),
    "test_arguments": ("arguments before work", "render directions, sizes and outputs; fit outputs, threads, chunks "
                                                "and --holdout"),
    "test_hashes": ("content and metadata hashes",
                    "convert, synthesize, render and view refuse a damaged store; convert never copies one under a "
                    "fresh hash; verify fails after the sidecar's metadata is edited; older stores stay readable"),
    "test_verified_data": ("content hashes on fit, score, run", "fit, score, info --verify and the run's material "
                                                                "cache check the recorded hash"),
    "test_special_files": ("special files and resources",
                           "FIFOs and devices as data, inside a store, as a light list or a config are refused "
                           "without blocking; a full disk fails before a memory-mapped write; a name too long fails "
                           "before work; the file-size limit is named"),
    "test_known_causes": ("known causes named",
                          "empty or truncated data.npy, a pickled data.npy, plugins that raise, fail to parse or call "
                          "sys.exit, a config or sidecar that is not UTF-8, a closed stdout"),
    "test_loaders": ("loaders", "missing view folders, RTI paths outside the capture, decompression bombs, .ptm "
                                "headers, empty index files, damaged fits"),
    "test_config": ("configs", "unknown sections and keys, types, ranges, paths and models of a run config"),
    "test_partial_output": ("partial output", "stale temporaries, one-step replacement, disk full before a write"),
    "test_cli_contract": ("error contract", "one line per error class, exit codes, --debug, broken pipes"),
    "test_fuzz": ("fuzzed inputs", "random bytes and shapes for the loaders (hypothesis)"),
}


class _Collector:
    """A pytest plugin: the outcome of every test item (a failed setup or call counts as failed)."""

    def __init__(self):
        self.outcomes: dict[str, str] = {}

    def pytest_runtest_logreport(self, report):
        node = report.nodeid
        if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
            self.outcomes[node] = "skipped" if report.skipped else report.outcome
        elif report.when == "teardown" and report.failed:
            self.outcomes[node] = "failed"


def _module(nodeid: str) -> str:
    return Path(nodeid.split("::", 1)[0]).stem


def render(outcomes: dict[str, str], exit_code: int, command: str = COMMAND) -> str:
    """The page's markdown from the outcomes ``{nodeid: passed|failed|skipped}`` of ``command``."""
    per = collections.defaultdict(collections.Counter)
    for node, outcome in outcomes.items():
        per[_module(node)][outcome] += 1
    order = [m for m in CLASSES if m in per] + sorted(m for m in per if m not in CLASSES)
    total = collections.Counter()
    rows = []
    for module in order:
        counts = per[module]
        total.update(counts)
        name, what = CLASSES.get(module, (module, ""))
        rows.append(f"| {name} | `{module}.py` | {sum(counts.values())} | {counts['passed']} | {counts['failed']} | "
                    f"{counts['skipped']} | {what} |")
    lines = [
        "# Reliability",
        "",
        "The reliability suite (`tests/reliability`) runs bad inputs, faults and real signals through the command "
        "line as a careless or hostile user would, and checks the same contract every time: the exit code of the "
        "failure's class (see [errors and exit codes](exit-codes.md)), exactly one error line "
        "`btfbench COMMAND: error: ...` naming the file, option or plugin and the problem, no traceback, and "
        "nothing left behind (no output, no hidden `.NAME.partial-*` temporary).",
        "",
        "The rules it holds the commands to:",
        "",
        "- **`--force` replaces only btfbench's own outputs**: a native store (its `meta.json`), a fit (`fit.json`), "
        "a viewer page, a run folder or a UBO2003/UTIA folder (btfbench's `.btfbench-output.json` marker), or a "
        "regular file with the signature of the expected type (PNG, `.npy`, `.npz`, `.btf`). An unrelated folder, a "
        "file of another type, a device or a FIFO is refused with one line naming it. No output may be an input, lie "
        "inside one or hold one (`btfbench.cli.checks.check_output`).",
        "- **Names from configs stay inside the output**: run and material names are plain file names "
        "(`btfbench.data.files.safe_name`); `run --out` takes a new or empty folder or a run folder, marks it "
        "incomplete until the run ends, resumes a run of the same config and starts clean (tables, figures, "
        "report; the step cache stays) when it held another.",
        "- **Every read of data is verified** (`btfbench.cli.checks.open_data`: fit, score, convert, synthesize, "
        "render and view of a data source, evaluate): a native store's content hash and the hash of its sidecar's "
        "metadata (`meta_hash`: name, shape, samplings, `meta`; stores written before it are checked on their "
        "content alone), and NaN/Inf values refused in the same pass. `--no-verify` skips the hashes, never the "
        "NaN/Inf check; a damaged store is never copied under a fresh hash.",
        "- **Fits hold finite numbers**: a fit whose parameters or colours hold NaN/Inf is refused by every reader "
        "(`btfbench.data.fit.Fit.load`); a model with more parameters per texel than fitted lights is refused.",
        "- **Options are checked by type and range** before any work (`btfbench.cli.checks.int_range`, "
        "`float_range`, `positive_float`, `scheduler_address`, argparse choices); per-model options are checked "
        "from the model's spec.",
        "- **Special files are never opened**: a FIFO, device or socket named as data, found inside a store or "
        "capture, or given as a config is refused after a `stat` (`btfbench.data.files.check_readable`), so "
        "nothing blocks. Memory-mapped writes reserve their blocks first (`posix_fallocate`), so a full disk is "
        "`ENOSPC` before the write, never a bus error; an output name too long for the atomic writer's temporary "
        "is refused before work; `EFBIG` is named as the process's file-size limit.",
        "- **Signals**: SIGINT and SIGTERM stop every command within a few seconds (`btfbench.cli.signals`).",
        "",
        f"## Cases per class",
        "",
        f"Produced by `{command}` (Python {platform.python_version()}, {platform.system()} {platform.machine()}, "
        f"{os.cpu_count()} CPUs); pytest exit code {exit_code}.",
        "",
        "| class | module | cases | passed | failed | skipped | what the cases check |",
        "|---|---|---:|---:|---:|---:|---|",
        *rows,
        f"| **all** | | **{sum(total.values())}** | **{total['passed']}** | **{total['failed']}** | "
        f"**{total['skipped']}** | |",
        "",
        "A skipped case needs something this machine lacked (a non-root user for a read-only folder, say). The "
        "slow cases (a Dask cluster) run only when selected, as above with `-- -m \"slow or not slow\"`.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    import pytest

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(REPO / "docs" / "reference" / "reliability.md"))
    parser.add_argument("pytest_args", nargs="*", help="extra pytest arguments (after --)")
    args = parser.parse_args(argv)
    collector = _Collector()
    os.chdir(REPO)
    code = int(pytest.main([str(HERE), "-q", "-p", "no:cacheprovider", *args.pytest_args], plugins=[collector]))
    if not collector.outcomes:
        print("no test ran: nothing written", file=sys.stderr)
        return code or 1
    from btfbench.data.files import atomic_write_text

    import shlex

    command = " ".join([COMMAND, *(["--", *map(shlex.quote, args.pytest_args)] if args.pytest_args else [])])
    atomic_write_text(args.out, render(collector.outcomes, code, command))
    print(f"wrote {args.out}: {len(collector.outcomes)} cases")
    return code


if __name__ == "__main__":
    sys.exit(main())
