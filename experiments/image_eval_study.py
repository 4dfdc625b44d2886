"""The run's image-space evaluation (config section ``[image_eval]``): rendered frames at unmeasured directions.

For every material of the run and the run's models (or the labels in ``models``), the evaluation protocol of
:mod:`btfbench.experiments.imageeval` renders its frames (``frames`` per material, ``size`` pixels a side) through
the shared shader, the truth beside them, and scores them (FLIP, PSNR, SSIM, mean |dY|, Delta E 2000 over the
covered pixels).  Synthetic materials use the run's fits (the truth is the generator at each pixel's exact
directions, so nothing is held out); a material the generator cannot render off its grid (a measured-like
capture, a file) is fitted again on the protocol's training split (``training_data``: held-out views and lights
left out, cached like every fit) and scored on plane frames at held-out pairs.

Outputs: ``image_eval.csv`` / ``.md`` (one row per material and model), ``image_eval_frames.csv`` (one row per
frame and model), ``image_eval_<material>.png`` (truth, then each model with its FLIP map, at the frame with the
most grazing view and at the most frontal one) and the report section :func:`image_eval_section`.  Each
material's evaluation is one cached step (kind ``image_eval``, keyed by the data hash, the fits' cache keys, the
frame count, size, protocol and device); the grid's tone-mapped images are kept beside the step's JSON as
``.npz`` so a cached run draws the same figure.

Keys (all optional; the section runs when the config has ``[image_eval]`` and ``enabled`` is not false):
``enabled`` (true), ``frames`` (the protocol's 12), ``size`` (256), ``models`` (labels; default every model of
the run), ``materials`` (names; default every material), ``device`` (``auto`` | ``gl`` | ``cpu``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from btfbench.data.files import atomic_file
from btfbench.experiments.context import RunContext
from btfbench.experiments.plotting import plt, save_figure
from btfbench.experiments.services import fit_model
from btfbench.experiments.step_results import ImageEvalResult
from btfbench.experiments.store import stable_hash
from btfbench.experiments.tables import write_table
from btfbench.gpu.context import gl_available
from btfbench.models import get_model

# btfbench.experiments.imageeval (scipy) is imported inside the functions that need it: importing the study (the
# runner, the report) stays light.

__all__ = ["image_eval", "image_eval_section", "flip_errors", "SUMMARY_COLUMNS"]

#: The per-(material, model) table's metric columns (from the protocol's per-model summary), in order.
SUMMARY_COLUMNS = ("flip_mean", "flip_worst", "psnr_mean", "ssim_mean", "abs_dy_mean", "delta_e2000_mean")
_KIND = "image_eval"


def _settings(ctx: RunContext) -> dict | None:
    """The study's settings, or None when the config does not ask for it."""
    cfg = getattr(ctx.config, "image_eval", None) or {}
    if not cfg or not cfg.get("enabled", True):
        return None
    from btfbench.experiments.imageeval.protocol import DEFAULT_FRAMES, DEFAULT_SIZE

    return {"frames": int(cfg.get("frames", DEFAULT_FRAMES)), "size": int(cfg.get("size", DEFAULT_SIZE)),
            "models": cfg.get("models"), "materials": cfg.get("materials"), "device": cfg.get("device", "auto")}


def _device(requested: str) -> str:
    if requested != "auto":
        return requested
    return "gl" if gl_available() else "cpu"


def _fits(ctx: RunContext, mname: str, btf, specs):
    """``(fits, keys)`` to evaluate on ``btf``: the run's own fits on synthetic and path-traced data, fits on the
    protocol's training split otherwise (held-out views and lights left out; cached as every fit)."""
    from btfbench.experiments.imageeval import training_data
    from btfbench.experiments.imageeval.truth import RENDERED_KINDS, truth_kind

    if truth_kind(btf) in RENDERED_KINDS:
        entries = [ctx.entry(mname, spec.label) for spec in specs]
        return [e.fit for e in entries], [e.key for e in entries]
    train, mask = training_data(btf)
    light_mask = None if mask is None else np.asarray(mask, bool)
    fits, keys = [], []
    for spec in specs:
        fit, key, _, _ = fit_model(ctx, mname, train, spec, light_mask=light_mask, tag="image_eval-train")
        fits.append(fit)
        keys.append(key)
    return fits, keys


