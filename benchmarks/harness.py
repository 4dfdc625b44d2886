"""What every benchmark script reports beside its own numbers: the machine, the versions, wall time and peak memory.

A benchmark's ``main`` runs through :func:`run`::

    if __name__ == "__main__":
        harness.run(main, "bench_render")

:func:`run` prints one line naming the machine before the benchmark starts and one line with its wall time and
peak resident memory after it ends, and with ``--json PATH`` (taken off the command line before the script's
own parser sees it) writes a :class:`Record` of the run: the command, the machine, the library versions, the
load average before and after, wall seconds, peak RSS, everything the script printed, and any tables the
script added with :func:`table`.  ``benchmarks/make_page.py`` turns a folder of such records into
``docs/benchmarks.md``.

Peak RSS is ``getrusage``'s ``ru_maxrss``: for this process, and separately the largest of its waited-for
children (benchmarks that time the ``btfbench`` command run it as a child).
"""

from __future__ import annotations

import io
import json
import os
import platform
import resource
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

__all__ = ["Record", "machine", "versions", "peak_rss_gib", "table", "run"]

SCHEMA = "btfbench-benchmark/1"

# Distributions whose version a record lists when the benchmark imported them.
_LIBRARIES = {"btfbench": "btfbench", "numpy": "numpy", "jax": "jax", "jaxlib": "jaxlib", "jaxopt": "jaxopt",
              "optimistix": "optimistix", "scipy": "scipy", "moderngl": "moderngl", "pandas": "pandas",
              "distributed": "distributed", "mitsuba": "mitsuba", "drjit": "drjit", "flip_evaluator": "flip-evaluator",
              "skimage": "scikit-image", "colour": "colour-science", "optax": "optax"}


@dataclass
class Record:
    """One benchmark run, as written by ``--json`` (schema :data:`SCHEMA`)."""

    benchmark: str
    title: str
    command: str
    machine: dict
    versions: dict = field(default_factory=dict)
    load_average: dict = field(default_factory=dict)
    wall_s: float = 0.0
    peak_rss_gib: float = 0.0
    peak_rss_children_gib: float = 0.0
    exit_status: int = 0
    output: str = ""
    tables: list = field(default_factory=list)
    schema: str = SCHEMA


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def _gpu() -> str:
    """The NVIDIA GPUs ``nvidia-smi`` lists, else ``"none"`` (OpenGL then runs on the CPU through Mesa).

    No child process is started where ``nvidia-smi`` is not on PATH: a failed spawn would still count as a
    child of this process's size in the peak-memory figure.
    """
    tool = shutil.which("nvidia-smi")
    if tool is None:
        return "none"
    try:
        out = subprocess.run([tool, "--query-gpu=name,memory.total", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "none"
    names = [line.strip() for line in out.stdout.splitlines() if line.strip()]
    return "; ".join(names) if out.returncode == 0 and names else "none"


def machine() -> dict:
    """CPU model, logical cores (and how many this process may use), memory, GPU, OS and Python."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"cpu": _cpu_model(), "cores": os.cpu_count(), "usable_cores": usable, "memory_gib": _memory_gib(),
            "gpu": _gpu(), "os": f"{platform.system()} {platform.release()}",
            "python": platform.python_version()}


def versions() -> dict:
    """Versions of btfbench and of the libraries in :data:`_LIBRARIES` that this process imported."""
    found = {}
    for module, dist in _LIBRARIES.items():
        if module != "btfbench" and module not in sys.modules:
            continue
        try:
            found[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return found


def peak_rss_gib() -> tuple[float, float]:
    """Peak resident set size in GiB: (this process, the largest waited-for child)."""
    scale = 2**30 if sys.platform == "darwin" else 2**20  # ru_maxrss: bytes on macOS, KiB on Linux
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / scale
    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / scale
    return round(own, 3), round(child, 3)


_TABLES: list[dict] = []


def table(title: str, columns, rows) -> None:
    """Add a table to the run's record (``columns``: names; ``rows``: lists of values, one per column)."""
    columns = [str(c) for c in columns]
    rows = [[_plain(v) for v in row] for row in rows]
    if any(len(r) != len(columns) for r in rows):
        raise ValueError(f"table {title!r}: every row needs {len(columns)} values")
    _TABLES.append({"title": title, "columns": columns, "rows": rows})


def _plain(v):
    if hasattr(v, "item"):
        v = v.item()
    if isinstance(v, float):
        return round(v, 6)
    return v if isinstance(v, (int, str, bool)) or v is None else str(v)


class _Tee(io.TextIOBase):
    """Writes to the real stream and keeps a copy."""

    def __init__(self, stream):
        self.stream, self.parts = stream, []

    def write(self, s):
        self.parts.append(s)
        return self.stream.write(s)

    def flush(self):
        self.stream.flush()

    def isatty(self):
        return self.stream.isatty()

    def fileno(self):
        return self.stream.fileno()


def _take_json_option(argv: list[str]) -> tuple[list[str], Path | None]:
    rest, path, i = [], None, 0
    while i < len(argv):
        a = argv[i]
        if a == "--json":
            if i + 1 >= len(argv):
                raise SystemExit("--json needs a file name")
            path, i = Path(argv[i + 1]), i + 2
            continue
        if a.startswith("--json="):
            path = Path(a.split("=", 1)[1])
        else:
            rest.append(a)
        i += 1
    return rest, path


def _write_json(path: Path, record: Record) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    try:
        tmp.write_text(json.dumps(asdict(record), indent=1) + "\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def run(main, name: str, title: str | None = None) -> None:
    """Run a benchmark's ``main()`` with the machine line, the wall/peak-memory line and ``--json PATH``.

    Arguments:
        main: the script's entry point; it parses ``sys.argv`` itself (``--json`` is removed first).
        name: the benchmark's name in its record (the script's stem).
        title: one line saying what it measures (default: the first line of the script's docstring).
    """
    argv, json_path = _take_json_option(sys.argv[1:])
    command = " ".join([f"python benchmarks/{name}.py", *(shlex.quote(a) for a in argv)])
    sys.argv[1:] = argv
    if title is None:
        doc = sys.modules["__main__"].__doc__ or name
        title = doc.strip().splitlines()[0]
    info = machine()
    print(f"machine: {info['cpu']}, {info['usable_cores']} of {info['cores']} cores, {info['memory_gib']} GiB, "
          f"GPU {info['gpu']}; load average {os.getloadavg()[0]:.2f}", flush=True)
    tee = _Tee(sys.stdout)
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    status = 0
    sys.stdout = tee
    try:
        result = main()
        status = result if isinstance(result, int) else 0
    except SystemExit as e:
        status = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.stdout = tee.stream
        wall = time.perf_counter() - t0
        own, child = peak_rss_gib()
        print(f"wall {wall:.1f} s; peak RSS {own:.2f} GiB (largest child process {child:.2f} GiB)", flush=True)
    if json_path is not None:
        record = Record(benchmark=name, title=title, command=command, machine=info, versions=versions(),
                        load_average={"start": round(load_start, 2), "end": round(os.getloadavg()[0], 2)},
                        wall_s=round(wall, 2), peak_rss_gib=own, peak_rss_children_gib=child,
                        exit_status=status, output="".join(tee.parts), tables=list(_TABLES))
        _write_json(json_path, record)
        print(f"record: {json_path}")
    raise SystemExit(status)
