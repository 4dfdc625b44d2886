"""Intermediate fit states shared between the fits of one process, with their fit time accounted.

A k-lobe fit (:mod:`btfbench.models.klobe`) is staged: stage j starts from stage j - 1's solution, so the fit of
k = 3 computes, on its way, exactly the stage-1 and stage-2 solutions of the fits of k = 1 and k = 2 on the same
fields and settings.  An experiment that fits k = 1..4 on one BTF (Table 1) would solve stages 1..4 ten times
instead of four.  A :class:`StageMemo` keeps the stage states of every fit made with it (keyed by the content of
the fields, the lights and every setting of the solve, so a state is only ever reused where the fit would have
computed it bit for bit), and a later fit continues from the deepest stored stage.

Fit time.  A fit that continues from states another fit stored did not pay for those stages, but the record's
``fit_wall_s`` must be the time of the fit made from scratch (the speed tables compare it across models).  So
the driver (:func:`btfbench.fitting.driver.fit_btf`) adds to the fit's own wall time the ``fit_wall_s`` of every
fit it took states from (itself measured the same way), and likewise ``compile_s``; the record keeps its own
times apart (``own_wall_s``, ``own_compile_s``) and names those fits (``continued_from``).  The sum is an upper
bound of the from-scratch time: the per-pass work outside the stages (reading the chunks, normalising, the final
pinned form, the colour) is counted once per fit in the chain instead of once, and a state taken from a fit of
more stages is charged that fit's whole time.  ``benchmarks/bench_stage_memo.py`` measures both side by side.

Only states of a finished fit are served (a fit that failed or was interrupted never reports its time), and a
fit's own states are not served back to it.  States are host (numpy) arrays; the memo holds at most
``max_bytes`` of them, dropping the least recently used.

A fit reaches the memo through :func:`active`: the driver opens a :class:`MemoSession` for the fit and makes it
active (:func:`using`) on every thread that fits one of its tiles, so the model's ``fit_chunk`` signature stays
the same; code that calls a model directly (tests, benchmarks) runs without one.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import threading
from collections import OrderedDict

import numpy as np

__all__ = ["StageMemo", "MemoSession", "active", "using", "content_key", "DEFAULT_MAX_BYTES"]

#: Default cap on the bytes of stored states (a 64^2 x 81-view klobe fit's stages 1..4 take about 70 MB).
DEFAULT_MAX_BYTES = 1 << 30

_local = threading.local()
_ids = itertools.count(1)


def content_key(*parts) -> str:
    """A hex digest of ``parts``: numpy arrays by dtype, shape and bytes, anything else by ``repr``."""
    h = hashlib.blake2b(digest_size=20)
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(f"{part.dtype.str}{part.shape}".encode())
            h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update(repr(part).encode())
        h.update(b"\x00")
    return h.hexdigest()


class StageMemo:
    """States keyed by ``(key, stage)``, each with the fit that stored it (thread-safe).

    ``max_bytes``: the most bytes of states held (least recently used dropped first); 0 disables storing."""

    def __init__(self, max_bytes: int = DEFAULT_MAX_BYTES):
        self.max_bytes = int(max_bytes)
        self._states: OrderedDict = OrderedDict()  # (key, stage) -> (state tuple, source id, nbytes)
        self._finished: dict[int, dict] = {}  # source id -> {"label", "fit_wall_s", "compile_s"}
        self._bytes = 0
        self._lock = threading.Lock()

    @property
    def nbytes(self) -> int:
        with self._lock:
            return self._bytes

    def session(self, label: str) -> MemoSession:
        """A new session for one fit, ``label`` naming it in the records of the fits that continue from it."""
        return MemoSession(self, next(_ids), str(label))

    def _put(self, key: str, stage: int, state: tuple, source: int) -> None:
        state = tuple(np.asarray(x) for x in state)
        size = sum(x.nbytes for x in state)
        with self._lock:
            if (key, stage) in self._states or size > self.max_bytes:
                return  # the first fit to store a stage keeps it (in ascending k: the fit of exactly that k)
            self._states[key, stage] = (state, source, size)
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, (_, _, dropped) = self._states.popitem(last=False)
                self._bytes -= dropped

    def _get(self, key: str, stage: int, reader: int):
        with self._lock:
            entry = self._states.get((key, stage))
            if entry is None or entry[1] == reader or entry[1] not in self._finished:
                return None
            self._states.move_to_end((key, stage))
            return entry[0], entry[1]

    def _finish(self, source: int, info: dict) -> None:
        with self._lock:
            self._finished[source] = dict(info)

    def finished(self, source: int) -> dict:
        with self._lock:
            return dict(self._finished[source])


class MemoSession:
    """One fit's view of a :class:`StageMemo`: stores its states, takes others' and notes whose it took."""

    def __init__(self, memo: StageMemo, source: int, label: str):
        self.memo, self.source, self.label = memo, source, label
        self._used: set[int] = set()
        self._lock = threading.Lock()

    def stages(self, key: str, upto: int) -> list[tuple]:
        """The stored states of stages ``1..J`` for ``key``, the longest such run with ``J <= upto`` (``[]``:
        none); the fit that stored stage J is noted as one this fit continued from."""
        found, source = [], None
        for stage in range(1, int(upto) + 1):
            hit = self.memo._get(key, stage, self.source)
            if hit is None:
                break
            found.append(hit[0])
            source = hit[1]
        if source is not None:
            with self._lock:
                self._used.add(source)
        return found

    def put(self, key: str, stage: int, state: tuple) -> None:
        """Store this fit's state of ``stage`` for ``key`` (served once this fit has finished)."""
        self.memo._put(key, int(stage), state, self.source)

    def continued_from(self) -> list[dict]:
        """``{"label", "fit_wall_s", "compile_s"}`` of every fit this one took states from, in the order they
        were made."""
        with self._lock:
            used = sorted(self._used)
        return [self.memo.finished(source) for source in used]

    def finish(self, fit_wall_s: float, compile_s: float) -> None:
        """Mark this fit finished, with its (from-scratch) times: its states are served from now on."""
        self.memo._finish(self.source, {"label": self.label, "fit_wall_s": float(fit_wall_s),
                                        "compile_s": float(compile_s)})


def active() -> MemoSession | None:
    """The session of the fit running on this thread (:func:`using`), or ``None``."""
    return getattr(_local, "session", None)


@contextlib.contextmanager
def using(session: MemoSession | None):
    """Make ``session`` the active one on this thread for the block (``None``: no memo)."""
    previous = getattr(_local, "session", None)
    _local.session = session
    try:
        yield session
    finally:
        _local.session = previous