def _grid_frames(frames) -> dict[str, int]:
    """The grid's frames (positions in ``frames``): the most grazing view and the most frontal one."""
    thetas = [f.view[0] for f in frames]
    return {"grazing": int(np.argmax(thetas)), "frontal": int(np.argmin(thetas))}


def _grid_arrays(result, labels) -> dict[str, np.ndarray]:
    """Tone-mapped sRGB (uint8, black outside the surface) and FLIP maps (float16) of the grid's frames."""
    from btfbench.experiments.imageeval.protocol import tone_map

    exposure = float(result.info["exposure"])
    out = {}
    for which, i in _grid_frames(result.frames).items():
        mask = result.masks[i][..., None]

        def srgb(rgb):
            return np.round(np.where(mask, tone_map(rgb, exposure), 0.0) * 255).astype(np.uint8)

        out[f"{which}/truth"] = srgb(result.truth[i])
        for j, label in enumerate(labels):
            out[f"{which}/render{j}"] = srgb(result.renders[label][i])
            out[f"{which}/flip{j}"] = np.where(result.masks[i], result.flip_maps[label][i], np.nan).astype(np.float16)
    return out


def _evaluate_material(ctx: RunContext, mname: str, btf, specs, settings: dict, device: str):
    """The cached evaluation of one material: ``(value dict, grid arrays)``, or ``(None, None)`` after a
    failure (named in the run's notes)."""
    from btfbench.experiments.imageeval import PROTOCOL, evaluate

    fits, keys = _fits(ctx, mname, btf, specs)
    labels = [spec.label for spec in specs]
    key = {"data_hash": btf.content_hash, "fits": keys, "labels": labels, "frames": settings["frames"],
           "size": settings["size"], "protocol": PROTOCOL, "device": device}
    grid_path = (ctx.store.cache / "steps" / _KIND
                 / f"{stable_hash(dict(key, kind=_KIND, code_version=ctx.store.version))}.npz")

    def compute():
        result = evaluate(btf, fits, settings["frames"], settings["size"], labels=labels, device=device)
        grid_path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(grid_path, overwrite=True) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **_grid_arrays(result, labels))
        frames = [f.to_json() for f in result.frames]
        return {"data_hash": btf.content_hash, "summary": result.summary.to_dict("records"),
                "per_frame": result.per_frame.to_dict("records"), "frames": frames,
                "grid": _grid_frames(result.frames), "info": result.info}

    redo = None if grid_path.is_file() else True
    res = ctx.store.step(_KIND, key, compute, labels={"material": mname, "models": labels}, recompute=redo)
    if res.get("error") or not grid_path.is_file():
        ctx.notes.append(f"image-space evaluation of {mname} failed: {res.get('error') or 'no grid images'}")
        return None, None
    with np.load(grid_path) as npz:
        grid = {k: npz[k] for k in npz.files}
    return res["value"], grid


def _figure(ctx: RunContext, mname: str, value: dict, grid: dict, labels) -> None:
    """``image_eval_<material>.png``: per grid frame a row of images (truth, each model) and one of FLIP maps."""
    frames = value["frames"]
    flips = {(r["model"], r["frame"]): r["flip"] for r in value["per_frame"]}
    cols = 1 + len(labels)
    fig, axes = plt.subplots(4, cols, figsize=(1.35 * cols + 0.6, 1.5 * 4), squeeze=False)
    cmap = plt.get_cmap("magma").with_extremes(bad="0.85")  # grey: pixels the surface does not cover
    im = None
    for r, which in enumerate(("grazing", "frontal")):
        f = frames[value["grid"][which]]
        img_ax, flip_ax = axes[2 * r], axes[2 * r + 1]
        img_ax[0].imshow(grid[f"{which}/truth"], interpolation="nearest")
        img_ax[0].set_title("truth", fontsize=7)
        img_ax[0].set_ylabel(f"{which}\n{f['scene']}, view {f['view'][0]:.0f}\u00b0\nlight {f['light'][0]:.0f}\u00b0",
                             fontsize=6)
        flip_ax[0].text(0.5, 0.5, "FLIP\n(0 = identical)", ha="center", va="center", fontsize=6,
                        transform=flip_ax[0].transAxes)
        for j, label in enumerate(labels):
            img_ax[j + 1].imshow(grid[f"{which}/render{j}"], interpolation="nearest")
            img_ax[j + 1].set_title(label.replace("(", "\n("), fontsize=5)
            im = flip_ax[j + 1].imshow(grid[f"{which}/flip{j}"].astype(np.float32), cmap=cmap, vmin=0.0,
                                       vmax=1.0, interpolation="nearest")
            score = flips.get((label, f["index"]))
            flip_ax[j + 1].set_title(f"FLIP {_f(score, '.3f')}", fontsize=5)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
        for side in ax.spines.values():
            side.set_visible(False)
    fig.suptitle(f"{mname}: truth and renders at unmeasured directions, with each render's FLIP map", fontsize=8)
    fig.tight_layout(rect=(0, 0, 1 - 0.5 / fig.get_figwidth(), 0.97))
    if im is not None:
        cax = fig.add_axes((1 - 0.42 / fig.get_figwidth(), 0.1, 0.12 / fig.get_figwidth(), 0.35))
        fig.colorbar(im, cax=cax)
        cax.tick_params(labelsize=6)
        cax.set_title("FLIP", fontsize=6)
    path = ctx.out / f"image_eval_{mname}.png"
    save_figure(fig, path)
    ctx.add_figure("image_eval", path)


