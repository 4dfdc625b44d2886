"""The product says what it is and does, never how it was built.

Every tracked text file (``git ls-files``: README, docs, code, comments, docstrings, test names, configs and the
committed results) is searched for traces of development history: numbered work stops, tracker numbers, commit
hashes given as the provenance of a figure, dates of work, and remarks about which machines or helpers were
available.  History lives in git and in ``CHANGELOG.md`` (by feature).  Generated results may record the code
version that produced them (``code_version`` in ``records.jsonl``): that is provenance of a result, and none of
the patterns below matches it.

The patterns are written so that this file does not match them itself.
"""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

_MONTH = r"(?:Jan|Feb|Mar|Apr|May|Jun|Jul|Aug|Sep|Sept|Oct|Nov|Dec)[a-z]*\.?"
_HEX = r"(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,12}"

#: kind of history -> pattern.  ``#N`` is not searched in style sheets, markup and shaders (colours, ``#version``).
PATTERNS: dict[str, re.Pattern] = {
    "numbered work stop": re.compile(r"\b[Ss]tops? \d+\b|\bstop-\d+\b|\b(?:this|earlier|previous|later) stop\b"
                                     r"|\b(?:earlier|previous|later) stops\b"
                                     r"|\bstop's\b|\b[Ww]ork steps? \d+\b"),
    "tracker number": re.compile(r"\b[Ii]ssues? \d+\b|\b(?:PR|pull request) ?#?\d+\b"),
    "tracker #number": re.compile(r"(?<![\w&#/])#\d{1,4}\b(?![0-9A-Fa-f])"),
    "commit hash as provenance": re.compile(r"\b[Cc]ommits? [0-9a-f]{7,40}\b"
                                            r"|\b(?:at|since|of|from|before|after) " + _HEX + r"\b"),
    "date of work": re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b|\b" + _MONTH + r" 20\d\d\b|\b\d{1,2} " + _MONTH
                               + r" 20\d\d\b"),
    "remark about machines or helpers": re.compile(
        r"\b(?:was|were) (?:not )?lent\b|\bno GPU was\b|\b(?:this|the|our) VM\b|\bthis project's sessions\b"
        r"|\bsessions? of this project\b|\bH-(?:DOCS|EVAL|FRAMES|REL|SPECS|MITSUBA)\b|\b[Cc]oordinator\b"),
}

_NO_HASH_NUMBERS = {".css", ".html", ".glsl", ".js", ".svg"}
_BINARY = {".png", ".jpg", ".jpeg", ".npz", ".npy", ".exr", ".ptm", ".btf", ".gz", ".zip", ".pdf", ".ico"}


def tracked_text_files(root: Path) -> list[Path]:
    """The files git tracks under ``root`` that are text (no binary suffix, no NUL byte, UTF-8)."""
    names = subprocess.run(["git", "ls-files", "-z"], cwd=root, capture_output=True, check=True).stdout
    files = []
    for name in names.decode().split("\0"):
        path = root / name
        if not name or path.suffix.lower() in _BINARY or not path.is_file():
            continue
        files.append(path)
    return files


def scan(paths, root: Path) -> list[str]:
    """Every hit in ``paths``, as ``'relative/path:line: kind: "match" in: text'``.

    Arguments:
        paths: files to read (binary ones, with a NUL byte or not UTF-8, are skipped).
        root: the folder the reported paths are relative to.

    Returns:
        One line per hit, in file and line order.
    """
    hits = []
    for path in paths:
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        if "\0" in text:
            continue
        for number, line in enumerate(text.splitlines(), 1):
            for kind, pattern in PATTERNS.items():
                if kind == "tracker #number" and path.suffix.lower() in _NO_HASH_NUMBERS:
                    continue
                for match in pattern.finditer(line):
                    rel = path.relative_to(root).as_posix()
                    hits.append(f"{rel}:{number}: {kind}: {match.group(0)!r} in: {line.strip()[:120]}")
    return hits


def test_tracked_files_carry_no_development_history():
    hits = scan(tracked_text_files(ROOT), ROOT)
    assert not hits, f"{len(hits)} trace(s) of development history:\n" + "\n".join(hits)


@pytest.mark.parametrize("planted", [
    "fitted as in " + "stop" + " 34",
    "the runs of this " + "stop",
    "the bound of " + "issue" + " 12",
    "see " + "#" + "12 for the discussion",
    "the table of " + "commit" + " 03278e4",
    "a quick run at " + "a0aa4e4" + ", after the change",
    "pytest 9.2.0 (" + "Dec" + " 2026)",
    "measured on the " + "VM" + " of 2026" + "-12-21",
    "not measured: no GPU " + "was" + " lent",
])
def test_scan_catches_a_planted_trace(tmp_path, planted):
    scratch = tmp_path / "module.py"
    scratch.write_text(f'"""A module."""\n\n# {planted}\nx = 1\n')
    hits = scan([scratch], tmp_path)
    assert len(hits) >= 1 and hits[0].startswith("module.py:3: "), hits


def test_scan_leaves_product_text_alone(tmp_path):
    scratch = tmp_path / "clean.py"
    scratch.write_text("\n".join([
        "#version 330 core",
        "y = jax.lax.stop_gradient(x)  # rings theta 0..75 step 15",
        "data_hash = 'sha256:88790a24cb071369a9bdac08eebe018919e9818c1aa6a509c042754d780cf9d6'",
        "# Meseth, Mueller, Klein, OpenSG Symposium 2003, eq. 1; Rainer et al. 2019",
        "Ctrl-C stops the server; the first problem stops the run; a function that stops the watcher; signals that stop the run",
        "stale = '.out.partial-123-0123abcd'",
    ]) + "\n")
    assert scan([scratch], tmp_path) == []
    style = tmp_path / "viewer.css"
    style.write_text("body { background: " + "#" + "111; color: " + "#" + "999; }\n")
    assert scan([style], tmp_path) == []
