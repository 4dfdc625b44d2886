"""Fits that generalise: the error at views the fit never saw, i.e. what a rendered frame contains.

:func:`view_holdout_study` fits every model on every other azimuth of each view ring of every multi-view
material (:func:`btfbench.fitting.view_holdout.view_split`) and scores the held-out views, reconstructed by the
shader's 4-nearest view weights from the fitted views (:func:`btfbench.fitting.view_holdout.view_holdout`).
The ``raw`` row is the floor: the measured data of the fitted views interpolated the same way.  Every number
is measured in the run; results are cached steps of the run's store.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from btfbench.experiments.config import ModelSpec
from btfbench.experiments.context import RunContext
from btfbench.experiments.services import fit_options
from btfbench.experiments.studies import crop
from btfbench.experiments.tables import write_table
from btfbench.fitting.driver import resolved_fit_options
from btfbench.models import get_model

# btfbench.fitting.evaluation and view_holdout (jax) are imported inside the functions that need them: importing the
# study (the runner, the config checker) loads no jax.

__all__ = ["view_holdout_study", "VIEW_HOLDOUT_COLUMNS"]

#: The metric columns of the table, from the score dict of the held-out views.
VIEW_HOLDOUT_COLUMNS = {"mean_abs_luminance_error": "heldout_view_mean_abs_luminance_error",
                        "rmse": "heldout_view_rmse", "psnr": "heldout_view_psnr_db",
                        "p99_abs_luminance_error": "heldout_view_p99_abs_luminance_error",
                        "max_abs_luminance_error": "heldout_view_max_abs_luminance_error",
                        "delta_e2000": "heldout_view_delta_e2000"}


def _specs(ctx: RunContext, models) -> list[ModelSpec]:
    if models is None:
        return [s for s in ctx.config.models if s.id != "raw"]
    return [m if isinstance(m, ModelSpec) else ModelSpec(m["id"], {k: v for k, v in m.items() if k != "id"})
            for m in models]


def view_holdout_study(ctx: RunContext, models=None, every: int = 2, texels: int | None = 8,
                       stem: str = "view_holdout") -> pd.DataFrame:
    """Held-out-view errors per (material, model); writes ``<stem>.csv`` / ``<stem>.md`` into ``ctx.out``.

    ``models``: model specs (:class:`ModelSpec` or ``{"id": ..., option: value}`` dicts; default the run's
    models without ``raw``); ``every``: fit every ``every``-th azimuth per ring; ``texels``: a centred crop of
    at most ``texels`` x ``texels`` (None: the whole material).  Materials with one view (RTI) are skipped.

    One row per material and model, plus the ``raw`` floor: ``views_fitted`` / ``views_heldout``, the
    held-out-view metrics (:data:`VIEW_HOLDOUT_COLUMNS`; luminance, 1.0 = white; all lights scored),
    ``raw_floor_rmse`` and ``rmse_over_raw`` (the model's held-out-view RMSE / raw's), ``fit_seconds``.
    """
    from btfbench.fitting.evaluation import METRIC_KEYS  # lazy: jax
    from btfbench.fitting.view_holdout import view_holdout

    specs = [ModelSpec("raw")] + _specs(ctx, models)
    options = fit_options(ctx, progress=False)
    rows = []
    for name, full in ctx.materials.items():
        if full.n_views < 2:
            continue
        btf = crop(full, texels) if texels else full
        floor = None
        for spec in specs:
            model = get_model(spec.id, **spec.options)
            key = {"data_hash": btf.content_hash, "model": spec.id, "options": spec.options, "every": int(every),
                   "fit_options": resolved_fit_options(model, options).to_json()}
            res = ctx.store.step("view_holdout", key, lambda: view_holdout(btf, model, options, every=every),
                                 labels={"material": name, "model": spec.id, "label": spec.label,
                                         "data_hash": btf.content_hash}, record_keys=METRIC_KEYS)
            if res.get("error"):
                raise RuntimeError(f"view hold-out of {spec.label} on {name} failed: {res['error']}")
            value = res["value"]
            if spec.id == "raw":
                floor = value["rmse"]
            row = {"material": name, "size": f"{btf.height}x{btf.width}", "model": spec.label,
                   "views_fitted": len(value["fitted_views"]), "views_heldout": len(value["heldout_views"])}
            row.update({col: value.get(k) for k, col in VIEW_HOLDOUT_COLUMNS.items()})
            row["raw_floor_rmse"] = floor
            row["rmse_over_raw"] = value["rmse"] / floor if floor else np.nan
            row["fit_seconds"] = value["fit_wall_s"]
            rows.append(row)
    df = pd.DataFrame(rows)
    if len(df):
        write_table(df, ctx.out, stem, floatfmt=".4g", latex=False)
    return df
