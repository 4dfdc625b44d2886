"""The state one run carries through its steps: config, store, materials, the fitted entries, results, figures."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from btfbench.experiments.config import Config, ModelSpec
from btfbench.experiments.stages import StageClock
from btfbench.experiments.step_results import RunResults
from btfbench.experiments.store import Store
from btfbench.fitting.memo import StageMemo

__all__ = ["FitEntry", "RunContext"]


@dataclass
class FitEntry:
    material: str
    spec: ModelSpec
    fit: Any
    key: dict
    score: dict
    fit_seconds: float
    cached: bool
    bytes_per_texel: float

    def summary(self) -> str:
        """The runner's one-line progress message for this entry."""
        return (f"[fit] {self.material} {self.spec.label}: mean |dY| = {self.score['mean_abs_luminance_error']:.5f}, "
                f"{self.bytes_per_texel:.0f} B/texel, {'cached' if self.cached else f'{self.fit_seconds:.1f} s'}")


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

    def entry(self, material: str, label: str) -> FitEntry | None:
        for e in self.entries:
            if e.material == material and e.spec.label == label:
                return e
        return None

    def add_figure(self, section: str, path: Path) -> None:
        self.figures.setdefault(section, []).append(Path(path).relative_to(self.out).as_posix())
