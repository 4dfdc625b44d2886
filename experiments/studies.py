"""Beyond the paper: stability, the cheapest model a scene needs, real RTI data, texture-synthesis memory.

Every number here is measured in the run; the report quotes these tables.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from btfbench.data.colour import luminance
from btfbench.data.container import BTF
from btfbench.data.io.rti import read_rti
from btfbench.data.quality import photometric_outliers

from btfbench.experiments import image_eval_study, rendering, synthesis_study
from btfbench.experiments.config import ModelSpec
from btfbench.experiments.context import RunContext
from btfbench.experiments.services import fit_model, prefit, score_fit, side_by_side
from btfbench.experiments.step_results import BudgetResult, RealDataResult, StabilityResult, SynthesisResult
from btfbench.experiments.tables import write_table
from btfbench.models import get_model, model_of

# btfbench.fitting.evaluation (jax) is imported inside the function that needs it: importing the studies loads no jax.

__all__ = ["stability", "budget", "real_data", "synthesis", "crop", "robust_choice", "lobe_criterion", "COLLAPSE_DB",
           "TAIL_GUARD", "LOBE_TOLERANCE_DB"]


def crop(btf, texels: int):
    """A centred ``texels x texels`` in-memory crop (all views and lights) for the costlier studies."""
    t = min(texels, btf.height, btf.width)
    y0, x0 = (btf.height - t) // 2, (btf.width - t) // 2
    sub = btf.subset(y=slice(y0, y0 + t), x=slice(x0, x0 + t))
    sub.name = btf.name
    return sub


def _noisy(btf, sigma: float, seed: int):
    rng = np.random.default_rng(seed)
    data = np.asarray(btf.data, dtype=np.float32)
    noise = rng.normal(0.0, sigma, data.shape).astype(np.float32)
    return BTF(data=np.maximum(data + noise, 0.0), view_sampling=btf.view_sampling,
               light_sampling=btf.light_sampling, name=btf.name, meta=dict(btf.meta, noise_sigma=sigma))


def _sparse_mask(n_lights: int, keep: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    mask = np.zeros(n_lights, dtype=bool)
    mask[rng.choice(n_lights, size=min(keep, n_lights), replace=False)] = True
    return mask


def _ring_error(score: dict, which: str, theta: float) -> float:
    """Mean |dY| of the view or light theta ring at ``theta`` from a :func:`btfbench.fitting.evaluation.score` dict."""
    for k, v in score.get(f"{which}_theta_error", {}).items():
        if abs(float(k) - theta) < 1e-6:
            return float(v)
    return float("nan")


def stability(ctx: RunContext) -> StabilityResult:
    """Where each method fails, in two tables that must not be read as one.

    ``convergence``: the full-size fits of Table 1 (LM non-convergence, non-finite parameters, fallback texels,
    float16 render failures per scene, the full-size score's tail errors and non-finite predictions).
    ``crop``: fits on a centred ``texels x texels`` crop (noise, grazing angles, sparse lights; mean and p99 of
    |dY| against the clean crop).
    """
    cfg = ctx.config.stability
    texels = int(cfg.get("texels", 16))
    noise_levels = [float(s) for s in cfg.get("noise", [0.0, 0.01, 0.03])]
    sparse = int(cfg.get("sparse_lights", 27))
    models = [m for m in ctx.config.models if m.id != "raw"]
    only = cfg.get("models")
    if only:
        models = [m for m in models if m.label in only]
    renders = ctx.results.renders.all if ctx.results.renders is not None else None
    scenes = list(dict.fromkeys(renders["scene"])) if renders is not None and len(renders) else []
    conv_rows, crop_rows = [], []
    crops = {mname: crop(full, texels) for mname, full in ctx.materials.items()}
    noisy = {(mname, sigma): _noisy(btf, sigma, seed=1) if sigma > 0 else btf
             for mname, btf in crops.items() for sigma in noise_levels}
    masks = {mname: _sparse_mask(btf.n_lights, sparse, seed=2) for mname, btf in crops.items()}
    # No fit time is reported here, so the study's fits are made two at a time first (services.prefit).
    prefit(ctx, [job for mname, btf in crops.items() for spec in models for job in
                 [(noisy[mname, sigma], spec, None, f"stability-noise-{sigma}") for sigma in noise_levels]
                 + [(btf, spec, masks[mname], f"stability-sparse-{sparse}")]])
    for mname, full in ctx.materials.items():
        for spec in models:
            entry = ctx.entry(mname, spec.label)
            stats = entry.fit.stats if entry is not None else {}
            conv = stats.get("converged")
            nonconv = float(1.0 - np.mean(conv)) if conv is not None else float("nan")
            nonfinite = int(sum((~np.isfinite(v)).sum() for v in entry.fit.params.values())) if entry else -1
            row = {"material": mname, "model": spec.label, "texels": f"{full.height}x{full.width}",
                   "lm_nonconvergence_rate": nonconv, "nonfinite_params": nonfinite,
                   "fallback_texels": int(np.sum(stats["fallback"])) if "fallback" in stats else 0}
            for scene in scenes:
                sel = renders[(renders["material"] == mname) & (renders["model"] == spec.label)
                              & (renders["scene"] == scene)]
                row[f"f16_bad_pixels[{scene}]"] = int(sel["f16_bad_pixels"].sum()) if len(sel) else np.nan
            sc = entry.score if entry is not None else {}
            row["max_abs_luminance_error"] = sc.get("max_abs_luminance_error", np.nan)
            row["frac_abs_luminance_error_over_0.1"] = sc.get("frac_abs_luminance_error_over_0.1", np.nan)
            row["nan_in_reconstruction"] = sc.get("nan_count", np.nan)
            conv_rows.append(row)

    def crop_row(job):
        """The crop table's row of one (material, model): its prefitted fits loaded and scored."""
        mname, spec = job
        btf = crops[mname]
        row = {"material": mname, "model": spec.label, "texels": f"{btf.height}x{btf.width}"}
        for sigma in noise_levels:
            fit, key, _, _ = fit_model(ctx, mname, noisy[mname, sigma], spec, tag=f"stability-noise-{sigma}")
            sc = score_fit(ctx, mname, btf, fit, key, spec.label, tag=f"stability-noise-{sigma}")
            row[f"error_noise_{sigma:g}"] = sc["mean_abs_luminance_error"]
            row[f"p99_noise_{sigma:g}"] = sc["p99_abs_luminance_error"]
            if sigma == 0:
                row["error_view_theta0"] = _ring_error(sc, "view", 0.0)
                row["error_view_theta75"] = _ring_error(sc, "view", 75.0)
                row["error_light_theta0"] = _ring_error(sc, "light", 0.0)
                row["error_light_theta75"] = _ring_error(sc, "light", 75.0)
        mask = masks[mname]
        fit, key, _, _ = fit_model(ctx, mname, btf, spec, light_mask=mask, tag=f"stability-sparse-{sparse}")
        sc = score_fit(ctx, mname, btf, fit, key, spec.label, tag=f"stability-sparse-{sparse}")
        row[f"error_sparse_{sparse}_lights"] = sc["mean_abs_luminance_error"]
        row[f"p99_sparse_{sparse}_lights"] = sc["p99_abs_luminance_error"]
        row["nan_in_reconstruction"] = sc.get("nan_count", 0)
        return row

    # The scores report no time either: the rows are made two at a time, each thread's records kept apart and
    # added in the rows' order, so records.jsonl is the same whichever row finishes first.
    crop_rows = []
    for row, records in side_by_side(ctx, crop_row, [(m, spec) for m in ctx.materials for spec in models]):
        crop_rows.append(row)
        ctx.store.records.extend(records)
    conv_df, crop_df = pd.DataFrame(conv_rows), pd.DataFrame(crop_rows)
    write_table(conv_df, ctx.out, "stability_convergence", floatfmt=".4g", latex=False)
    write_table(crop_df, ctx.out, "stability_crop", floatfmt=".4g", latex=False)
    return StabilityResult(convergence=conv_df, crop=crop_df, texels=texels, noise=noise_levels, sparse=sparse)


def _per_texel_error(fit, btf) -> np.ndarray:
    """Mean absolute luminance error per texel ``[H, W]`` over all measured views and lights."""
    from btfbench.fitting.evaluation import iter_reconstruction  # lazy: imports jax

    total = np.zeros((btf.height, btf.width))
    for v, (pred, _) in enumerate(iter_reconstruction(fit, btf.views, btf.lights)):
        total += np.abs(pred - luminance(btf.reflectance_field(v))).mean(axis=0)
    return total / btf.n_views


#: Default ``[budget] flip``: the mean FLIP of the image-space evaluation a model must stay within.
FLIP_BUDGET = 0.1


def budget(ctx: RunContext) -> BudgetResult:
    """The cheapest model that meets an error budget, per material, per texel (adaptive k) and per scene.

    When the image-space evaluation ran (:mod:`btfbench.experiments.image_eval_study`), a third budget is in FLIP
    units: the mean FLIP of the rendered frames at unmeasured directions (``[budget] flip``)."""
    cfg = ctx.config.budget
    y_budget = float(cfg.get("mean_abs_luminance_error", 0.01))
    de_budget = float(cfg.get("delta_e2000", 1.0))
    df = ctx.results.table1.entries
    crits = [("luminance", "mean_abs_luminance_error", y_budget), ("delta_e2000", "delta_e2000", de_budget)]
    flip = image_eval_study.flip_errors(ctx)
    flip_budget = None
    if flip is not None:
        flip_budget = float(cfg.get("flip", FLIP_BUDGET))
        df = df.merge(flip[["material", "model", "flip_mean"]], on=["material", "model"], how="left")
        crits.append(("flip", "flip_mean", flip_budget))
    choices = []
    for mname, sub in df.groupby("material", sort=False):
        sub = sub.sort_values("bytes_per_texel")
        for crit, col, lim in crits:
            if not sub[col].notna().any():     # a material the image-space evaluation left out
                continue
            ok = sub[sub[col] <= lim]
            best = ok.iloc[0] if len(ok) else None
            raw = sub[sub["model_id"] == "raw"]
            raw_bytes = float(raw["bytes_per_texel"].iloc[0]) if len(raw) else np.nan
            choices.append({"material": mname, "criterion": f"{col} <= {lim:g}",
                            "cheapest_model": None if best is None else best["model"],
                            "bytes_per_texel": np.nan if best is None else best["bytes_per_texel"],
                            "error": np.nan if best is None else best[col],
                            "saving_vs_raw": np.nan if best is None else raw_bytes / best["bytes_per_texel"]})
    choice_df = pd.DataFrame(choices)
    write_table(choice_df, ctx.out, "budget_choice", floatfmt=".4g", latex=False)

    # Per-texel adaptive klobe: the smallest k per texel whose error meets the budget (else the largest k),
    # from the run's own klobe fits (no refit), against the cheapest *fixed* k whose mean error meets the same
    # budget (the largest k when none does): what one would store without the per-texel choice.
    adaptive = []
    for mname, btf in ctx.materials.items():
        fits = sorted(((int(e.spec.options.get("lobes", 2)), e.fit) for e in ctx.entries
                       if e.material == mname and e.spec.id == "klobe"), key=lambda t: t[0])
        if not fits:
            continue
        ks = [k for k, _ in fits]
        errs = np.stack([_per_texel_error(fit, btf) for _, fit in fits])  # [K, H, W]
        meets = errs <= y_budget
        chosen_idx = np.where(meets.any(0), meets.argmax(0), len(ks) - 1)
        chosen_k = np.asarray(ks)[chosen_idx]
        # floats per texel and field of each k (the model's param_count: lobes + average colour)
        floats = np.asarray([model_of(fit).param_count(len(fit.light_sampling)) for _, fit in fits])
        per_field = floats[chosen_idx]
        mean_err = errs.reshape(len(ks), -1).mean(axis=1)  # each fixed k's mean |dY| over texels
        meeting = np.flatnonzero(mean_err <= y_budget)
        fixed = int(meeting[0]) if meeting.size else len(ks) - 1
        adaptive.append({
            "material": mname, "budget": y_budget, "texels": int(chosen_k.size),
            **{f"texels_k{k}": int((chosen_k == k).sum()) for k in ks},
            "texels_over_budget": int((~meets.any(0)).sum()),
            "mean_error_adaptive": float(np.take_along_axis(errs, chosen_idx[None], 0).mean()),
            "bytes_per_texel_adaptive": float(per_field.mean() * btf.n_views * 4),
            "fixed_k": ks[fixed], "fixed_k_meets_budget": bool(meeting.size),
            "mean_error_fixed": float(mean_err[fixed]),
            "texels_over_budget_fixed": int((errs[fixed] > y_budget).sum()),
            "bytes_per_texel_fixed": float(floats[fixed] * btf.n_views * 4),
            "saving_vs_fixed": float(floats[fixed] / per_field.mean()),
        })
    adaptive_df = pd.DataFrame(adaptive)
    if len(adaptive_df):
        write_table(adaptive_df, ctx.out, "budget_adaptive_klobe", floatfmt=".4g", latex=False)

    scene_df = rendering.scene_choice(ctx, y_budget)
    if len(scene_df):
        write_table(scene_df, ctx.out, "budget_scene", floatfmt=".4g", latex=False)
    return BudgetResult(choice=choice_df, adaptive=adaptive_df, scene=scene_df, luminance_budget=y_budget,
                        delta_e_budget=de_budget, flip_budget=flip_budget)


def real_data(ctx: RunContext) -> RealDataResult:
    """Per-view models on every RTI capture in ../shared/data with held-out lights (fit 80 %, score 20 %).

    Images whose light failed (:func:`btfbench.data.quality.photometric_outliers`: much darker than their light
    direction predicts) are left out of both the fit and the held-out score when ``reject_outliers`` is on (the
    default); the table names them per capture.
    """
    cfg = ctx.config.real_data
    if not cfg.get("enabled", True):
        return RealDataResult(table=None, note="disabled in the config")
    root = Path(cfg.get("root", Path(__file__).resolve().parents[2] / "shared" / "data"))
    folders = sorted({p.parent for p in root.glob("**/dirs.lp")}) if root.is_dir() else []
    if not folders:
        return RealDataResult(table=None, note=f"skipped: no RTI captures found under {root}")
    holdout = float(cfg.get("holdout", 0.2))
    reject = bool(cfg.get("reject_outliers", True))
    max_size = int(cfg.get("max_size", 48 if not ctx.quick else 16))
    specs = [ModelSpec(m["id"], {k: v for k, v in m.items() if k != "id"})
             for m in cfg.get("models", [{"id": "ptm"},
                                         *({"id": "klobe", "lobes": k, "select": "fixed"} for k in (1, 2, 3)),
                                         {"id": "pca", "components": 8}])]
    rows = []
    for folder in folders:
        name = folder.relative_to(root).as_posix()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            btf = read_rti(folder, max_size=max_size)
        rejected = photometric_outliers(btf).mask[0] if reject else np.zeros(btf.n_lights, dtype=bool)
        usable = np.flatnonzero(~rejected)
        rng = np.random.default_rng(0)
        heldout = np.zeros(btf.n_lights, dtype=bool)
        heldout[rng.choice(usable, size=max(1, int(round(holdout * usable.size))), replace=False)] = True
        mask = ~heldout & ~rejected  # fitted lights; rejected images are neither fitted nor scored
        rejected_names = ", ".join(Path(btf.meta["images"][i]).name for i in np.flatnonzero(rejected)) or "-"
        for spec in specs:
            fit, key, seconds, _ = fit_model(ctx, name, btf, spec, light_mask=mask, tag="real")
            sc = score_fit(ctx, name, btf, fit, key, spec.label, lights=heldout, tag="real-heldout")
            texels = btf.height * btf.width
            floats = get_model(spec.id, **spec.options).memory_bytes(
                btf.height, btf.width, btf.n_views, int(mask.sum())) / 4 / texels
            rows.append({"capture": name, "lights": btf.n_lights, "held_out": int(heldout.sum()),
                         "rejected_images": rejected_names,
                         "size": f"{btf.height}x{btf.width}", "model": spec.label, "floats_per_texel": floats,
                         "heldout_mean_abs_luminance_error": sc["mean_abs_luminance_error"],
                         "heldout_psnr_db": sc.get("psnr"),
                         "heldout_p99_abs_luminance_error": sc["p99_abs_luminance_error"],
                         "heldout_max_abs_luminance_error": sc["max_abs_luminance_error"],
                         "heldout_frac_abs_luminance_error_over_0.1": sc["frac_abs_luminance_error_over_0.1"],
                         "fit_seconds": seconds})
    df = robust_choice(pd.DataFrame(rows))
    write_table(df, ctx.out, "real_data", floatfmt=".4g", latex=False)
    return RealDataResult(table=df, note=None, holdout=holdout, max_size=max_size)


#: A model whose held-out PSNR lies more than this many dB below the simplest model's is flagged as collapsed.
COLLAPSE_DB = 3.0
#: Tail guard of the robust choice: a model is eligible only if its held-out p99 |dY| is at most this multiple
#: of the smallest held-out p99 on the same capture.
TAIL_GUARD = 1.5


def robust_choice(df: pd.DataFrame) -> pd.DataFrame:
    """Add the simplest model, the PSNR drop against it, the collapse flag and the robust best model per capture.

    ``df``: one row per (capture, model) with ``floats_per_texel``, ``heldout_psnr_db`` (None/NaN for an exact
    fit: +inf) and ``heldout_p99_abs_luminance_error``.  Per capture, the *simplest* model is the one with the
    fewest stored floats per texel (shared bases amortised over the texels).  ``psnr_drop_vs_simplest_db`` =
    simplest PSNR - PSNR; ``collapsed`` when that exceeds :data:`COLLAPSE_DB`.  ``robust_best``: the highest
    held-out PSNR (the lowest RMSE) among the models that are not collapsed and whose held-out p99 is within
    :data:`TAIL_GUARD` x the capture's smallest held-out p99 (the model with that smallest p99 always is, and
    the simplest model always passes the collapse test, so a capture always has one).
    """
    if not len(df):
        return df
    df = df.copy()
    psnr = pd.to_numeric(df["heldout_psnr_db"], errors="coerce").fillna(np.inf)
    df["simplest_model"] = ""
    df["psnr_drop_vs_simplest_db"] = np.nan
    df["collapsed"] = False
    df["robust_best"] = False
    for _, idx in df.groupby("capture", sort=False).groups.items():
        sub = df.loc[idx]
        simplest = sub["floats_per_texel"].idxmin()
        drop = psnr[simplest] - psnr[idx]
        df.loc[idx, "simplest_model"] = sub.loc[simplest, "model"]
        df.loc[idx, "psnr_drop_vs_simplest_db"] = drop.to_numpy()
        df.loc[idx, "collapsed"] = (drop > COLLAPSE_DB).to_numpy()
        p99 = sub["heldout_p99_abs_luminance_error"]
        eligible = ~df.loc[idx, "collapsed"] & (p99 <= TAIL_GUARD * p99.min())
        if not eligible.any():  # only when the smallest-p99 model itself collapsed: fall back to the simplest
            eligible = pd.Series(sub.index == simplest, index=idx)
        df.loc[psnr[idx][eligible].idxmax(), "robust_best"] = True
    return df


#: Generalisation criterion for klobe on real captures: held-out PSNR of k = 2 and k = 3 at least
#: that of k = 1 minus this many dB.
LOBE_TOLERANCE_DB = 1.0


def lobe_criterion(df: pd.DataFrame) -> pd.DataFrame:
    """Per capture and klobe variant: does adding lobes keep the held-out PSNR, and does it reach PTM's?

    ``df``: the real-data table (one row per capture and model label).  For every klobe label with ``lobes >=
    2`` (fixed or ``select=cv``), one row: its held-out PSNR, k = 1's, the difference, ``keeps_k1`` (difference
    >= -:data:`LOBE_TOLERANCE_DB`) and ``reaches_ptm`` (PSNR >= PTM's on that capture).  Empty when the table
    lacks ``klobe(lobes=1)``.
    """
    rows = []
    for capture, sub in df.groupby("capture", sort=False):
        psnr = dict(zip(sub["model"], pd.to_numeric(sub["heldout_psnr_db"], errors="coerce").fillna(np.inf)))
        k1, ptm = psnr.get("klobe(lobes=1)"), psnr.get("ptm")
        if k1 is None:
            continue
        for label, value in psnr.items():
            if not label.startswith("klobe(") or label == "klobe(lobes=1)":
                continue
            rows.append({"capture": capture, "model": label, "heldout_psnr_db": value, "k1_psnr_db": k1,
                         "vs_k1_db": value - k1, "keeps_k1": bool(value - k1 >= -LOBE_TOLERANCE_DB),
                         "ptm_psnr_db": ptm, "reaches_ptm": None if ptm is None else bool(value >= ptm)})
    return pd.DataFrame(rows)


def synthesis(ctx: RunContext) -> SynthesisResult:
    """BTF texture synthesis (Tong et al. 2002): memory with and without an index texture, quality, Fig. 6."""
    return synthesis_study.run(ctx)
