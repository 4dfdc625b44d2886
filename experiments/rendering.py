"""Renders of the run through the shared GPU view-interpolation shader (:mod:`gpu`).

Sphere and torus per model side by side, the measured frame time per model, float16-vs-float32 pixel
failures (the paper's black/white pixels) and the scene-driven model choice.  The material is shown at a
realistic scale: tiled with :func:`btfbench.gpu.scene.material_tiling` (``[renders] texel_density`` texels per
world unit, the unit sphere's radius being 1; square texels, whole repetitions) and filtered (``[renders]
filter``, default ``bilinear``: the model's outputs at the 4 nearest texels blended).  Without an EGL context the
CPU reference renderer (the same equation, :mod:`btfbench.gpu.reference`) is used and the report says so.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from btfbench.data.colour import luminance, srgb_encode
from btfbench.experiments.context import RunContext
from btfbench.experiments.plotting import plt, save_figure
from btfbench.experiments.step_results import RenderResult
from btfbench.gpu.context import gl_available
from btfbench.gpu.render import render
from btfbench.gpu.renderer import GLRenderer
from btfbench.gpu.scene import MATERIAL_DENSITY, Camera, Light, material_tiling

__all__ = ["render_models", "scene_choice"]


def _setup(ctx: RunContext):
    cfg = ctx.config.renders
    view = cfg.get("view", [60, 30])
    light = cfg.get("light", [40, 120])
    camera = Camera(float(view[0]), float(view[1]))
    lights = [Light.directional(float(light[0]), float(light[1]))]
    device = "gl" if gl_available() else "cpu"
    return cfg, camera, lights, device


def _texels(cfg) -> tuple[str, float]:
    """The texel filter and density of the run's renders (``[renders] filter``, ``texel_density``)."""
    return str(cfg.get("filter", "bilinear")), float(cfg.get("texel_density", MATERIAL_DENSITY))


def _render(fit, scene, camera, lights, size, dtype, device, frames: int = 0, texels=("bilinear", MATERIAL_DENSITY)):
    """``(rgb, mask, ms_per_frame)``; the frame time is measured on GL with glFinish over ``frames`` draws."""
    return _render_scenes(fit, [scene], camera, lights, size, device, frames, dtypes=(dtype,),
                          texels=texels)[scene, dtype]


def _render_scenes(fit, scenes, camera, lights, size, device, frames: int = 0, dtypes=("f32", "f16"),
                   texels=("bilinear", MATERIAL_DENSITY)) -> dict:
    """``{(scene, dtype): (rgb, mask, ms_per_frame)}`` for every scene and storage dtype: one GL renderer per dtype
    draws every scene (its textures are packed and uploaded once, the costly part for a large fit such as
    ``raw``); the frame time (``frames`` draws, glFinish) of the first scene in the
    first dtype only, NaN elsewhere.  ``texels``: ``(filter, density)`` (:func:`_texels`)."""
    out = {}
    filter, density = texels
    tiling = {scene: material_tiling(scene, fit.texel_shape, density) for scene in scenes}
    for d, dtype in enumerate(dtypes):
        timed = [frames if (d == 0 and i == 0) else 0 for i in range(len(scenes))]
        if device != "gl":
            for scene, n in zip(scenes, timed):
                t0 = time.perf_counter()
                rgb, mask = render(fit, scene, camera, lights, size=size, dtype=dtype, device="cpu",
                                   tiling=tiling[scene], filter=filter)
                out[scene, dtype] = (rgb, mask, (time.perf_counter() - t0) * 1e3 if n else np.nan)
            continue
        r = GLRenderer(fit, dtype=dtype)
        try:
            for scene, n in zip(scenes, timed):
                rgb, mask = r.render(scene, camera, lights, size, tiling[scene], filter)
                ms = (r.time_frames(scene, camera, lights, size, frames=n, warmup=1, tiling=tiling[scene],
                                    filter=filter) * 1e3 if n else np.nan)
                out[scene, dtype] = (rgb, mask, ms)
        finally:
            r.release()
    return out


def _bad_pixels(rgb16, rgb32, mask) -> int:
    """Pixels where float16 storage changes luminance by > 0.05 or flips a pixel to black or white."""
    y16, y32 = luminance(rgb16), luminance(rgb32)
    flipped = ((y16 < 1e-4) & (y32 > 0.02)) | ((y16 > 0.98) & (y32 < 0.9))
    bad = (np.abs(y16 - y32) > 0.05) | flipped | ~np.isfinite(y16)
    return int((bad & mask).sum())


