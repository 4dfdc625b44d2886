"""``btfbench convert SRC -o DST [--components K] [--layout native|npy|ubo2003] [--force] [--force-large]``.

Converts any data source :func:`btfbench.data.io.open_btf` reads (a UBO2014 ``.btf`` file, a native store,
UBO2003/UTIA/RTI folders) into:

* ``DST.npy``: the dense float32 ``[view, light, y, x, 3]`` array (linear RGB, cosine included), for small
  data only: refused above :data:`NPY_LIMIT_BYTES` (2 GiB) unless ``--force-large``; written view by view
  into a memory-mapped ``.npy``, atomically;
* a native store folder (``DST.btfn`` or any other folder name, the default): decoded view by view through
  :class:`btfbench.data.io.native.NativeWriter`, never holding the dense tensor (a 400^2 x 151 x 151 file
  needs 43.8 GB of disk and about 300 MB of RAM per view);
* ``--layout ubo2003``: a UBO2003 folder of 8-bit sRGB PNGs (values clipped to [0, 1] by that format; its
  names need integer-degree directions, which the Dome 1 rings 11, 23.5, 37.5, ... are not: refused then);
* ``DST.btf`` (or ``--layout btf``): a UBO2014 DFMF file (``!DFMF08FCR``) through
  :func:`btfbench.data.io.ubo2014_write.write_btf`: a truncated SVD per channel of the decorrelated values,
  ``--colour-model yuv`` (default, as the UBO2014 distribution) or ``rgb``, ``--scalar half`` (default; or
  ``float``, ``double``), ``--components K`` per channel (default ``min(64, V L, H W)``), cosine flag 1
  (btfbench's values include ``cos(theta_l)``).  The SVD needs the dense tensor in memory (float64), so a
  source whose dense float32 tensor exceeds :data:`BTF_LIMIT_BYTES` (1 GiB) is refused unless
  ``--force-large``.

``--components K`` truncates a UBO2014 source to at most K components per channel (for a ``.btf`` DST: the
components written; the source is then read with all of its own).  Outputs are atomic and an existing DST is
refused unless ``--force``.
"""

from __future__ import annotations

import time
from pathlib import Path

from btfbench.cli.checks import check_output, open_data

# numpy and btfbench.data are imported inside the functions that need them: `btfbench convert --help` imports no
# numpy.

HELP = "convert a data source (e.g. a UBO2014 .btf) to .npy, a native store, a UBO2003 folder or a UBO2014 .btf"

__all__ = ["HELP", "add_arguments", "run", "NPY_LIMIT_BYTES", "BTF_LIMIT_BYTES", "BTF_DEFAULT_COMPONENTS"]

#: Largest dense ``.npy`` written without ``--force-large``.
NPY_LIMIT_BYTES = 2 << 30
#: Largest source (dense float32 bytes) factorised into a ``.btf`` without ``--force-large``.
BTF_LIMIT_BYTES = 1 << 30
#: Components per channel of a written ``.btf`` when ``--components`` is not given (at most the matrix rank).
BTF_DEFAULT_COMPONENTS = 64
_SCALARS = {"half": 2, "float": 4, "double": 8}
_COLOUR_MODELS = {"rgb": 0, "yuv": 1}


def add_arguments(p) -> None:
    p.add_argument("src", help="any data source btfbench reads (UBO2014 .btf, native store, UBO2003 folder, ...)")
    p.add_argument("-o", "--output", required=True, help="DST: a .npy file or a folder")
    p.add_argument("--layout", choices=["native", "npy", "ubo2003", "btf"], default=None,
                   help="output layout (default: npy for a DST ending in .npy, btf (UBO2014 DFMF) for .btf, "
                        "else a native store)")
    p.add_argument("--components", type=int, default=None,
                   help="UBO2014 sources: use at most K components; a .btf DST: K components per channel "
                        f"(default {BTF_DEFAULT_COMPONENTS} or the rank)")
    p.add_argument("--colour-model", choices=list(_COLOUR_MODELS), default="yuv", help=".btf DST: colour model")
    p.add_argument("--scalar", choices=list(_SCALARS), default="half", help=".btf DST: factor precision")
    p.add_argument("--dtype", choices=["float32", "float16"], default="float32", help="native store dtype")
    p.add_argument("--force", action="store_true", help="replace an existing DST")
    p.add_argument("--force-large", action="store_true",
                   help=f"allow a dense .npy larger than {NPY_LIMIT_BYTES >> 30} GiB, or a .btf from a source "
                        f"larger than {BTF_LIMIT_BYTES >> 30} GiB (dense float32)")
    p.add_argument("--quiet", action="store_true", help="no summary line")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the content-hash check of a native SRC (the copy then records a hash of what was read)")


