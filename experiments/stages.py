"""Time and peak memory of a run's stages (generate, fit, score, each output section), for the report's last table.

:class:`StageClock` times each block of work ``with clock.stage("fit", "corduroy ptm"):`` and records the peak
resident set size of the process during it.  Peak per stage, not per process lifetime: on Linux the kernel's
high-water mark (``VmHWM`` in ``/proc/self/status``) is reset to the current RSS at the start of each stage
(writing ``5`` to ``/proc/self/clear_refs``) and read at its end.  Where that is not possible (another OS, a
kernel that refuses the reset) the peak is the process's lifetime high-water mark from ``getrusage``, which
can only overstate a stage's peak, and :attr:`StageClock.per_stage` is False so the report says so.

RSS counts the pages of memory-mapped files the process has touched; btfbench's streamed reads hand those back
after each slice (:func:`btfbench.data.container.release_pages`), so the figures are the working set of each
stage, not the size of the data it passed over.  Memory of other processes (Dask workers, browsers, path
tracers in a subprocess) is not included.
"""

from __future__ import annotations

import resource
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

__all__ = ["StageClock", "StageTime", "peak_rss_bytes", "reset_peak_rss", "stage_table"]

_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")
_GIB = float(1 << 30)


def _status_kib(key: str) -> int | None:
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def reset_peak_rss() -> bool:
    """Reset this process's peak RSS (``VmHWM``) to its current RSS; False where the OS does not allow it."""
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return _status_kib("VmHWM") is not None


def peak_rss_bytes() -> int:
    """This process's peak RSS in bytes: ``VmHWM`` since the last :func:`reset_peak_rss` (Linux), else the
    lifetime maximum (``getrusage``: kilobytes on Linux, bytes on macOS)."""
    kib = _status_kib("VmHWM")
    if kib is not None:
        return kib * 1024
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(peak if sys.platform == "darwin" else peak * 1024)


@dataclass
class StageTime:
    """One timed block: its stage (``generate``, ``fit``, ``score`` or a section name), what it worked on, its
    wall time in seconds and the peak RSS during it in bytes."""

    stage: str
    item: str
    seconds: float
    peak_bytes: int


@dataclass
class StageClock:
    """Times the blocks of a run (:meth:`stage`) and keeps them in order (:attr:`times`)."""

    times: list[StageTime] = field(default_factory=list)
    #: Whether every peak is the stage's own (the high-water mark reset before each stage).
    per_stage: bool = True
    #: Whether the steps ran in Dask worker processes (each peak then that of the worker that ran the step).
    workers: bool = False

    @contextmanager
    def stage(self, stage: str, item: str = ""):
        """Time the ``with`` block as one ``stage`` (recorded also when it raises: its time was spent)."""
        self.per_stage = reset_peak_rss() and self.per_stage
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.times.append(StageTime(stage, item, time.perf_counter() - t0, peak_rss_bytes()))


def stage_table(times: list[StageTime], total_seconds: float | None = None) -> pd.DataFrame:
    """One row per stage in order of first appearance: ``stage``, ``steps`` (timed blocks), ``seconds`` (their
    sum), ``peak_gib`` (the largest peak of its blocks), then a ``total`` row: the run's wall time
    (``total_seconds``, else the sum of the stages) and the largest peak of all."""
    if not times:
        return pd.DataFrame(columns=["stage", "steps", "seconds", "peak_gib"])
    df = pd.DataFrame([{"stage": t.stage, "seconds": t.seconds, "peak_gib": t.peak_bytes / _GIB} for t in times])
    rows = df.groupby("stage", sort=False).agg(steps=("seconds", "size"), seconds=("seconds", "sum"),
                                               peak_gib=("peak_gib", "max")).reset_index()
    total = {"stage": "total", "steps": int(rows["steps"].sum()),
             "seconds": float(total_seconds if total_seconds is not None else rows["seconds"].sum()),
             "peak_gib": float(rows["peak_gib"].max())}
    return pd.concat([rows, pd.DataFrame([total])], ignore_index=True)