def image_eval(ctx: RunContext) -> ImageEvalResult:
    """Evaluate every (material, model) of the run in image space (module docstring)."""
    settings = _settings(ctx)
    if settings is None:
        return ImageEvalResult(table=None, per_frame=None, note="not configured (no [image_eval] section)")
    device = _device(settings["device"])
    rows, frame_rows, info = [], [], {}
    for mname, btf in ctx.materials.items():
        if settings["materials"] and mname not in settings["materials"]:
            continue
        specs = [e.spec for e in ctx.entries if e.material == mname
                 and (not settings["models"] or e.spec.label in settings["models"])]
        if not specs:
            continue
        value, grid = _evaluate_material(ctx, mname, btf, specs, settings, device)
        if value is None:
            continue
        labels = [spec.label for spec in specs]
        for spec, s in zip(specs, value["summary"]):
            rows.append({"material": mname, "model": s["model"], "model_id": spec.id,
                         "view_interpolated": bool(get_model(spec.id, **spec.options).per_view),
                         **{c: s.get(c, np.nan) for c in SUMMARY_COLUMNS},
                         "worst_frame": s.get("worst_frame"), "bytes_per_texel": s.get("bytes_per_texel"),
                         "ms_per_frame": 1e3 * s["frame_time_s"] if s.get("frame_time_s") is not None else np.nan})
        frame_rows += [{"material": mname, **r} for r in value["per_frame"]]
        info[mname] = {**value["info"], "grid": value["grid"], "frames": value["frames"]}
        _figure(ctx, mname, value, grid, labels)
    table, per_frame = pd.DataFrame(rows), pd.DataFrame(frame_rows)
    if len(table):
        write_table(table, ctx.out, "image_eval", floatfmt=".4g", latex=False)
        write_table(per_frame, ctx.out, "image_eval_frames", floatfmt=".4g", latex=False)
    return ImageEvalResult(table=table, per_frame=per_frame, note=None, device=device, frames=settings["frames"],
                           size=settings["size"], info=info)


def flip_errors(ctx: RunContext) -> pd.DataFrame | None:
    """``material, model, flip_mean, bytes_per_texel`` of the study when it ran (None otherwise): the FLIP mean
    that the speed/memory charts and the budget may use as their error."""
    r = ctx.results.image_eval
    if r is None or r.table is None or not len(r.table):
        return None
    return r.table[["material", "model", "flip_mean", "bytes_per_texel"]]


# --- the report section ----------------------------------------------------------------------------------

def _f(x, fmt=".4f") -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return "n/a"
    return "n/a" if np.isnan(x) else format(x, fmt)