def run(args) -> int:
    import numpy as np

    from btfbench.data.files import atomic_file
    from btfbench.data.io import detect_layout

    src, dst = Path(args.src), Path(args.output)
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such data source")
    layout = args.layout or {".npy": "npy", ".btf": "btf"}.get(dst.suffix.lower(), "native")
    if args.components is not None and args.components < 1:
        raise ValueError(f"--components must be >= 1, got {args.components}")
    # DST is never SRC, inside it or a folder holding it, and --force replaces only an output of DST's kind.
    check_output(dst, inputs=[src], force=args.force,
                 replaces={"npy": "npy", "btf": "btf", "native": "store"}.get(layout, "angle-folders"))
    kind = detect_layout(src)
    kwargs = {}
    if args.components is not None and layout != "btf":
        if kind != "ubo2014":
            raise ValueError(f"--components applies to UBO2014 .btf sources, {src} is {kind}")
        kwargs["components"] = args.components
    # The source's content hash is checked first: a damaged store is refused, never copied under a fresh hash.
    btf = open_data(src, verify=not args.no_verify, **kwargs)
    t0 = time.perf_counter()
    if layout == "npy":
        nbytes = int(np.prod(btf.data.shape, dtype=np.int64)) * 4
        if nbytes > NPY_LIMIT_BYTES and not args.force_large:
            raise ValueError(f"{dst}: a dense float32 .npy of shape {tuple(btf.data.shape)} is {nbytes / 2**30:.1f} "
                             f"GiB (limit {NPY_LIMIT_BYTES >> 30} GiB); write a native store (a folder DST) or "
                             "pass --force-large")
        from btfbench.data.io.native import check_free_space, reserve_blocks

        check_free_space(dst.resolve().parent, nbytes, dst)
        with atomic_file(dst, overwrite=args.force) as tmp:
            out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=tuple(btf.data.shape))
            reserve_blocks(tmp)  # ENOSPC now, never a SIGBUS in the memory-mapped writes below
            from btfbench.data.io.ubo2014 import UBO2014Array

            idx = [np.arange(n) for n in btf.data.shape[1:4]]
            for v in range(btf.n_views):
                if isinstance(btf.data, UBO2014Array):  # decoded straight into the mapped file
                    btf.data.decode([v], *idx, out=out[v:v + 1])
                else:
                    out[v] = np.asarray(btf.data[v], dtype=np.float32)
            out.flush()
            del out
    elif layout == "btf":
        from btfbench.data.io.ubo2014_write import write_btf

        nbytes = int(np.prod(btf.data.shape, dtype=np.int64)) * 4
        if nbytes > BTF_LIMIT_BYTES and not args.force_large:
            raise ValueError(f"{dst}: writing a .btf factorises the dense tensor in memory; the source's "
                             f"{tuple(btf.data.shape)} is {nbytes / 2**30:.1f} GiB as float32 (limit "
                             f"{BTF_LIMIT_BYTES >> 30} GiB, several times that in working memory); pass "
                             "--force-large to try anyway")
        rank = min(btf.n_views * btf.n_lights, btf.height * btf.width)
        k = min(rank, args.components if args.components is not None else BTF_DEFAULT_COMPONENTS)
        write_btf(btf, dst, fmt="DFMF", components=k, colour_model=_COLOUR_MODELS[args.colour_model],
                  scalar_size=_SCALARS[args.scalar], cosine_in_data=True, overwrite=args.force)
        layout = f"UBO2014 DFMF, {args.colour_model.upper()}, {args.scalar}, {k} components per channel"
    elif layout == "native":
        from btfbench.data.io.ubo2014 import stream_to_native

        stream_to_native(btf, dst, dtype=args.dtype, overwrite=args.force)
    else:
        from btfbench.data.io.ubo2003 import write_ubo2003

        write_ubo2003(btf, dst, overwrite=args.force)
    if not args.quiet:
        print(f"{src} ({kind}) -> {dst} ({layout}): {btf.n_views} views x {btf.n_lights} lights x "
              f"{btf.height} x {btf.width}, {time.perf_counter() - t0:.2f} s")
    return 0
