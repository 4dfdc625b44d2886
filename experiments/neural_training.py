"""The report's training curves of the run's neural fits: minibatch loss over the optimiser steps.

Every fitted entry of the ``neural`` family (:mod:`btfbench.models.neural`) records its training in
``fit.record["training"]``: the loss curve (window means of the per-step minibatch MSE, ``loss_curve_every``
steps per window), the final training MSE over every fitted sample, the schedule and the throughput.  This step
draws the curves (``neural_training.png``, one line per material and neural model, log loss over steps) and
writes ``neural_training.csv`` / ``.md``: per fit its steps, minibatch, the loss of the first and last window,
the final training MSE, the passes over the fitted samples, the training seconds and samples per second.
Entries without a recorded curve (a fit stored without one) are left out; without any the step writes nothing.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from btfbench.experiments.context import RunContext
from btfbench.experiments.plotting import plt, save_figure
from btfbench.experiments.step_results import NeuralTrainingResult
from btfbench.experiments.tables import write_table

__all__ = ["neural_training", "neural_training_section", "curve_steps"]


def curve_steps(n_windows: int, every: int) -> np.ndarray:
    """The optimiser step at the centre of each of ``n_windows`` loss-curve windows of ``every`` steps."""
    return (np.arange(int(n_windows)) + 0.5) * int(every)


def _row(material: str, label: str, training: dict, fitted_samples: int) -> dict:
    curve = training["loss_curve"]
    samples = training.get("samples")
    return {"material": material, "model": label, "steps": training.get("steps"), "batch": training.get("batch"),
            "first_window_mse": float(curve[0]), "last_window_mse": float(curve[-1]),
            "final_train_mse": training.get("final_train_mse"),
            "passes_over_samples": float(samples / fitted_samples) if samples and fitted_samples else np.nan,
            "train_seconds": training.get("train_seconds"), "samples_per_s": training.get("samples_per_s")}


def neural_training(ctx: RunContext) -> NeuralTrainingResult:
    """Draw and tabulate the training curves of every neural entry of the run (module docstring)."""
    rows, curves = [], []
    for e in ctx.entries:
        training = ((e.fit.record or {}).get("training") or {}) if e.spec.id == "neural" else {}
        if not training.get("loss_curve"):
            continue
        btf = ctx.materials[e.material]
        fitted = int(btf.n_views) * int(btf.n_lights) * int(btf.height) * int(btf.width)
        rows.append(_row(e.material, e.spec.label, training, fitted))
        curves.append((e.material, e.spec.label, training))
    if not rows:
        return NeuralTrainingResult(table=None)
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for material, label, training in curves:
        curve = np.asarray(training["loss_curve"], float)
        ax.plot(curve_steps(len(curve), training["loss_curve_every"]), curve, label=f"{material}: {label}", lw=1.2)
    ax.set_yscale("log")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("minibatch MSE (luminance)")
    ax.set_title("neural training curves", fontsize=10)
    ax.legend(fontsize=6)
    fig.tight_layout()
    path = ctx.out / "neural_training.png"
    save_figure(fig, path)
    ctx.add_figure("neural_training", path)
    table = pd.DataFrame(rows)
    write_table(table, ctx.out, "neural_training", floatfmt=".4g", latex=False)
    return NeuralTrainingResult(table=table)


def neural_training_section(ctx: RunContext) -> str:
    """The report section ("" when the run has no neural fit with a training curve)."""
    r = ctx.results.neural_training
    if r is None or r.table is None or not len(r.table):
        return ""
    figs = "\n".join(f"![{p}]({p})" for p in ctx.figures.get("neural_training", []))
    t = r.table
    worst = t.loc[t["final_train_mse"].astype(float).idxmax()]
    return "\n".join([
        "## Neural training curves", "",
        "Minibatch mean squared luminance error over the optimiser steps of every neural fit of the run (each point "
        "the mean of a window of steps; optax Adam with a warm-up and cosine decay, `models/neural.py`); the table "
        "gives the loss of the first and last window, the final training MSE over every fitted sample and the "
        "passes over the fitted samples that the schedule makes.", "", figs, "",
        t.to_markdown(index=False, floatfmt=".4g"), "",
        f"Highest final training MSE: {worst['material']} ({float(worst['final_train_mse']):.4g}, "
        f"{float(worst['passes_over_samples']):.3g} passes over its samples).", ""])