def _findings(table: pd.DataFrame) -> list[str]:
    """Per material: the FLIP ranking, the paper's three models in image space, the raw model's floor."""
    out = []
    for mname, sub in table.groupby("material", sort=False):
        flip = dict(zip(sub["model"], sub["flip_mean"]))
        best = sub.loc[sub["flip_mean"].idxmin()]
        text = (f"**{mname}.** Lowest mean FLIP: {best['model']} ({_f(best['flip_mean'])}, worst frame "
                f"{_f(best['flip_worst'])}).")
        k2, ptm, laf = flip.get("klobe(lobes=2)"), flip.get("ptm"), flip.get("lafortune(lobes=2)")
        if None not in (k2, ptm, laf):
            holds = k2 < ptm < laf
            text += (f" klobe(k=2) {_f(k2)}, PTM {_f(ptm)}, Lafortune (2 lobes) {_f(laf)}: the paper's ordering "
                     f"klobe < PTM < Lafortune {'holds' if holds else 'does NOT hold'} in image space.")
        raw = flip.get("raw")
        if raw is not None:
            interp = sub[(sub["model"] != "raw") & sub["view_interpolated"]]
            near = interp[interp["flip_mean"] <= raw * 1.1]
            text += (f" The raw data, interpolated between measured views (and lights) by the same shader, reach "
                     f"{_f(raw)}: what view interpolation alone costs. Of the {len(interp)} models interpolated "
                     f"between measured views the same way, "
                     + (f"{len(near)} {'lies' if len(near) == 1 else 'lie'} within 10 % of it or below "
                        f"({', '.join(near['model'])}): for them the "
                        "view interpolation, not the model, sets the error." if len(near) else
                        "none lies within 10 % of it: the model, not the view interpolation, sets their error."))
            cont = sub[~sub["view_interpolated"]]
            if len(cont):
                text += (" Evaluated at the exact view instead (no view interpolation): "
                         + ", ".join(f"{r.model} {_f(r.flip_mean)}" for r in cont.itertuples()) + ".")
        out.append(text)
    return out


def _texel_text(info: dict) -> str:
    """How the frames show the material: the repetitions per scene and the texel filter, from the frames."""
    frames = [f for i in info.values() for f in i["frames"]]
    tiling = {}
    for f in frames:
        t = f.get("tiling", 1.0)
        tiling.setdefault(f["scene"], " x ".join(f"{x:g}" for x in np.broadcast_to(np.asarray(t, float), (2,))))
    filters = sorted({f.get("filter", "nearest") for f in frames})
    how = {"bilinear": "the model's outputs at the 4 nearest texels blended bilinearly",
           "nearest": "the nearest texel"}
    return ("the sample repeated " + ", ".join(f"{v} times (u x v) on the {k}" for k, v in tiling.items())
            + "; texels: " + "; ".join(how.get(x, x) for x in filters))


def image_eval_section(ctx: RunContext) -> str:
    """``## Image-space evaluation``: the protocol in one paragraph, the table, findings and the picture grids."""
    r = getattr(ctx.results, "image_eval", None)
    if r is None or r.table is None:
        return ""
    from btfbench.experiments.imageeval import PROTOCOL

    lines = ["## Image-space evaluation at unmeasured directions", ""]
    if not len(r.table):
        return "\n".join(lines + ["No material was evaluated (see the notes).", ""])
    kinds = ", ".join(f"{m}: {i['data']['truth']} truth, exposure {_f(i['exposure'], '.3g')}"
                      for m, i in r.info.items())
    lines += [f"Protocol `{PROTOCOL}`: {r.frames} frames per material at {r.size}x{r.size} pixels "
              f"({'OpenGL' if r.device == 'gl' else 'CPU reference'} renderer), directions off the measurement "
              "grid drawn from the data's content hash, at least a quarter with the light at theta >= 70 degrees "
              f"and a quarter with the view at theta >= 60; {_texel_text(r.info)}, the truth rendered the same "
              "way. Synthetic truth: the "
              "generator at each pixel's exact view and light; measured truth: held-out measured images on the "
              "plane, each model fitted without them. One exposure per material maps the truth's 99th "
              f"percentile of luminance to 1 before sRGB ({kinds}). Metrics over the covered pixels: LDR-FLIP "
              "(mean over frames and worst frame; 0 = identical), PSNR (dB, sRGB), SSIM (luminance), mean |dY| "
              "(linear luminance) and Delta E 2000.", ""]
    show = r.table.drop(columns=["model_id", "view_interpolated"])
    lines += [show.to_markdown(index=False, floatfmt=".4g"), ""]
    for paragraph in _findings(r.table):
        lines += [paragraph, ""]
    grids = ctx.figures.get("image_eval", [])
    if grids:
        lines += ["Per material, the frame with the most grazing view and the most frontal one: the truth, then "
                  "every model's render (same exposure) with its FLIP map below it.", ""]
        lines += [f"![{p}]({p})" for p in grids] + [""]
    return "\n".join(lines)
