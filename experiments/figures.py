"""Figures of the run (matplotlib, Agg): the paper's Figures 3-5, renders and speed/memory-vs-accuracy charts.

Images of BTF slices are shown sRGB-encoded (exact transfer); difference images show absolute luminance
differences in linear units on a fixed colour scale stated in the colour bar.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from btfbench.data.colour import luminance, srgb_encode
from btfbench.data.directions import sph_to_vec
from btfbench.experiments import rendering
from btfbench.experiments.analysis import biquadratic_slice_error, energy_series, pareto_front, ring_discontinuity
from btfbench.experiments.context import RunContext
from btfbench.experiments.image_eval_study import flip_errors
from btfbench.experiments.plotting import plt, save_figure
from btfbench.experiments.step_results import AsymmetryResult, Figure4Result, ParetoResult, RenderResult
from btfbench.experiments.tables import write_table
from btfbench.fitting.evaluation import field_prediction
from btfbench.models import model_of

__all__ = ["figure3", "figure4", "figure5", "renders", "pareto", "field_luminance"]


def field_luminance(fit, view: int, light_dirs, view_dir=None) -> np.ndarray:
    """Model luminance of stored field ``view`` at ``light_dirs`` ``[L, 3]``: ``[L, H, W]``.

    Per-texel models (Lafortune) are evaluated at ``view_dir`` (default: the measured view ``view``).
    """
    model = model_of(fit)
    if view_dir is None:
        view_dir = fit.view_sampling.vectors[view]
    return field_prediction(fit, model, view if model.per_view else None, view_dir, light_dirs)[0]


# --- Figure 3: asymmetry ------------------------------------------------------------------------------------
def figure3(ctx: RunContext) -> AsymmetryResult:
    """Energy series E_l / E_v of one texel, their discontinuity, and RF-vs-LF biquadratic fits per material."""
    rows = []
    for mname, btf in ctx.materials.items():
        y, x = btf.height // 2, btf.width // 3
        e_l, e_v = energy_series(btf, y, x)
        d_l = ring_discontinuity(e_l, btf.light_sampling) if btf.light_sampling.is_ring else np.nan
        d_v = ring_discontinuity(e_v, btf.view_sampling) if btf.view_sampling.is_ring else np.nan
        rf = biquadratic_slice_error(btf, "reflectance_field")
        lf = biquadratic_slice_error(btf, "light_field")
        rows.append({"material": mname, "texel": (y, x), "discontinuity_E_l": d_l, "discontinuity_E_v": d_v,
                     "ptm_per_reflectance_field": rf, "ptm_per_light_field": lf})
        fig, ax = plt.subplots(figsize=(9, 3.2))
        ax.plot(e_l, label=f"$E_l$ (sum over views), discontinuity {d_l:.3f}", lw=1.4)
        ax.plot(e_v, label=f"$E_v$ (sum over lights), discontinuity {d_v:.3f}", lw=1.4)
        if btf.light_sampling.is_ring:
            for s in btf.light_sampling.ring_starts[1:]:
                ax.axvline(s - 0.5, color="0.85", lw=0.8, zorder=0)
        ax.set_xlabel("direction index (rings of increasing theta, separated by grey lines)")
        ax.set_ylabel("energy (sum of luminance)")
        ax.set_title(f"Figure 3 ({mname}): energy series of texel (y={y}, x={x})")
        ax.legend(fontsize=8, loc="upper right")
        fig.tight_layout()
        path = ctx.out / f"figure3_{mname}.png"
        save_figure(fig, path)
        ctx.add_figure("figure3", path)
    df = pd.DataFrame(rows)
    fig, ax = plt.subplots(figsize=(6, 3.2))
    xs = np.arange(len(df))
    ax.bar(xs - 0.2, df["ptm_per_reflectance_field"], 0.4, label="per reflectance field (view fixed)")
    ax.bar(xs + 0.2, df["ptm_per_light_field"], 0.4, label="per light field (light fixed)")
    ax.set_xticks(xs, df["material"])
    ax.set_ylabel("mean |luminance error|")
    ax.set_title("Biquadratic fit per 4D slice")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = ctx.out / "figure3_rf_vs_lf.png"
    save_figure(fig, path)
    ctx.add_figure("figure3", path)
    write_table(df.drop(columns=["texel"]), ctx.out, "asymmetry", floatfmt=".5f", latex=False)
    return AsymmetryResult(table=df)


# --- Figure 4: images per view ----------------------------------------------------------------------------
def _img(rgb):
    return srgb_encode(np.clip(rgb, 0, 1))


def figure4(ctx: RunContext) -> Figure4Result:
    """Original / klobe k=2 / PTM images (with |dY| images) for several views including theta_v = 75."""
    cfg = ctx.config.figures
    view_angles = cfg.get("figure4_views", [[0, 0], [45, 0], [75, 0]])
    light_angle = cfg.get("figure4_light", [45, 90])
    labels = [cfg.get("figure4_models", ["klobe(lobes=2)", "ptm"])][0]
    summary = []
    for mname, btf in ctx.materials.items():
        fits = [(lab, ctx.entry(mname, lab)) for lab in labels]
        fits = [(lab, e.fit) for lab, e in fits if e is not None]
        li = btf.light_sampling.nearest(*light_angle)
        ncol = 1 + 2 * len(fits)
        fig, axes = plt.subplots(len(view_angles), ncol, figsize=(2.1 * ncol, 2.2 * len(view_angles)),
                                 squeeze=False)
        for r, (tv, pv) in enumerate(view_angles):
            vi = btf.view_sampling.nearest(tv, pv)
            orig = np.asarray(btf.data[vi, li], dtype=np.float32)
            y_orig = luminance(orig)
            axes[r, 0].imshow(_img(orig), interpolation="nearest")
            axes[r, 0].set_ylabel(f"view theta={tv}")
            if r == 0:
                axes[r, 0].set_title("original", fontsize=9)
            for c, (lab, fit) in enumerate(fits):
                y_fit = field_luminance(fit, vi, btf.lights[li:li + 1], btf.views[vi])[0]
                colour = fit.colour[vi] if fit.per_view else fit.colour
                rgb = y_fit[..., None] * colour
                diff = np.abs(y_fit - y_orig)
                summary.append({"material": mname, "model": lab, "view_theta": tv,
                                "mean_abs_luminance_error": float(diff.mean())})
                axes[r, 1 + 2 * c].imshow(_img(rgb), interpolation="nearest")
                im = axes[r, 2 + 2 * c].imshow(diff, vmin=0, vmax=0.2, cmap="magma", interpolation="nearest")
                if r == 0:
                    axes[r, 1 + 2 * c].set_title(lab, fontsize=9)
                    axes[r, 2 + 2 * c].set_title(f"|dY| {lab}", fontsize=9)
        for a in axes.flat:
            a.set_xticks([])
            a.set_yticks([])
        fig.colorbar(im, ax=axes[:, -1].tolist(), shrink=0.6, label="|dY| (linear)")
        lt, lp = btf.light_sampling.theta[li], btf.light_sampling.phi[li]
        fig.suptitle(f"Figure 4 ({mname}): measured light theta={lt:g}, phi={lp:g}", fontsize=10)
        path = ctx.out / f"figure4_{mname}.png"
        save_figure(fig, path)
        ctx.add_figure("figure4", path)
    return Figure4Result(summary=pd.DataFrame(summary))


# --- Figure 5: one texel's reflectance field on the hemisphere --------------------------------------------
def figure5(ctx: RunContext) -> None:
    """A texel's reflectance field over the light hemisphere: data vs PTM vs klobe k=2 (maps + a slice)."""
    cfg = ctx.config.figures
    view_angle = cfg.get("figure5_view", [45, 0])
    labels = cfg.get("figure5_models", ["ptm", "klobe(lobes=2)"])
    n = 61
    gx, gy = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    inside = gx ** 2 + gy ** 2 < 0.999
    grid = np.stack([gx, gy, np.sqrt(np.clip(1 - gx ** 2 - gy ** 2, 0, 1))], -1).reshape(-1, 3)
    theta_s = np.linspace(-89, 89, 179)
    slice_dirs = sph_to_vec(np.abs(theta_s), np.where(theta_s < 0, 180.0, 0.0))
    for mname, btf in ctx.materials.items():
        vi = btf.view_sampling.nearest(*view_angle)
        y, x = btf.height // 2, btf.width // 3
        data = luminance(np.asarray(btf.data[vi, :, y, x], dtype=np.float32))
        fits = [(lab, ctx.entry(mname, lab)) for lab in labels]
        fits = [(lab, e.fit) for lab, e in fits if e is not None]
        fig, axes = plt.subplots(1, 2 + len(fits), figsize=(3.1 * (2 + len(fits)), 3.2))
        vmax = max(float(data.max()), 1e-3)
        lv = btf.lights
        sc = axes[0].scatter(lv[:, 0], lv[:, 1], c=data, vmin=0, vmax=vmax, cmap="viridis", s=30)
        axes[0].set_title(f"measured RF ({btf.n_lights} lights)", fontsize=9)
        for c, (lab, fit) in enumerate(fits):
            fit = fit.window(slice(y, y + 1), slice(x, x + 1))  # the one texel, at 3721 + 179 lights
            full = field_luminance(fit, vi, grid, btf.views[vi])[:, 0, 0].reshape(n, n)
            full = np.where(inside, full, np.nan)
            axes[1 + c].imshow(full, origin="lower", extent=(-1, 1, -1, 1), vmin=0, vmax=vmax, cmap="viridis")
            axes[1 + c].scatter(lv[:, 0], lv[:, 1], c=data, vmin=0, vmax=vmax, cmap="viridis", s=12,
                                edgecolors="w", linewidths=0.4)
            axes[1 + c].set_title(f"{lab} fit", fontsize=9)
            curve = field_luminance(fit, vi, slice_dirs, btf.views[vi])[:, 0, 0]
            axes[-1].plot(theta_s, curve, label=lab)
        on_plane = np.abs(lv[:, 1]) < 1e-6
        signed = np.where(lv[:, 0] < 0, -1, 1) * btf.light_sampling.theta
        axes[-1].plot(signed[on_plane], data[on_plane], "ko", ms=3, label="measured")
        axes[-1].set_xlabel("light theta in the x-z plane (deg)")
        axes[-1].set_title("slice phi = 0 / 180", fontsize=9)
        axes[-1].legend(fontsize=7)
        for a in axes[:-1]:
            a.set_aspect("equal")
            a.set_xlim(-1.05, 1.05)
            a.set_ylim(-1.05, 1.05)
            a.set_xticks([])
            a.set_yticks([])
        fig.subplots_adjust(bottom=0.2, top=0.82, wspace=0.3)
        fig.colorbar(sc, ax=axes[:-1].tolist(), shrink=0.7, label="luminance")
        fig.suptitle(f"Figure 5 ({mname}): texel (y={y}, x={x}), view theta={view_angle[0]}", fontsize=10)
        path = ctx.out / f"figure5_{mname}.png"
        save_figure(fig, path)
        ctx.add_figure("figure5", path)


