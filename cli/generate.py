"""``btfbench generate MATERIAL -o OUT [--texels N] [--sampling S] [--layout native|ubo2003] ...``.

Renders a synthetic BTF material (:func:`btfbench.data.synthetic.generate`) and writes it in the native
format or the UBO2003 layout; refuses to overwrite without ``--force``.  A native output of more than 128
texels per side is streamed view by view (:func:`btfbench.data.synthetic.generate_to`).
"""

from __future__ import annotations

HELP = "render a synthetic BTF material"


def add_arguments(p) -> None:
    p.add_argument("material", help="corduroy, knitted_wool, proposte, flat, klobe, lafortune")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--texels", type=int, default=64, help="texels per side (8..256)")
    p.add_argument("--sampling", default="ubo2003", choices=["ubo2003", "ubo2014"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layout", default="native", choices=["native", "ubo2003"])
    p.add_argument("--dtype", default="float32", choices=["float32", "float16"], help="native on-disk dtype")
    p.add_argument("--force", action="store_true", help="replace an existing output")
    p.add_argument("--quiet", action="store_true")


def run(args) -> int:
    from btfbench.data.io import save_native
    from btfbench.data.synthetic import generate

    from btfbench.cli.checks import check_output

    out = check_output(args.output, force=args.force)
    if args.layout == "native" and args.texels > 128:
        # Too large to hold in memory (5 GB at 256^2): stream view by view into the native writer.
        from btfbench.data.synthetic import generate_to

        generate_to(out, args.material, texels=args.texels, sampling=args.sampling, seed=args.seed,
                    progress=not args.quiet, dtype=args.dtype, overwrite=args.force)
        print(f"wrote {out} (native, streamed): {args.material} {args.texels}x{args.texels} texels, "
              f"sampling {args.sampling}")
        return 0
    btf = generate(args.material, texels=args.texels, sampling=args.sampling, seed=args.seed,
                   progress=not args.quiet)
    if args.layout == "native":
        save_native(btf, out, dtype=args.dtype, overwrite=args.force)
    else:
        from btfbench.data.io.ubo2003 import write_ubo2003

        write_ubo2003(btf, out, overwrite=args.force)
    d = btf.describe()
    print(f"wrote {out} ({args.layout}): {d['name']} {d['views']} views x {d['lights']} lights x "
          f"{d['height']}x{d['width']} texels, sampling {d['view_sampling']}")
    return 0
