"""Cache and records of an experiment run.

Everything a run computes is a *step* keyed by what determines it (data content hash, model id, options,
fit options, code version).  A step's result is a JSON file written atomically under ``<out>/cache/``; fitted
models are saved with :meth:`btfbench.models.base.Fit.save` (also atomic).  A rerun finds them and is fast; an
interrupted run resumes from the steps already written; ``force=True`` recomputes fits and scores.

Each step also yields a record (kind, material, model, options, data hash, times, memory, errors, and
``cached``; a score record also carries its metric values, so every table can be audited from the records);
:meth:`Store.write_records` writes ``records.jsonl`` once at the end, atomically.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import threading
import time
from pathlib import Path
from typing import Any, Callable

from btfbench.data.files import atomic_write_bytes, atomic_write_text, json_default, to_json
from btfbench.data.provenance import code_version as fit_code_version

__all__ = ["Store", "code_version", "stable_hash"]

def code_version() -> str:
    """Package version plus the library source hash (so a code change invalidates cached fits)."""
    v = fit_code_version()
    return f"{v['package']}+{v['source'][:12]}"


def stable_hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=json_default).encode()).hexdigest()[:20]


class Store:
    """Step cache and record list for one output folder."""

    def __init__(self, out: Path, force: bool = False, version: str | None = None):
        """``version``: the :func:`code_version` the cache keys carry (None: this process's; a Dask task gets the
        driver's, checked once against its worker's, so that no task runs ``git describe`` again)."""
        self.out = Path(out)
        self.cache = self.out / "cache"
        self.cache.mkdir(parents=True, exist_ok=True)
        self.force = force
        self._records: list[dict] = []
        self._local = threading.local()
        self.version = code_version() if version is None else version

    @property
    def records(self) -> list[dict]:
        """The run's records, in the order they were made; inside :meth:`buffered_records`, that thread's
        buffer."""
        buffer = getattr(self._local, "buffer", None)
        return self._records if buffer is None else buffer

    @contextlib.contextmanager
    def buffered_records(self):
        """Records made in this thread inside the block go to a list of their own (yielded), not to the run's:
        steps run side by side in threads, and the caller adds their lists in a fixed order, so that
        ``records.jsonl`` does not depend on which thread finished first."""
        self._local.buffer = []
        try:
            yield self._local.buffer
        finally:
            self._local.buffer = None

    # --- JSON steps --------------------------------------------------------------------------------
    def step(self, kind: str, key: dict, compute: Callable[[], dict], labels: dict | None = None,
             recompute: bool | None = None, record_keys=()) -> dict:
        """Return the cached result of step ``(kind, key)`` or compute, cache and record it.

        ``compute()`` returns a JSON-serialisable dict.  The record gets ``kind``, the labels, ``seconds``
        (compute wall time; of the original computation when cached), ``cached``, and the value's
        ``data_hash``, ``memory_bytes`` and ``record_keys`` entries (a score's metrics).
        """
        full_key = dict(key, kind=kind, code_version=self.version)
        digest = stable_hash(full_key)
        path = self.cache / "steps" / kind / f"{digest}.json"
        redo = self.force if recompute is None else recompute
        if path.is_file() and not redo:
            result = json.loads(path.read_text())
            cached = True
        else:
            t0 = time.perf_counter()
            try:
                value = compute()
                error = None
            except Exception as exc:  # noqa: BLE001 - a failed step is recorded, the run goes on
                value, error = {}, f"{type(exc).__name__}: {exc}"
            result = {"key": full_key, "value": value, "seconds": time.perf_counter() - t0, "error": error}
            if error is None:
                atomic_write_text(path, to_json(result, indent=1))
            cached = False
        rec = {"kind": kind, **(labels or {}), "seconds": result["seconds"], "cached": cached,
               "error": result.get("error"), "step": digest}
        wanted = {"data_hash", "memory_bytes", *record_keys}
        rec.update({k: v for k, v in result["value"].items() if k in wanted})
        self.records.append(rec)
        return result

    # --- fits --------------------------------------------------------------------------------------
    def fit_path(self, key: dict) -> Path:
        return self.cache / "fits" / stable_hash(dict(key, code_version=self.version))

    def write_records(self, path: Path | None = None) -> Path:
        path = path or (self.out / "records.jsonl")
        lines = "".join(to_json(r, sort_keys=True) + "\n" for r in self._records)
        return atomic_write_text(path, lines)