# --- Renders ------------------------------------------------------------------------------------------------
def renders(ctx: RunContext) -> RenderResult:
    """Sphere and torus per model side by side through the shared GPU shader (CPU reference without GL)."""
    return rendering.render_models(ctx)


# --- Speed / memory vs accuracy -------------------------------------------------------------------------
def pareto(ctx: RunContext) -> ParetoResult:
    """Accuracy vs fit time (and GL frame time where measured) per material, with the Pareto front; a second
    row with the image-space evaluation's mean FLIP as the error when that study ran (``error`` column)."""
    df = ctx.results.table1.entries.copy()
    render_ms = ctx.results.renders.render_ms if ctx.results.renders is not None else {}
    df["render_ms"] = [render_ms.get(m, np.nan) for m in df["model"]]
    errors = [("mean_abs_luminance_error", "mean |luminance error|")]
    flip = flip_errors(ctx)
    if flip is not None:
        df = df.merge(flip[["material", "model", "flip_mean"]], on=["material", "model"], how="left")
        errors.append(("flip_mean", "mean FLIP (frames at unmeasured directions)"))
    rows = []
    for mname, sub in df.groupby("material", sort=False):
        sub = sub[sub["model_id"] != "raw"] if (sub["model_id"] != "raw").sum() >= 2 else sub
        panels = [("fit_seconds", "fit time (s)")]
        if np.isfinite(sub["render_ms"]).any():
            panels.append(("render_ms", "render time (ms/frame)"))
        errs = [(e, label) for e, label in errors if np.isfinite(sub[e]).any()]
        fig, axes = plt.subplots(len(errs), len(panels), figsize=(5.2 * len(panels), 4 * len(errs)), squeeze=False)
        for (err, ylabel), ax_row in zip(errs, axes):
            for ax, (col, xlabel) in zip(ax_row, panels):
                ok = np.isfinite(sub[col]) & np.isfinite(sub[err])
                s = sub[ok]
                front = pareto_front(s[col].to_numpy(), s[err].to_numpy())
                sizes = 20 + 200 * s["bytes_per_texel"] / max(float(df["bytes_per_texel"].max()), 1)
                ax.scatter(s[col], s[err], s=sizes, alpha=0.6)
                for (_, r), f in zip(s.iterrows(), front):
                    ax.annotate(r["model"], (r[col], r[err]), fontsize=7, fontweight="bold" if f else "normal")
                    rows.append({"material": mname, "axis": col, "error": err, "model": r["model"],
                                 "pareto": bool(f)})
                fr = s[front].sort_values(col)
                ax.plot(fr[col], fr[err], "r--", lw=1, label="Pareto front")
                ax.set_xscale("log")
                ax.set_xlabel(xlabel)
                ax.set_ylabel(ylabel)
                ax.legend(fontsize=8)
        fig.suptitle(f"{mname}: accuracy vs cost (marker size = bytes per texel)", fontsize=10)
        fig.tight_layout()
        path = ctx.out / f"pareto_{mname}.png"
        save_figure(fig, path)
        ctx.add_figure("pareto", path)
    return ParetoResult(table=pd.DataFrame(rows))
