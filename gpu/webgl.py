"""The browser viewer: the shared shaders derived for WebGL2 (GLSL ES 3.00) and the viewer page built from fits.

GLSL ES variant, derived when the page is built (:func:`to_es`), never kept as a second copy: the program is
expanded from the same files as :class:`btfbench.gpu.renderer.GLRenderer` uses
(:func:`btfbench.gpu.program.load_source`:
``btf.vert.glsl``, ``btf.frag.glsl`` with ``frame.glsl``, ``view_interp.glsl``, ``lobe.glsl`` and the model's
hook), with the same build defines (:func:`btfbench.gpu.packing.pack_fit`), and then rewritten mechanically:

1. ``#version 450 core`` -> ``#version 300 es``;
2. default precision statements right after the ``#define`` block (:data:`ES_PRECISION`: ``highp`` for float,
   int and every sampler type the shared program declares; ES has no default for ``sampler2DArray`` /
   ``isampler2D`` and only ``lowp`` for ``sampler2D`` / ``samplerCube`` in a fragment shader);
3. fragment stage only: ``void main()`` renamed ``btf_main()`` and the viewer epilogue
   (``gpu/viewer/epilogue.frag.glsl``) appended, whose ``main`` calls it and, when the browser has no
   float render target, writes exposure-scaled sRGB instead of linear radiance (``u_encode_exposure > 0``).

Desktop-only constructs with no ES 3.00 equivalent (double precision, 1D/buffer samplers, ``layout(binding)``,
``textureGather`` ...) are refused with :class:`ShaderPortError` naming the file, so a plugin hook that uses one
fails when the page is built rather than in the browser.  ``N_LIGHTS`` is left out of the fragment source: the
page inserts ``#define N_LIGHTS k`` after the version line for the light count it draws (one program per count,
as the desktop renderer compiles).

Page (:func:`build_page`): ``index.html``, ``viewer.js``, ``viewer.css`` (``gpu/viewer/``, no third-party code),
``data/manifest.js`` (``window.BTFBENCH_MANIFEST``: the ES sources per fit, texture descriptions, meshes, the
initial :class:`ViewState`) and the binary blobs: little-endian float32 (``f32``) / float16 (``f16``) / uint32
(``u32``) arrays in C order, as ``data/<name>.bin`` (fetched over HTTP, :func:`serve`) or, ``embed=True``, as
``data/<name>.js`` scripts holding base64 (``window.BTFBENCH_BLOBS[name] = "..."``), which a page opened from
disk (``file://``, where ``fetch`` is refused) loads with plain ``<script>`` tags.

Texture layouts are those of the desktop renderer (:mod:`btfbench.gpu.packing`): ``u_params`` / ``u_colour`` 2D
arrays ``[layers, h, w, C]``,
``u_shared`` 2D ``[rows, L, 4]``, ``u_view_*`` / ``u_light_*`` cube maps ``[6, R, R, 4]`` float32
(:func:`btfbench.gpu.cubemap.interpolation_cubemaps`, face order +X, -X, +Y, -Y, +Z, -Z, row = t), and the
scene meshes of :mod:`btfbench.gpu.scene` as ``[N, 11]`` float32 vertices (position, normal, tangent, uv) and
``[M, 3]`` uint32 triangles.  Frames as everywhere: world z up; tangent space x = tangent, z = normal.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import html
import http.server
import json
import re
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from btfbench.gpu.cubemap import interpolation_cubemaps
from btfbench.gpu.packing import pack_fit
from btfbench.gpu.program import load_source
from btfbench.gpu.renderer import FILTERS, MAX_LIGHTS, check_filter
from btfbench.gpu.scene import SCENES, make_mesh
from btfbench.data.lightsets import light_sampling_of

__all__ = ["VIEWER_DIR", "ES_VERSION", "ES_PRECISION", "ShaderPortError", "to_es", "es_shaders", "ViewState",
           "build_page", "serve", "MAX_PANELS", "MAX_EMBED_BYTES", "VIEWER_FORMAT"]

#: The page's own files (html, js, css, the display and epilogue GLSL ES shaders).
VIEWER_DIR = Path(__file__).resolve().parent / "viewer"
ES_VERSION = "#version 300 es"
#: Default precisions of the ES variant (every sampler type the shared program may declare).
ES_PRECISION = ("precision highp float;\nprecision highp int;\nprecision highp sampler2D;\n"
                "precision highp sampler2DArray;\nprecision highp samplerCube;\nprecision highp isampler2D;\n")
#: At most this many fits side by side (one synchronised camera).
MAX_PANELS = 4
#: A blob embedded as base64 must stay below this (a JavaScript string of 4/3 of it is created when the page loads).
MAX_EMBED_BYTES = 384 * 2 ** 20
VIEWER_FORMAT = "btfbench-viewer"

_VERSION_LINE = re.compile(r"\A[ \t]*#version[ \t]+450[ \t]+core[ \t]*\n")
_MAIN = re.compile(r"^([ \t]*)void[ \t]+main[ \t]*\([ \t]*(void)?[ \t]*\)", re.MULTILINE)
_DEFINE = re.compile(r"^#define [^\n]*\n", re.MULTILINE)
#: Desktop GLSL with no GLSL ES 3.00 counterpart: (pattern, what it is).
_DESKTOP_ONLY = (
    (r"\b(double|[di]?dvec[234]|dmat[234](x[234])?)\b", "double precision"),
    (r"\b[iu]?sampler(1D|1DArray|Buffer|2DRect|2DMS|2DMSArray|CubeArray)(Shadow)?\b", "a sampler type"),
    (r"\b[iu]?image(1D|2D|3D|Cube|Buffer|2DArray)\b", "an image type"),
    (r"layout\s*\([^)]*\b(binding|std430|offset|component|index)\b", "a layout qualifier"),
    (r"\b(textureGather|textureGatherOffset|textureQueryLod|textureQueryLevels|imageLoad|imageStore|"
     r"atomicAdd|memoryBarrier|barrier|interpolateAtCentroid|interpolateAtSample|interpolateAtOffset)\s*\(",
     "a built-in function"),
    (r"\b(noperspective|subroutine|patch|buffer|shared|coherent|readonly|writeonly)\b\s+\w", "a qualifier"),
    (r"\bgl_(ClipDistance|CullDistance|PrimitiveID|Layer|ViewportIndex|SampleID|SampleMask)\b",
     "a built-in variable"),
    (r"^[ \t]*#extension\b", "an #extension directive"),
)


class ShaderPortError(ValueError):
    """A shader uses a desktop-only GLSL construct that has no GLSL ES 3.00 equivalent."""


def _origin_of(source: str, pos: int) -> str:
    """The file (``// begin NAME`` ... ``// end NAME`` of the include expansion) position ``pos`` lies in."""
    stack = []
    for m in re.finditer(r"^// (begin|end) (\S+)$", source[:pos], re.MULTILINE):
        if m.group(1) == "begin":
            stack.append(m.group(2))
        elif stack:
            stack.pop()
    return stack[-1] if stack else "the main file"


def to_es(source: str, stage: str, name: str = "shader") -> str:
    """The GLSL ES 3.00 variant of an expanded desktop ``#version 450 core`` source (module docstring, steps 1-3).

    ``stage``: ``"vertex"`` | ``"fragment"``; ``name``: the file, for error messages.  Raises
    :class:`ShaderPortError` for a desktop-only construct or a source that is not ``#version 450 core``.
    """
    if stage not in ("vertex", "fragment"):
        raise ValueError(f"stage must be vertex or fragment, got {stage!r}")
    if not _VERSION_LINE.match(source):
        raise ShaderPortError(f"{name}: does not start with '#version 450 core'")
    # comments may say anything (removed keeping the line numbers, see _locate)
    code = re.sub(r"/\*.*?\*/", lambda m: "\n" * m.group(0).count("\n"), source, flags=re.DOTALL)
    code = re.sub(r"//[^\n]*", "", code)
    for pattern, what in _DESKTOP_ONLY:
        m = re.search(pattern, code, re.MULTILINE)
        if m:
            where = _origin_of(source, _locate(source, code, m.start()))
            raise ShaderPortError(f"{name} ({where}): {what} {m.group(0).strip()!r} has no GLSL ES 3.00 "
                                  f"equivalent (the browser viewer cannot use it)")
    body = _VERSION_LINE.sub("", source, count=1)
    defines = ""
    while True:                                   # the build defines load_source put after the version line
        m = _DEFINE.match(body)
        if not m:
            break
        defines += m.group(0)
        body = body[m.end():]
    out = f"{ES_VERSION}\n{defines}{ES_PRECISION}{body}"
    if stage == "fragment":
        out, n = _MAIN.subn(r"\1void btf_main()", out)
        if n != 1:
            raise ShaderPortError(f"{name}: expected one 'void main()', found {n}")
        out += "\n// --- viewer epilogue (btfbench.gpu.webgl) ---\n" + _epilogue()
    return out


def _locate(source: str, code: str, pos: int) -> int:
    """Position in ``source`` of position ``pos`` of ``source`` with its comments removed (same line number)."""
    line = code.count("\n", 0, pos)
    return sum(len(s) + 1 for s in source.split("\n")[:line])


def _epilogue() -> str:
    return (VIEWER_DIR / "srgb.glsl").read_text() + (VIEWER_DIR / "epilogue.frag.glsl").read_text()


def es_shaders(packed, filter: str = "bilinear") -> dict[str, str]:
    """``{"vertex", "fragment"}`` GLSL ES 3.00 sources of the shading program of a
    :class:`btfbench.gpu.packing.PackedFit` (its defines and hook; ``USE_INDEX`` 0; no ``N_LIGHTS``; texel
    ``filter`` ``"bilinear"`` | ``"nearest"`` as the desktop renderer's, :data:`btfbench.gpu.renderer.FILTERS`)."""
    defines = dict(packed.defines, USE_INDEX=0, TEXEL_FILTER=FILTERS[check_filter(filter)])
    vertex = load_source("btf.vert.glsl", defines, includes=packed.includes)
    fragment = load_source("btf.frag.glsl", defines, includes=packed.includes)
    return {"vertex": to_es(vertex, "vertex", "btf.vert.glsl"),
            "fragment": to_es(fragment, "fragment", f"btf.frag.glsl (model {packed.model_id})")}


def display_shaders() -> dict[str, str]:
    """The viewer's compositing pass (exposure, sRGB, heat map), written in GLSL ES 3.00 (``gpu/viewer/``)."""
    return {"vertex": load_source("display.vert.glsl", root=VIEWER_DIR),
            "fragment": load_source("display.frag.glsl", root=VIEWER_DIR)}


@dataclass
class ViewState:
    """One frame of the viewer (the page's ``state``; also its URL hash).

    ``scene``: plane | sphere | torus; ``view``: camera (theta, phi) degrees, theta in [0, 90);
    ``lights``: directional lights (theta, phi) degrees, intensity 1 (``point``: point lights at distance 3 with
    intensity 9, as ``btfbench render --point-light``); ``size``: pixels per panel side; ``panels``: fit index
    per panel (1..:data:`MAX_PANELS`); ``diff``: index of the reference fit of the heat map (None: images);
    ``heat_range``: sRGB difference shown as full scale; ``exposure``: linear scale before sRGB;
    ``tiling``: texture repetitions; ``distance``: camera distance (perspective scenes); ``target``: render
    target ``auto`` | ``float32`` | ``float16`` | ``rgba8`` (auto: the first the browser can render to);
    ``scale``: render resolution relative to ``size`` (1, 0.5, 0.25).
    """

    scene: str = "sphere"
    view: tuple[float, float] = (45.0, 0.0)
    lights: list = field(default_factory=lambda: [(30.0, 60.0)])
    point: bool = False
    size: int = 512
    panels: list = field(default_factory=lambda: [0])
    diff: int | None = None
    heat_range: float = 0.1
    exposure: float = 1.0
    tiling: float = 1.0
    distance: float = 4.0
    target: str = "auto"
    scale: float = 1.0

    def check(self, n_fits: int) -> "ViewState":
        """Raise ``ValueError`` for a state the page cannot draw with ``n_fits`` fits; returns self."""
        if self.scene not in SCENES:
            raise ValueError(f"unknown scene {self.scene!r}; known: {sorted(SCENES)}")
        if not 1 <= len(self.panels) <= MAX_PANELS:
            raise ValueError(f"1..{MAX_PANELS} fits side by side, got {len(self.panels)}")
        if any(not 0 <= p < n_fits for p in self.panels):
            raise ValueError(f"panel fit indices {self.panels} outside 0..{n_fits - 1}")
        if self.diff is not None and not 0 <= self.diff < n_fits:
            raise ValueError(f"difference reference {self.diff} outside 0..{n_fits - 1}")
        if not 1 <= len(self.lights) <= MAX_LIGHTS:
            raise ValueError(f"need 1..{MAX_LIGHTS} lights, got {len(self.lights)}")
        if self.target not in ("auto", "float32", "float16", "rgba8"):
            raise ValueError(f"render target {self.target!r} is not auto, float32, float16 or rgba8")
        if self.scale not in (1.0, 0.5, 0.25):
            raise ValueError(f"render scale {self.scale} is not 1, 0.5 or 0.25")
        return self

    def to_json(self) -> dict:
        d = asdict(self)
        d["view"] = [float(x) for x in self.view]
        d["lights"] = [[float(t), float(p)] for t, p in self.lights]
        return d


class _Blobs:
    """The binary arrays of a page, deduplicated by content."""

    def __init__(self):
        self.arrays: dict[str, np.ndarray] = {}
        self.specs: dict[str, dict] = {}
        self._by_hash: dict[str, str] = {}

    def add(self, stem: str, array: np.ndarray) -> str:
        a = np.ascontiguousarray(array)
        kind = {np.dtype(np.float32): "f32", np.dtype(np.float16): "f16", np.dtype(np.uint32): "u32",
                np.dtype(np.uint8): "u8"}.get(a.dtype)
        if kind is None:
            raise TypeError(f"blob {stem}: dtype {a.dtype} is not float32, float16, uint32 or uint8")
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        digest = hashlib.blake2b(a.tobytes(), digest_size=12).hexdigest() + kind + str(a.shape)
        if digest in self._by_hash:
            return self._by_hash[digest]
        name = f"{stem}-{len(self.arrays)}"
        self.arrays[name] = a
        self.specs[name] = {"dtype": kind, "shape": list(a.shape), "bytes": int(a.nbytes), "file": f"data/{name}.bin"}
        self._by_hash[digest] = name
        return name


def _fit_entry(fit, label: str, dtype: str, cube_resolution: int, blobs: _Blobs, index: int,
               filter: str = "bilinear") -> dict:
    packed = pack_fit(fit, dtype)
    shaders = es_shaders(packed, filter)
    textures = {"u_params": {"kind": "array", "blob": blobs.add(f"fit{index}-params", packed.params)}}
    if packed.colour is not None:
        textures["u_colour"] = {"kind": "array", "blob": blobs.add(f"fit{index}-colour", packed.colour)}
    if packed.shared is not None:
        textures["u_shared"] = {"kind": "2d", "blob": blobs.add(f"fit{index}-shared", packed.shared)}
    if packed.quant is not None:            # u8 storage: the scale/offset table (gpu/storage.py)
        textures["u_quant"] = {"kind": "2d", "blob": blobs.add(f"fit{index}-quant", packed.quant)}
    views = blobs.add("cube-views", interpolation_cubemaps(fit.view_sampling, cube_resolution))
    textures["u_view_a"] = {"kind": "cube", "blob": views, "map": 0}
    textures["u_view_b"] = {"kind": "cube", "blob": views, "map": 1}
    if packed.defines.get("LIGHT_INTERP"):
        lights = blobs.add("cube-lights", interpolation_cubemaps(light_sampling_of(fit), cube_resolution))
        textures["u_light_a"] = {"kind": "cube", "blob": lights, "map": 0}
        textures["u_light_b"] = {"kind": "cube", "blob": lights, "map": 1}
    h, w = packed.texels
    return {"label": label, "model": packed.model_id, "texels": [int(h), int(w)], "fields": packed.fields,
            "defines": {k: (v if isinstance(v, (int, float, str)) else str(v)) for k, v in packed.defines.items()},
            "vertex": shaders["vertex"], "fragment": shaders["fragment"], "textures": textures,
            "texture_bytes": int(packed.nbytes), "dtype": dtype}


def _js_string(value) -> str:
    """JSON for a ``<script>`` body: no ``</script>`` can end it early."""
    return json.dumps(value, separators=(",", ":")).replace("</", "<\\/")


def build_page(fits, out_dir, *, labels=None, dtype: str = "f32", cube_resolution: int = 128, embed: bool = True,
               state: ViewState | None = None, title: str = "btfbench viewer", filter: str = "bilinear") -> Path:
    """Write the viewer page of ``fits`` (:class:`btfbench.data.fit.Fit` s) into the existing folder ``out_dir``.

    ``labels``: one name per fit (default: the model ids); ``dtype``: parameter texture storage ``f32`` | ``f16`` | ``u8``;
    ``cube_resolution``: texels per cube-map face (the desktop renderer's default 128, so frames match
    ``btfbench render``); ``embed``: blobs as base64 scripts (works from ``file://``), else ``.bin`` files for
    :func:`serve`; ``state``: the initial frame (default: the fits side by side, up to :data:`MAX_PANELS`);
    ``filter``: texel filter of the shading programs (as ``btfbench render --filter``).  Returns ``out_dir / "index.html"``.
    """
    fits = list(fits)
    if not fits:
        raise ValueError("the viewer needs at least one fit")
    labels = list(labels) if labels is not None else [f.model_id for f in fits]
    if len(labels) != len(fits):
        raise ValueError(f"{len(labels)} labels for {len(fits)} fits")
    state = (state or ViewState(panels=list(range(min(len(fits), MAX_PANELS))))).check(len(fits))
    out = Path(out_dir)
    blobs = _Blobs()
    check_filter(filter)
    entries = [_fit_entry(f, lab, dtype, cube_resolution, blobs, i, filter)
               for i, (f, lab) in enumerate(zip(fits, labels))]
    meshes = {}
    for scene in SCENES:
        mesh = make_mesh(scene)
        meshes[scene] = {"vertices": blobs.add(f"mesh-{scene}-vertices", mesh.interleaved()),
                         "indices": blobs.add(f"mesh-{scene}-indices", mesh.indices.astype(np.uint32)),
                         "count": int(mesh.indices.size)}
    manifest = {"format": VIEWER_FORMAT, "version": 1, "title": title, "fits": entries, "meshes": meshes,
                "blobs": blobs.specs, "display": display_shaders(),
                "max_lights": MAX_LIGHTS, "max_panels": MAX_PANELS, "state": state.to_json(), "embedded": embed}
    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    scripts = ["data/manifest.js"]
    for name, array in blobs.arrays.items():
        if embed:
            if array.nbytes > MAX_EMBED_BYTES:
                raise ValueError(f"{name}: {array.nbytes / 2 ** 20:.0f} MiB is too large to embed in a page that "
                                 f"opens from disk (limit {MAX_EMBED_BYTES // 2 ** 20} MiB); serve it instead "
                                 f"(btfbench view without --out) or use --dtype f16")
            text = base64.b64encode(array.tobytes()).decode("ascii")
            (data / f"{name}.js").write_text(f"window.BTFBENCH_BLOBS[{json.dumps(name)}]=\"{text}\";\n")
            scripts.append(f"data/{name}.js")
        else:
            array.tofile(data / f"{name}.bin")
    (data / "manifest.js").write_text("window.BTFBENCH_BLOBS=window.BTFBENCH_BLOBS||{};\n"
                                      f"window.BTFBENCH_MANIFEST={_js_string(manifest)};\n")
    for asset in ("viewer.js", "viewer.css"):
        (out / asset).write_text((VIEWER_DIR / asset).read_text())
    tags = "\n".join(f'<script src="{html.escape(s)}"></script>' for s in scripts)
    page = (VIEWER_DIR / "index.html").read_text()
    page = page.replace("<!--TITLE-->", html.escape(title)).replace("<!--DATA-->", tags)
    (out / "index.html").write_text(page)
    return out / "index.html"


def serve(folder, host: str = "127.0.0.1", port: int = 0):
    """A started ``http.server.ThreadingHTTPServer`` serving only ``folder`` on ``host:port`` (0: a free port),
    quiet; call ``shutdown()`` and ``server_close()`` to stop it.  ``OSError`` naming the address when it
    cannot listen."""
    class Handler(http.server.SimpleHTTPRequestHandler):
        extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map, ".js": "text/javascript",
                          ".bin": "application/octet-stream"}

        def log_message(self, format, *args):   # one line per request would drown the URL
            pass

    try:
        server = http.server.ThreadingHTTPServer((host, int(port)),
                                                 functools.partial(Handler, directory=str(folder)))
    except OSError as exc:
        raise OSError(exc.errno, f"cannot listen on {host}:{port} ({exc.strerror or exc}); choose another "
                                 f"--port") from None
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, name="btfbench-view-server", daemon=True).start()
    return server