def render_models(ctx: RunContext) -> RenderResult:
    """Sphere and torus per model side by side; frame times and float16 failures per model."""
    cfg, camera, lights, device = _setup(ctx)
    scenes = cfg.get("scenes", ["sphere", "torus"])
    size = int(cfg.get("size", 128))
    frames = int(cfg.get("frames", 5))
    texels = _texels(cfg)
    rows, f16_bad, ms_by_model = [], {}, {}
    for mname, btf in ctx.materials.items():
        entries = [e for e in ctx.entries if e.material == mname]
        fig, axes = plt.subplots(len(scenes), len(entries), figsize=(1.9 * len(entries), 2.0 * len(scenes)),
                                 squeeze=False)
        for c, e in enumerate(entries):
            images = _render_scenes(e.fit, scenes, camera, lights, size, device, frames, texels=texels)
            for r, scene in enumerate(scenes):
                rgb, mask, ms = images[scene, "f32"]
                rgb16 = images[scene, "f16"][0]
                bad = _bad_pixels(rgb16, rgb, mask)
                f16_bad[(mname, e.spec.label)] = f16_bad.get((mname, e.spec.label), 0) + bad
                rows.append({"material": mname, "model": e.spec.label, "scene": scene, "size": size,
                             "device": device, "ms_per_frame": ms, "f16_bad_pixels": bad,
                             "nonfinite_pixels": int((~np.isfinite(rgb)).sum())})
                if r == 0 and np.isfinite(ms):
                    ms_by_model.setdefault(e.spec.label, []).append(ms)
                axes[r, c].imshow(srgb_encode(np.where(mask[..., None], rgb, 0.0)))
                axes[r, c].set_xticks([])
                axes[r, c].set_yticks([])
                if r == 0:
                    axes[r, c].set_title(e.spec.label, fontsize=7)
            ctx.store.records.append({"kind": "render", "material": mname, "model": e.spec.id,
                                      "label": e.spec.label, "options": e.spec.options, "device": device,
                                      "size": size, "scenes": scenes, "data_hash": btf.content_hash,
                                      "ms_per_frame": ms_by_model.get(e.spec.label, [np.nan])[-1],
                                      "f16_bad_pixels": f16_bad[(mname, e.spec.label)], "cached": False,
                                      "error": None, "seconds": np.nan})
        fig.suptitle(f"{mname}: {', '.join(scenes)} through the shared shader ({device}); camera theta="
                     f"{camera.theta:g}, light {cfg.get('light', [40, 120])}", fontsize=9)
        fig.tight_layout()
        path = ctx.out / f"renders_{mname}.png"
        save_figure(fig, path)
        ctx.add_figure("renders", path)
    df = pd.DataFrame(rows)
    # Frame time from the first scene (the timed one); float16 failures of every scene, one column each, summed
    # over materials, and their total: the prose below quotes exactly these columns.
    summary = df[df["scene"] == scenes[0]].groupby("model", sort=False).agg(ms_per_frame=("ms_per_frame", "mean"))
    per_scene = (df.groupby(["model", "scene"], sort=False)["f16_bad_pixels"].sum().unstack("scene")
                 .reindex(index=summary.index, columns=scenes))
    for scene in scenes:
        summary[f"f16_bad_pixels[{scene}]"] = per_scene[scene].astype(int)
    summary["f16_bad_pixels_total"] = per_scene.sum(axis=1).astype(int)
    summary = summary.reset_index()
    dev_text = ("OpenGL (EGL) renderer" if device == "gl" else
                "CPU reference renderer (no EGL context was available, so no GL frame times)")
    by_scene = ", ".join(f"{scene} {int(summary[f'f16_bad_pixels[{scene}]'].sum())}" for scene in scenes)
    shapes = dict.fromkeys((b.height, b.width) for b in ctx.materials.values())
    reps = "; ".join(f"{h}x{w} texels: " + ", ".join("{} {:g} x {:g}".format(scene, *material_tiling(scene, (h, w),
                                                                                                   texels[1]))
                                                     for scene in scenes) for h, w in shapes)
    text = (f"Rendered with the {dev_text} at {size}x{size}, the material tiled at {texels[1]:g} texels per unit "
            f"(the unit sphere's radius; repetitions of the sample along u x v: {reps}) with the {texels[0]} "
            f"texel filter; frame time = mean of {frames} draws of the "
            f"{scenes[0]} with glFinish, one directional light; float16 failures = pixels whose luminance moves "
            f"> 0.05 or flips to black/white vs float32 storage, summed over materials, one column per scene: "
            f"{by_scene}; {int(summary['f16_bad_pixels_total'].sum())} in total.")
    return RenderResult(table=summary, text=text, device=device, all=df, f16_bad_pixels=f16_bad,
                        render_ms={k: float(np.mean(v)) for k, v in ms_by_model.items()})


def scene_choice(ctx: RunContext, budget: float) -> pd.DataFrame:
    """Cheapest model whose rendered scene stays within ``budget`` mean |dY| of the ``raw`` rendering."""
    cfg, camera, lights, device = _setup(ctx)
    scene = cfg.get("choice_scene", "sphere")
    size = int(cfg.get("choice_size", min(int(cfg.get("size", 128)), 128)))
    rows = []
    for mname in ctx.materials:
        entries = [e for e in ctx.entries if e.material == mname]
        raw = next((e for e in entries if e.spec.id == "raw"), None)
        if raw is None:
            continue
        ref, mask, _ = _render(raw.fit, scene, camera, lights, size, "f32", device, texels=_texels(cfg))
        y_ref = luminance(ref)[mask]
        cands = []
        for e in entries:  # the raw entry's own render is the reference (drawn once)
            rgb = ref if e is raw else _render(e.fit, scene, camera, lights, size, "f32", device,
                                               texels=_texels(cfg))[0]
            err = float(np.abs(luminance(rgb)[mask] - y_ref).mean())
            cands.append((e.bytes_per_texel, e.spec.label, err))
        ok = sorted(c for c in cands if c[2] <= budget and c[1] != "raw")
        best = ok[0] if ok else None
        rows.append({"material": mname, "scene": f"{scene} {size}px, view {cfg.get('view')}, light "
                                                  f"{cfg.get('light')}",
                     "budget": budget, "cheapest_model": best[1] if best else None,
                     "image_error": best[2] if best else np.nan,
                     "bytes_per_texel": best[0] if best else np.nan,
                     "saving_vs_raw": raw.bytes_per_texel / best[0] if best else np.nan,
                     **{f"err[{lab}]": err for _, lab, err in cands if lab != "raw"}})
    return pd.DataFrame(rows)
