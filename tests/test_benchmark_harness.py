"""The benchmark harness (benchmarks/harness.py) and the page made from its records (benchmarks/make_page.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"

SCRIPT = '''"""Adds two tables and prints a line."""
import sys
sys.path.insert(0, {bench!r})
import harness

def main():
    print("measured 3 things")
    harness.table("rates", ["model", "fields/s"], [["klobe", 1234.5], ["ptm", 99]])
    return {status}

if __name__ == "__main__":
    harness.run(main, "bench_fake")
'''


def _run(tmp_path: Path, *args: str, status: int = 0) -> subprocess.CompletedProcess:
    script = tmp_path / "bench_fake.py"
    script.write_text(SCRIPT.format(bench=str(BENCH), status=status))
    return subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, timeout=120)


def _make_page():
    sys.path.insert(0, str(BENCH))
    try:
        import make_page
    finally:
        sys.path.remove(str(BENCH))
    return make_page


def test_record_holds_machine_memory_output_and_tables(tmp_path):
    out = tmp_path / "rec" / "bench_fake.json"
    proc = _run(tmp_path, "--size", "4", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("machine: ")
    assert "peak RSS" in proc.stdout.splitlines()[-2]
    rec = json.loads(out.read_text())
    assert rec["schema"] == "btfbench-benchmark/1"
    assert rec["command"] == "python benchmarks/bench_fake.py --size 4"  # --json is not part of the command
    assert rec["title"] == "Adds two tables and prints a line."
    assert rec["output"] == "measured 3 things\n"
    assert set(rec["machine"]) >= {"cpu", "cores", "usable_cores", "memory_gib", "gpu"}
    assert rec["machine"]["cores"] >= 1 and rec["machine"]["memory_gib"] > 0
    assert 0.001 < rec["peak_rss_gib"] < 64
    assert rec["tables"] == [{"title": "rates", "columns": ["model", "fields/s"],
                              "rows": [["klobe", 1234.5], ["ptm", 99]]}]
    assert "btfbench" in rec["versions"]
    assert not list(out.parent.glob(".*partial"))


def test_exit_status_is_kept(tmp_path):
    out = tmp_path / "r.json"
    proc = _run(tmp_path, "--json", str(out), status=3)
    assert proc.returncode == 3
    assert json.loads(out.read_text())["exit_status"] == 3


def test_page_shows_every_record_and_check_detects_staleness(tmp_path):
    make_page = _make_page()
    results = tmp_path / "results"
    assert _run(tmp_path, "--json", str(results / "bench_fake.json")).returncode == 0
    page = tmp_path / "benchmarks.md"
    assert make_page.main(["--results", str(results), "--out", str(page)]) == 0
    text = page.read_text()
    assert "## bench_fake" in text and "python benchmarks/bench_fake.py" in text
    assert "| klobe | 1234.5 |" in text and "| peak RSS |" in text and "| CPU |" in text
    assert make_page.main(["--results", str(results), "--out", str(page), "--check"]) == 0
    page.write_text(text + "hand edit\n")
    assert make_page.main(["--results", str(results), "--out", str(page), "--check"]) == 1


def test_page_refuses_a_record_of_another_schema(tmp_path):
    make_page = _make_page()
    (tmp_path / "x.json").write_text(json.dumps({"schema": "other/1"}))
    with pytest.raises(SystemExit, match="x.json: not a btfbench-benchmark/1 record"):
        make_page.load_records(tmp_path)


def test_committed_benchmark_page_is_generated_from_the_committed_records():
    make_page = _make_page()
    assert make_page.main(["--check"]) == 0, "docs/benchmarks.md is stale: run python benchmarks/make_page.py"
