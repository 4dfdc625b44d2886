"""``btfbench generate MATERIAL -o OUT [--texels N] [--sampling S] [--layout native|ubo2003] ...``.

Renders a synthetic BTF material (:func:`btfbench.data.synthetic.generate`) and writes it in the native
format or the UBO2003 layout; refuses to overwrite without ``--force``.  A native output of more than 128
texels per side is streamed view by view (:func:`btfbench.data.synthetic.generate_to`).

``--measured`` makes it a measured-like capture (:mod:`btfbench.data.synthetic.measured`): per-view sub-texel
registration error, Poisson shot + Gaussian read noise, clipping at full scale, 8-bit sRGB JPEG; seeded by
``--seed``.  The finer options (``--registration-px`` .. ``--jpeg-subsampling``) change one step each, their
defaults are :class:`btfbench.data.synthetic.measured.MeasuredSettings`'s, and they need ``--measured``.
"""

from __future__ import annotations

from btfbench.cli.checks import check_output, int_range

# btfbench.data (numpy) is imported inside the functions that need it: `btfbench generate --help` imports no numpy.

HELP = "render a synthetic BTF material"


def add_arguments(p) -> None:
    p.add_argument("material", help="corduroy, knitted_wool, proposte, flat, klobe, lafortune, or path traced "
                                    "with Mitsuba 3 (btfbench[mitsuba]): yarn_twill, yarn_plain, yarn_knit")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--texels", type=int, default=64, help="texels per side (8..256)")
    p.add_argument("--sampling", default="ubo2003", choices=["ubo2003", "ubo2014"])
    p.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0)
    p.add_argument("--spp", type=int, default=None,
                   help="camera paths per texel of the path-traced yarn_* materials (default 64)")
    p.add_argument("--layout", default="native", choices=["native", "ubo2003"])
    p.add_argument("--dtype", default="float32", choices=["float32", "float16"], help="native on-disk dtype")
    p.add_argument("--force", action="store_true", help="replace an existing output")
    p.add_argument("--quiet", action="store_true")
    g = p.add_argument_group("measured-like capture (see btfbench.data.synthetic.measured for the sources)")
    g.add_argument("--measured", action="store_true",
                   help="add registration error, sensor noise, clipped highlights and 8-bit sRGB JPEG")
    for flag, (cast, help_text) in MEASURED_FLAGS.items():
        g.add_argument(flag, dest=flag[2:].replace("-", "_"), default=None, type=cast, help=help_text)


#: The finer options of ``--measured``: flag -> (argparse type, help), one per
#: :data:`btfbench.data.synthetic.measured.MEASURED_KEYS` entry.  Ranges and choices are checked by
#: :class:`~btfbench.data.synthetic.measured.MeasuredSettings` in :func:`run`, before any work (``--help``
#: imports no numpy); the defaults quoted here are that class's (a test compares them).
MEASURED_FLAGS = {
    "--registration-px": (float, "largest registration shift in texels (default 0.5)"),
    "--registration-per": (str, "one registration shift per 'view' or per 'image' (default view)"),
    "--photons": (float, "electrons at full scale, 0 = no sensor noise (default 10000)"),
    "--read-noise": (float, "read noise in electrons RMS (default 10)"),
    "--exposure": (float, "gain before the sensor; full scale (clipping) at 1/exposure (default 1)"),
    "--jpeg-quality": (int, "JPEG quality 1..100, 0 = 8-bit sRGB without JPEG (default 75)"),
    "--jpeg-subsampling": (str, "JPEG chroma subsampling: 4:4:4, 4:2:2 or 4:2:0 (default 4:2:0)"),
}


def measured_from_args(args):
    """The :class:`~btfbench.data.synthetic.measured.MeasuredSettings` of ``--measured`` and its options, or
    None.  A finer option without ``--measured``, or a value out of range, is a ``ValueError`` naming the flag."""
    given = {flag: getattr(args, flag[2:].replace("-", "_")) for flag in MEASURED_FLAGS}
    given = {flag: v for flag, v in given.items() if v is not None}
    if not args.measured:
        if given:
            raise ValueError(f"{', '.join(given)} need{'s' if len(given) == 1 else ''} --measured")
        return None
    from btfbench.data.synthetic.measured import measured_settings

    for flag, value in given.items():  # one error naming the flag, before any work
        try:
            measured_settings({flag[2:].replace("-", "_"): value})
        except ValueError as exc:
            raise ValueError(f"{flag}: {str(exc).split(': ', 1)[1]}") from None
    return measured_settings({flag[2:].replace("-", "_"): v for flag, v in given.items()})


def spp_check(args) -> None:
    """``--spp`` only for the path-traced materials, and at least 1; those materials need Mitsuba: one
    ``ValueError`` naming the problem before any work."""
    from btfbench.data.synthetic import PATH_TRACED_MATERIALS

    if args.spp is not None and args.material not in PATH_TRACED_MATERIALS:
        raise ValueError(f"--spp applies to the path-traced materials ({', '.join(PATH_TRACED_MATERIALS)}), "
                         f"not {args.material}")
    if args.spp is not None and args.spp < 1:
        raise ValueError(f"--spp must be >= 1, got {args.spp}")
    if args.material in PATH_TRACED_MATERIALS:
        from btfbench.data.synthetic.mitsuba_backend import MitsubaUnavailable, mitsuba_reason

        reason = mitsuba_reason()
        if reason is not None:
            raise MitsubaUnavailable(f"{args.material}: {reason}")


def run(args) -> int:
    from btfbench.data.io import save_native
    from btfbench.data.synthetic import generate

    measured = measured_from_args(args)
    spp_check(args)
    out = check_output(args.output, force=args.force,
                       replaces="store" if args.layout == "native" else "angle-folders")
    if args.layout == "native" and args.texels > 128:
        # Too large to hold in memory (5 GB at 256^2): stream view by view into the native writer.
        from btfbench.data.synthetic import generate_to

        generate_to(out, args.material, texels=args.texels, sampling=args.sampling, seed=args.seed,
                    progress=not args.quiet, dtype=args.dtype, overwrite=args.force, measured=measured, spp=args.spp)
        print(f"wrote {out} (native, streamed): {args.material}{'-measured' if measured else ''} "
              f"{args.texels}x{args.texels} texels, sampling {args.sampling}")
        return 0
    btf = generate(args.material, texels=args.texels, sampling=args.sampling, seed=args.seed,
                   progress=not args.quiet, measured=measured, spp=args.spp)
    if args.layout == "native":
        save_native(btf, out, dtype=args.dtype, overwrite=args.force)
    else:
        from btfbench.data.io.ubo2003 import write_ubo2003

        write_ubo2003(btf, out, overwrite=args.force)
    d = btf.describe()
    print(f"wrote {out} ({args.layout}): {d['name']} {d['views']} views x {d['lights']} lights x "
          f"{d['height']}x{d['width']} texels, sampling {d['view_sampling']}")
    return 0
