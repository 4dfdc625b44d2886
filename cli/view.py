"""``btfbench view FIT [FIT ...] [--port N] [--out DIR] [--screenshot OUT.png]``: the WebGL2 browser viewer.

Each ``FIT`` is what ``btfbench render`` takes (:func:`btfbench.cli.render.load_renderable`: a fit folder, a
``.ptm`` file, or a data source, shown as the ``raw`` model -- the way to compare fits against the raw data).
The page (:mod:`btfbench.gpu.webgl`) renders with WebGL2 through the GLSL ES variant of the shared shading
program, derived from ``gpu/shaders`` when the page is built: drag to orbit, shift-drag (or right-drag) to move
the light, up to four fits side by side with one camera, a heat map of the sRGB difference against one of them
(``--diff K``: the K-th FIT), exposure, scene, size, an fps readout.

* no ``--out`` / ``--screenshot``: serve the page on ``http://HOST:PORT/`` (127.0.0.1 unless ``--host``;
  ``--port 0`` picks a free port) until Ctrl-C;
* ``--out DIR``: write a self-contained page (``index.html``, ``viewer.js``, ``viewer.css``, ``data/``) that works
  from disk with no network (data embedded as base64 scripts), atomically;
* ``--screenshot OUT.png``: render exactly the frame given by ``--scene --view --light --size --exposure``
  in headless Chromium (:mod:`btfbench.gpu.browser`) and save the canvas: ``n * size`` x ``size`` pixels for
  ``n`` fits side by side, 8-bit sRGB, the same frame as ``btfbench render`` with the same arguments (whose
  defaults these are).  Needs Chromium (``apt-get install -y chromium``); with ``--out`` too, the written page
  is the one photographed.

Arguments are checked before anything is loaded (:mod:`btfbench.cli.checks`), as for ``render``; ``--plugin
MODULE:CLASS`` registers a model from another package first (its GLSL hook is derived like the built-in ones).
Exit codes as everywhere (:mod:`btfbench.cli`): no Chromium, or a frame beyond the browser's limits, is 3.
"""

from __future__ import annotations

import io
import tempfile
import time
from pathlib import Path

from btfbench.cli.checks import (MAX_TILING, allow_negative_values, check_output, direction, direction_list,
                                 float_range, int_range, positive_float)
from btfbench.gpu.browser import (BrowserError, BrowserUnavailableError, INSTALL_HINT, PageError, capture_frame,
                                  find_chromium)

# btfbench.cli.render (another subcommand), PIL and the btfbench modules that import numpy are imported inside the
# functions that need them: `btfbench view --help` imports no numpy and no other subcommand.

HELP = "view fits in a browser (WebGL2): serve the viewer, write it as a static page, or take a screenshot"

__all__ = ["HELP", "add_arguments", "run", "MAX_SIZE", "DEFAULT_PORT"]

#: Largest panel side (four panels of 4096 pixels stay within common WebGL canvas limits).
MAX_SIZE = 4096
DEFAULT_PORT = 8765


def add_arguments(p) -> None:
    allow_negative_values(p)
    p.add_argument("fit", nargs="+", help="fit folder, .ptm file or data source (shown as the raw model)")
    p.add_argument("--port", type=int_range(0, 65535), default=DEFAULT_PORT,
                   help=f"port of the local server (default {DEFAULT_PORT}; 0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1: this machine only)")
    p.add_argument("--out", default=None, metavar="DIR", help="write a self-contained static page into DIR")
    p.add_argument("--screenshot", default=None, metavar="OUT.png",
                   help="render the frame in headless Chromium and save it as a PNG")
    p.add_argument("--scene", default="plane", choices=["plane", "sphere", "torus"])
    p.add_argument("--view", default="0,0", type=direction(90.0, closed=False),
                   help="camera THETA,PHI in degrees, theta in [0, 90)")
    p.add_argument("--light", default="0,0", type=direction_list(90.0, closed=True),
                   help="THETA,PHI in degrees, theta in [0, 90] (several separated by ';')")
    p.add_argument("--point-light", action="store_true", help="treat --light as a point light position")
    p.add_argument("--size", type=int_range(1, MAX_SIZE), default=512,
                   help=f"side of each panel in pixels (1..{MAX_SIZE})")
    p.add_argument("--exposure", type=float_range(0.0, 1e6), default=1.0, help="linear scale before the sRGB encoding")
    p.add_argument("--tiling", type=float_range(0.0, MAX_TILING), default=1.0,
                   help=f"texture repeats across the object, in (0, {MAX_TILING:g}]")
    p.add_argument("--dtype", default="f32", choices=["f32", "f16", "u8"], help="parameter texture storage")
    p.add_argument("--diff", type=int_range(1, 1 << 20), default=None, metavar="K",
                   help="heat map of every other panel's sRGB difference against the K-th FIT (1-based)")
    p.add_argument("--heat-range", type=positive_float, default=0.1,
                   help="sRGB difference shown as full scale of the heat map (default 0.1)")
    p.add_argument("--target", default="auto", choices=["auto", "float32", "float16", "rgba8"],
                   help="render target (auto: float32 where the browser can render to it, else float16, else "
                        "8-bit sRGB)")
    p.add_argument("--timeout", type=positive_float, default=120.0, help="seconds to wait for the browser")
    p.add_argument("--force", action="store_true", help="replace an existing --out folder or --screenshot file")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the content-hash check of a native store shown as the raw model")


