"""Typed results of the run's steps: what each step returns, what later steps and the report read.

Each output step of :func:`btfbench.experiments.runner.run` returns one of these frozen records; the runner keeps
them in :class:`RunResults` (one attribute per section, ``None`` where the section did not run) and
:mod:`btfbench.experiments.report` writes ``REPORT.md`` from their attributes.  (Named ``step_results`` because
``experiments/results/`` holds committed run outputs.)

The records hold pandas frames, so they compare by identity (``eq=False``) rather than by value.
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

__all__ = ["Table1Result", "ViewHoldoutResult", "AsymmetryResult", "Figure4Result", "NeuralTrainingResult",
           "RenderResult", "ParetoResult", "StabilityResult",
           "BudgetResult", "RealDataResult", "SynthesisResult", "ImageEvalResult",
           "RateDistortionResult", "RunResults"]


@dataclass(frozen=True, eq=False)
class Table1Result:
    """Table 1: ``entries`` is the tidy per-(material, model) frame of ``table1.csv`` (read by pareto, budget and
    the report's findings); ``paper_layout`` and ``all`` are the two views of ``table1.md``;
    ``clean_vs_measured`` (``table1_clean_vs_measured.csv``) puts clean and measured-like captures of the same
    material side by side with the paper's values and ratios (None when the config has no such pair)."""

    entries: pd.DataFrame
    paper_layout: pd.DataFrame
    all: pd.DataFrame
    markdown: str
    clean_vs_measured: pd.DataFrame | None = None


@dataclass(frozen=True, eq=False)
class ViewHoldoutResult:
    """Held-out views (``view_holdout.csv``, :func:`btfbench.experiments.generalisation.view_holdout_study`): one
    row per (material, model), the ``raw`` interpolation floor included."""

    table: pd.DataFrame


@dataclass(frozen=True, eq=False)
class AsymmetryResult:
    """Figure 3: per material the energy-series discontinuities and the RF-vs-LF biquadratic errors
    (``asymmetry.csv`` is ``table`` without the ``texel`` column)."""

    table: pd.DataFrame


@dataclass(frozen=True, eq=False)
class Figure4Result:
    """Figure 4: mean |dY| of every shown image (material, model, view_theta)."""

    summary: pd.DataFrame


@dataclass(frozen=True, eq=False)
class NeuralTrainingResult:
    """Neural training curves (:mod:`btfbench.experiments.neural_training`): one row per neural fit of the run
    (``neural_training.csv``), or None when the run has none with a recorded curve."""

    table: pd.DataFrame | None


@dataclass(frozen=True, eq=False)
class RenderResult:
    """Renders: the per-model summary ``table`` (frame time; float16 failures per scene, summed over materials,
    and their total), the report paragraph ``text``, the device, every render (``all``: one row per material,
    model and scene, read by stability), float16 failures per ``(material, label)`` summed over the scenes and
    the mean GL frame time per model label (read by pareto; empty on the CPU reference)."""

    table: pd.DataFrame
    text: str
    device: str
    all: pd.DataFrame
    f16_bad_pixels: dict[tuple[str, str], int]
    render_ms: dict[str, float]


@dataclass(frozen=True, eq=False)
class ParetoResult:
    """Speed/memory vs accuracy: one row per (material, axis, model) with its ``pareto`` flag."""

    table: pd.DataFrame


@dataclass(frozen=True, eq=False)
class StabilityResult:
    """Stability in two tables: ``convergence`` (``stability_convergence.csv``: the full-size Table 1 fits) and
    ``crop`` (``stability_crop.csv``: fits on a centred ``texels x texels`` crop with ``noise`` sigmas and
    ``sparse`` lights)."""

    convergence: pd.DataFrame
    crop: pd.DataFrame
    texels: int
    noise: list[float]
    sparse: int


@dataclass(frozen=True, eq=False)
class BudgetResult:
    """The cheapest model per error budget (``choice``), per texel (``adaptive``, klobe) and per scene;
    ``flip_budget``: the budget in FLIP units when the image-space evaluation ran (else None)."""

    choice: pd.DataFrame
    adaptive: pd.DataFrame
    scene: pd.DataFrame
    luminance_budget: float
    delta_e_budget: float
    flip_budget: float | None = None


@dataclass(frozen=True, eq=False)
class RealDataResult:
    """Real RTI captures with held-out lights; ``table`` is ``None`` (and ``note`` says why) when skipped."""

    table: pd.DataFrame | None
    note: str | None = None
    holdout: float | None = None
    max_size: int | None = None


@dataclass(frozen=True, eq=False)
class SynthesisResult:
    quality: pd.DataFrame
    memory: pd.DataFrame
    text: str


@dataclass(frozen=True, eq=False)
class ImageEvalResult:
    """Image-space evaluation (:mod:`btfbench.experiments.image_eval_study`): ``table`` one row per (material,
    model) (``image_eval.csv``), ``per_frame`` one row per (material, model, frame) (``image_eval_frames.csv``),
    ``info`` per material (protocol, exposure, truth kind, timings, the grid's frames); ``table`` is None (and
    ``note`` says why) when the config has no ``[image_eval]``."""

    table: pd.DataFrame | None
    per_frame: pd.DataFrame | None
    note: str | None = None
    device: str | None = None
    frames: int | None = None
    size: int | None = None
    info: dict | None = None


@dataclass(frozen=True, eq=False)
class RateDistortionResult:
    """The rate-distortion study (:mod:`btfbench.experiments.rd_study`): ``table`` one row per (material,
    operating point, precision) with its hull marks (``rd.csv``), ``bd_rate`` per (material, family) against PTM
    (``rd_bd_rate.csv``), ``budget`` the cheapest hull points per budget (``rd_budget.csv``); ``table`` is None
    (and ``note`` says why) when the config has no ``[rate_distortion]``."""

    table: pd.DataFrame | None
    bd_rate: pd.DataFrame | None
    budget: pd.DataFrame | None
    note: str | None = None
    device: str | None = None
    frames: int | None = None
    size: int | None = None
    holdout: float | None = None
    precisions: list | None = None
    flip_budget: float | None = None
    psnr_budget: float | None = None


@dataclass(slots=True)
class RunResults:
    """The results of the sections that ran (``slots``: a misspelt section cannot be stored).

    Figure 5 writes figures only, so it has no result here.
    """

    table1: Table1Result | None = None
    figure3: AsymmetryResult | None = None
    figure4: Figure4Result | None = None
    neural_training: NeuralTrainingResult | None = None
    renders: RenderResult | None = None
    pareto: ParetoResult | None = None
    stability: StabilityResult | None = None
    view_holdout: ViewHoldoutResult | None = None
    budget: BudgetResult | None = None
    real_data: RealDataResult | None = None
    synthesis: SynthesisResult | None = None
    image_eval: ImageEvalResult | None = None
    rate_distortion: RateDistortionResult | None = None
    total_seconds: float | None = None
