"""``btfbench render FIT --scene plane|sphere|torus ... -o OUT.png [--raw OUT.npy] [--index INDEX]``.

``FIT`` is a fit folder (:func:`btfbench.models.load_fit`), a ``.ptm`` file (a one-view ptm fit), or any data
source :func:`btfbench.data.io.open_btf` reads, which is rendered as the ``raw`` model
(:func:`btfbench.gpu.render.raw_fit_from_btf`).  The PNG is the linear image sRGB-encoded with the exact transfer
(:func:`btfbench.data.colour.srgb_encode`), clipped to [0, 1], 8 bit; ``--raw`` saves the linear float32 ``[S, S, 3]``
image.  ``--index`` takes an index file of ``btfbench synthesize`` (:mod:`btfbench.cli.synthesize`;
its sample origin is added, so the index addresses the full fit).

Arguments are checked before anything is loaded (:mod:`btfbench.cli.checks`): ``--view THETA,PHI`` finite with
theta in [0, 90), every ``--light`` direction finite with theta in [0, 90] (negative values parse both as
``--light -10,0`` and ``--light=-10,0``, and are then refused as below the horizon), ``--size`` in [1, 8192],
``--tiling`` > 0 (``--material-scale`` replaces it by :func:`btfbench.gpu.scene.material_tiling`), ``--filter``
``bilinear`` (the default: the model's outputs at the 4 nearest texels blended) or ``nearest``, the folders of
``-o`` and ``--raw`` existing and writable.  The PNG and the ``--raw`` array are written atomically as a pair:
both appear or neither does.
"""

from __future__ import annotations

from btfbench.cli.checks import (MAX_TILING, allow_negative_values, check_output, direction, direction_list,
                                 float_range, int_range, open_data)

# numpy, PIL and the btfbench modules that import numpy are imported inside the functions that need them:
# `btfbench render --help` imports no numpy.

HELP = "render a fit (or a data source, as the raw model) on a scene"
USES_JAX = True

__all__ = ["HELP", "USES_JAX", "add_arguments", "run", "load_renderable", "save_png"]


#: Largest image side ``--size`` accepts (a 8192^2 float image is 800 MB).
MAX_SIZE = 8192


def add_arguments(p) -> None:
    allow_negative_values(p)
    p.add_argument("fit")
    p.add_argument("--scene", default="plane", choices=["plane", "sphere", "torus"])
    p.add_argument("--view", default="0,0", type=direction(90.0, closed=False),
                   help="THETA,PHI in degrees, theta in [0, 90)")
    p.add_argument("--light", default="0,0", type=direction_list(90.0, closed=True),
                   help="THETA,PHI in degrees, theta in [0, 90] (several separated by ';'; a negative value "
                        "also as --light=-10,0)")
    p.add_argument("--point-light", action="store_true", help="treat --light as a point light position")
    p.add_argument("--size", type=int_range(1, MAX_SIZE), default=512, help=f"image side in pixels (1..{MAX_SIZE})")
    p.add_argument("--tiling", type=float_range(0.0, MAX_TILING), default=1.0,
                   help=f"texture repeats across the object, in (0, {MAX_TILING:g}]")
    p.add_argument("--material-scale", action="store_true",
                   help="tile the sample (or the --index texture) at a realistic scale instead of --tiling: square "
                        "texels, 40 per unit of the unit sphere's radius, whole repeats (gpu.scene.material_tiling)")
    p.add_argument("--filter", default="bilinear", choices=["bilinear", "nearest"],
                   help="texel filter: the model's outputs at the 4 nearest texels blended bilinearly (default), or "
                        "the one nearest texel")
    p.add_argument("--dtype", default="f32", choices=["f32", "f16", "u8"])
    p.add_argument("--device", default="gl", choices=["gl", "cpu"])
    p.add_argument("--index", default=None, help="index texture from `btfbench synthesize`")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--raw", default=None, help="also save the linear float image as .npy")
    p.add_argument("--force", action="store_true")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the content-hash check of a native store rendered as the raw model")


def load_renderable(path, verify: bool = True):
    """A :class:`btfbench.data.fit.Fit` from a fit folder or a ``.ptm`` file, or the raw fit of a data source
    (read through :func:`btfbench.cli.checks.open_data`: its content hash checked unless ``verify`` is false,
    NaN/Inf refused)."""
    from btfbench.data.fit import Fit

    if Fit.is_fit(path):
        from btfbench.models import load_fit

        return load_fit(path)
    from btfbench.data.io import detect_layout

    if detect_layout(path) == "ptm":  # a PTM file is already a fitted model (one view)
        from btfbench.data.io.ptm import load_ptm

        return load_ptm(path)

    from btfbench.gpu.render import raw_fit_from_btf

    return raw_fit_from_btf(open_data(path, verify=verify))


def save_png(rgb, path) -> None:
    """sRGB-encode linear ``rgb`` ``[H, W, 3]`` (exact transfer, clipped to [0, 1]) and write an 8-bit PNG
    (PNG whatever the name's suffix, so it can write into an atomic writer's temporary)."""
    import numpy as np
    from PIL import Image

    from btfbench.data.colour import srgb_encode

    enc = np.asarray(srgb_encode(np.clip(np.nan_to_num(rgb, nan=0.0), 0.0, 1.0)))
    Image.fromarray(np.round(enc * 255.0).astype(np.uint8)).save(path, format="PNG")


def run(args) -> int:
    import numpy as np

    from btfbench.gpu.render import render
    from btfbench.gpu.scene import Camera, lights_from_directions

    from btfbench.data.files import atomic_file

    out = check_output(args.output, inputs=[args.fit], force=args.force, create_parents=False, allow_inside=True,
                       replaces="png")
    if args.raw:
        check_output(args.raw, inputs=[args.fit, args.output], force=args.force, flag="--raw",
                     create_parents=False, allow_inside=True, replaces="npy")
    fit = load_renderable(args.fit, verify=not args.no_verify)
    theta, phi = args.view
    lights = lights_from_directions(args.light, point=args.point_light)
    index = None
    if args.index:
        from btfbench.data.texsynth.indexfile import load_index

        index = load_index(args.index).source_coordinates()
    tiling = args.tiling
    if args.material_scale:
        from btfbench.gpu.scene import material_tiling

        tiling = material_tiling(args.scene, fit.texel_shape if index is None else index.shape[:2])
    rgb, mask = render(fit, args.scene, Camera(theta, phi), lights, size=args.size, tiling=tiling,
                       dtype=args.dtype, device=args.device, index=index, filter=args.filter)
    # Both files or neither: each goes to a temporary; the renames come only after both are complete.
    with atomic_file(out, overwrite=args.force) as tmp_png:
        if args.raw:
            with atomic_file(args.raw, overwrite=args.force) as tmp_raw:
                save_png(rgb, tmp_png)
                with open(tmp_raw, "wb") as fh:
                    np.save(fh, rgb.astype(np.float32))
        else:
            save_png(rgb, tmp_png)
    print(f"wrote {out} ({args.scene}, {args.size}x{args.size}, {fit.model_id}, {args.dtype}, {args.device}); "
          f"covered {mask.mean():.1%}, mean linear value {float(rgb[mask].mean()) if mask.any() else 0.0:.4g}")
    return 0