def _state(args, n_fits: int):
    from btfbench.gpu.webgl import MAX_PANELS, ViewState

    if args.diff is not None and args.diff > n_fits:
        raise ValueError(f"--diff {args.diff}: there are only {n_fits} FIT arguments")
    if args.screenshot and n_fits > MAX_PANELS:
        raise ValueError(f"--screenshot shows at most {MAX_PANELS} fits side by side, got {n_fits}")
    return ViewState(scene=args.scene, view=args.view, lights=list(args.light), point=args.point_light,
                     size=args.size, panels=list(range(min(n_fits, MAX_PANELS))),
                     diff=None if args.diff is None else args.diff - 1, heat_range=args.heat_range,
                     exposure=args.exposure, tiling=args.tiling, target=args.target).check(n_fits)


def _labels(paths, fits) -> list[str]:
    return [f"{fit.model_id} ({Path(p).name})" for p, fit in zip(paths, fits)]


def run(args) -> int:
    from btfbench.cli.render import load_renderable
    from btfbench.gpu.webgl import ViewState, build_page

    for path in args.fit:
        if not Path(path).exists():
            raise FileNotFoundError(f"{path}: does not exist")
    out = (check_output(args.out, inputs=args.fit, force=args.force, flag="--out", replaces="page") if args.out
           else None)
    shot = None
    if args.screenshot:
        shot = check_output(args.screenshot, inputs=args.fit + ([args.out] if args.out else []), force=args.force,
                            flag="--screenshot", create_parents=False, allow_inside=True, replaces="png")
    state: ViewState = _state(args, len(args.fit))
    if shot is not None and find_chromium() is None:
        raise BrowserUnavailableError(f"chromium not found: {INSTALL_HINT}")

    fits = [load_renderable(p, verify=not args.no_verify) for p in args.fit]
    labels = _labels(args.fit, fits)
    build = dict(labels=labels, dtype=args.dtype, state=state,
                 title="btfbench viewer: " + ", ".join(labels[:4]) + (" ..." if len(labels) > 4 else ""))
    if out is not None:
        from btfbench.data.files import atomic_folder

        with atomic_folder(out, overwrite=args.force) as tmp:
            build_page(fits, tmp, embed=True, **build)
        print(f"wrote {out}/index.html ({len(fits)} fit(s); opens from disk, no network needed)")
    if shot is not None:
        if out is not None:
            _screenshot(out / "index.html", state, shot, args)
        else:
            with tempfile.TemporaryDirectory(prefix="btfbench-view-") as tmp:
                _screenshot(build_page(fits, tmp, embed=True, **build), state, shot, args)
    if out is None and shot is None:
        _serve(fits, build, args)
    return 0


def _screenshot(index_html, state, shot, args) -> None:
    from PIL import Image

    from btfbench.data.files import atomic_write_bytes

    try:
        png, info = capture_frame(index_html, state.to_json(), timeout=args.timeout)
    except PageError as exc:
        if exc.kind in ("webgl", "limit"):          # this browser's resources, not the input or a bug
            raise BrowserError(f"the browser cannot render this frame: {exc}") from None
        if exc.kind == "state":
            raise ValueError(f"the viewer refused the frame: {exc}") from None
        raise
    with Image.open(io.BytesIO(png)) as img:
        size = img.size
    expected = (len(state.panels) * state.size, state.size)
    if size != expected:
        raise RuntimeError(f"the browser returned a {size[0]}x{size[1]} image, expected {expected[0]}x{expected[1]}")
    atomic_write_bytes(shot, png, overwrite=args.force)
    print(f"wrote {shot} ({state.scene}, {len(state.panels)} x {state.size}x{state.size}, "
          f"{info.get('renderer', 'WebGL2')}, render target {info.get('target')})")


def _serve(fits, build, args) -> None:
    from btfbench.gpu.webgl import build_page, serve

    with tempfile.TemporaryDirectory(prefix="btfbench-view-") as tmp:
        build_page(fits, tmp, embed=False, **build)
        server = serve(tmp, args.host, args.port)
        try:
            host, port = server.server_address[:2]
            shown = f"[{host}]" if ":" in host else host
            print(f"serving the viewer on http://{shown}:{port}/ ({len(fits)} fit(s)); Ctrl-C stops it", flush=True)
            if host not in ("127.0.0.1", "::1", "localhost"):
                print(f"note: --host {host} lets other machines reach the viewer", flush=True)
            try:
                while True:
                    time.sleep(3600)
            except KeyboardInterrupt:   # the way to stop a server: not an error
                print("stopped", flush=True)
        finally:
            server.shutdown()
            server.server_close()
