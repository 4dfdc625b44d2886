"""The state one run carries through its steps: config, store, materials, the fitted entries, results, figures."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from collections import OrderedDict
from typing import Any, Callable

from btfbench.experiments.config import Config, ModelSpec
from btfbench.experiments.stages import StageClock
from btfbench.experiments.step_results import RunResults
from btfbench.experiments.store import Store
from btfbench.fitting.memo import StageMemo

__all__ = ["FitEntry", "FitCache", "RunContext", "fit_nbytes"]


def fit_nbytes(fit) -> int:
    """Bytes of a fit's arrays in memory (parameters, colour, statistics)."""
    arrays = list(fit.params.values()) + list(fit.stats.values()) + ([fit.colour] if fit.colour is not None else [])
    return int(sum(getattr(a, "nbytes", 0) for a in arrays))


class FitCache:
    """The fits a run reads back from its fit cache, the most recently used kept while their bytes stay within
    ``budget`` (the rest read again when asked for)."""

    def __init__(self, budget: int):
        self.budget = int(budget)
        self._fits: OrderedDict[str, tuple[Any, int]] = OrderedDict()

    def get(self, name: str, load: Callable[[], Any]):
        if name in self._fits:
            self._fits.move_to_end(name)
            return self._fits[name][0]
        fit = load()
        size = fit_nbytes(fit)
        self._fits[name] = (fit, size)
        while len(self._fits) > 1 and sum(n for _, n in self._fits.values()) > self.budget:
            self._fits.popitem(last=False)
        return fit


@dataclass
class FitEntry:
    """One fitted (material, model) of a run.  ``fit`` is the fit itself, or after :meth:`spill` a loader that
    reads it back from the run's fit cache when a section asks for it (:class:`FitCache`), so that a run of
    large materials does not hold every fit in memory at once."""

    material: str
    spec: ModelSpec
    _fit: Any
    key: dict
    score: dict
    fit_seconds: float
    cached: bool
    bytes_per_texel: float
    _load: Callable[[], Any] | None = field(default=None, repr=False)

    @property
    def fit(self):
        return self._fit if self._load is None else self._load()

    def spill(self, load: Callable[[], Any]) -> None:
        """Drop the fit from memory; ``load()`` returns it again (the same values: it is read from the cache)."""
        self._fit, self._load = None, load

    def summary(self) -> str:
        """The runner's one-line progress message for this entry."""
        return (f"[fit] {self.material} {self.spec.label}: mean |dY| = {self.score['mean_abs_luminance_error']:.5f}, "
                f"{self.bytes_per_texel:.0f} B/texel, {'cached' if self.cached else f'{self.fit_seconds:.1f} s'}")


#: A fitted entry whose arrays take more than this is kept in the fit cache on disk, not in memory, once scored
#: (a 256^2 per-view fit of klobe, PTM or PCA is 190-235 MB; every fit at 64^2 stays in memory).
SPILL_BYTES = 64 << 20
#: The bytes of spilled fits a run keeps loaded at a time (:class:`FitCache`): about one 256^2 material's fits.
FIT_CACHE_BYTES = 768 << 20


@dataclass
class RunContext:
    config: Config
    store: Store
    out: Path
    quick: bool
    materials: dict[str, Any] = field(default_factory=dict)
    #: The config's materials this run was restricted to (``btfbench run --materials``), None: all of them.
    materials_filter: tuple[str, ...] | None = None
    entries: list[FitEntry] = field(default_factory=list)
    results: RunResults = field(default_factory=RunResults)
    figures: dict[str, list[str]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    #: Cache keys (JSON) of the fits :func:`btfbench.experiments.services.prefit` made in this run: loaded by
    #: ``fit_model`` like cached ones, but recorded as fitted here.
    prefitted: set[str] = field(default_factory=set)
    #: Intermediate fit states shared by this run's fits (:mod:`btfbench.fitting.memo`: klobe's k = 1..4 fits on
    #: one BTF solve each stage once).
    stage_memo: StageMemo = field(default_factory=StageMemo)
    #: Time and peak memory of the run's stages (the report's last table).
    clock: StageClock = field(default_factory=StageClock)
    #: Fits of more than :data:`SPILL_BYTES` are dropped after their score and read back through this cache.
    fit_cache: FitCache = field(default_factory=lambda: FitCache(FIT_CACHE_BYTES))

    def entry(self, material: str, label: str) -> FitEntry | None:
        for e in self.entries:
            if e.material == material and e.spec.label == label:
                return e
        return None

    def add_figure(self, section: str, path: Path) -> None:
        self.figures.setdefault(section, []).append(Path(path).relative_to(self.out).as_posix())
