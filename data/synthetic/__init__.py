r"""Synthetic, highly depth-varying BTFs: the project's test bed (no Bonn data is reachable offline).

Reproduces the effects Meseth, Mueller, Klein (2003) analyse in sections 3 and 4 -- cast shadows, masking,
parallax ("changing perceived normals"), interreflection and the light/view asymmetry of section 4.1 --
by rendering tileable heightfield materials under a BTF sampling, plus analytic materials whose known
parameters follow the pinned model layouts exactly.

Frame and measurement geometry
------------------------------
Tangent frame, z = normal, light ``l`` and view ``v`` unit vectors pointing away from the surface.  The
camera is orthographic and sharp (one ray per texel), lights are directional with a finite angular size.
The output is **rectified onto the reference plane** as measured BTFs are: texel ``(y, x)`` is the point
``p = (x, y, h_max)`` of the plane touching the top of the material; the camera ray through ``p`` along
``-v`` hits the heightfield ``h`` at the *visible point* ``q(p, v)`` (first intersection, ray-marched with
secant refinement, :func:`visible_points`).  Heights are in texel units, all lookups wrap (the tile is
periodic).

Rendering model (depth-varying materials ``corduroy``, ``knitted_wool``, ``proposte``; and ``flat``)
---------------------------------------------------------------------------------------------------
For a light ``l`` the source is a disk of angular radius 9 deg, integrated with J = 7 directions ``l_j``
(centre + a ring).  With ``V_j(x)`` the binary cast-shadow map of direction ``l_j`` (a ray march from every
heightfield point towards ``l_j``), ``n(x)`` the heightfield normal, ``rho(x)`` the RGB albedo:

    E_l(x)   = 1/J sum_j V_j(x) max(n(x) . l_j, 0)                       soft shadows + cosine
    D_l(x)   = rho(x) E_l(x)                                              direct diffuse
    S_l(x)   = (1 - s) D_l(x) + s (G_0.8 * D_l)(x)                        subsurface blur, s = 0.3
    I_l(x)   = b rho(x) (1 - Omega(x)) (G_2.5 * D_l)(x)                   one-bounce interreflection, b = 0.6
    BTF(p, l, v) = X [ S_l(q) + I_l(q) + k_s(q) / J sum_j V_j(q) max(n.l_j, 0) max(n.h_j, 0) ^ e(q) ]

``G_sigma *`` is a periodic Gaussian blur of sigma texels, ``Omega(x)`` the cosine-weighted sky openness
(visibility of 25 fixed directions), ``h_j = normalize(l_j + v)`` (Blinn-Phong, white highlight, strength
``k_s`` and exponent ``e`` vary per texel), ``q = q(p, v)``, ``X = 1.4`` the exposure.  Shadow rays and
camera rays are marched in 0.35-texel steps (0.35 N / 64 above 64^2) over the bilinear, periodic
heightfield.  Everything left of the specular term depends on
the light only and is precomputed once per light on the heightfield grid; per view only ``q`` is found and
the maps are looked up there (bilinear).  What produces each effect:

* cast shadows: ``V_j`` -- grow with the light's polar angle in grooves;
* masking / occlusion and parallax: ``q(p, v)`` moves by up to ``depth * tan(theta_v)`` texels along
  ``-v``, hides groove floors at grazing views and makes the texel show different normals (changing
  perceived normals, paper fig. 2); the camera is sharp, so these changes are discontinuous in ``v``;
* interreflection: ``I_l`` brightens occluded regions with light from their lit surroundings;
* asymmetry (section 4.1): the finite light source, the subsurface blur and the blurred bounce all low-pass
  the light domain only, so reflectance fields (``v`` fixed) are smoother in ``l`` than light fields are in
  ``v``; the model is not reciprocal.

Values are linear RGB like an 8-bit measurement (not clipped).  Measured at 64^2, ubo2003, seed 0: mean
luminance 0.16 (corduroy, knitted_wool, proposte), 0.26 (flat), 0.10 (klobe), 0.16 (lafortune); maximum
luminance 0.84 / 1.04 / 1.13 / 0.67 / 0.90 / 0.66.

Materials
---------
* ``corduroy``: 4 parallel wales along y, rounded tops with steep walls (profile
  ``clip(1 - ((2s-1)/0.8)^2, 0)^0.4``, s across the wale), flat groove floors 0.2 wale widths wide, 0.9 wale
  widths deep (16 texels at 64^2), fine pile lines, rust-red albedo darker in the grooves, satin sheen on
  the wale tops (k_s up to 0.25, e = 14).
* ``knitted_wool``: interlocking loops -- 4 rows of yarn tubes (radius 0.62 row heights) following
  sinusoids with 3 loops per row in antiphase with the neighbouring rows so adjacent rows overlap; at each
  crossing the upper tube alternates; deep holes between loops (14 texels at 64^2), ply stripes,
  two-colour jacquard (blue / cream), matte (k_s 0.03..0.08, e = 6).
* ``proposte``: embossed brocade weave -- 8 warp x 8 weft threads in a 3/1 twill whose face flips inside a
  diamond motif, threads (with small gaps between them) rising over and dipping under each other, plus an
  embossed ridge along a large diamond (13 texels deep at 64^2); silky gold warp (k_s 0.35, e = 40) and
  teal weft (k_s 0.1, e = 15).

Texel counts below 32 alias the depth materials (a corduroy wale is 4 texels wide at 16^2); the physics
tests use 32^2.
* ``flat``: zero depth, smooth coloured albedo, ``RGB = albedo * cos(theta_l)`` exactly, view independent.
* ``klobe``, ``lafortune``: analytic, see :mod:`btfbench.data.synthetic.analytic` (known parameters in ``BTF.truth``
  in the pinned layouts; ``lobes=k`` chooses k, default 2).

* ``yarn_twill``, ``yarn_plain``, ``yarn_knit``: path traced from 3D yarn geometry with Mitsuba 3 (multiple
  bounces, translucent yarns, an anisotropic fibre highlight; the optional extra ``btfbench[mitsuba]``), the same
  radiometric convention (exposure ``X = 1.4``): :mod:`btfbench.data.synthetic.pathtraced`.

Depth materials store their maps in ``truth`` too (``height`` in texels, ``albedo``, ``specular``,
``shininess``).  Everything is deterministic for a seed and resolution independent (the same seed gives
the same material at every texel count).

Public API
----------
``generate(material, texels, sampling, seed, progress, *, light_sampling, view_sampling, lobes, settings,
measured)`` returns an in-memory :class:`btfbench.data.container.BTF` (up to 128^2); ``measured`` (a
:class:`~btfbench.data.synthetic.measured.MeasuredSettings`) turns the clean rendering into a measured-like
capture (registration error, sensor noise, clipping, 8-bit sRGB JPEG; :mod:`btfbench.data.synthetic.measured`),
seeded by ``seed``.  :func:`generate_to` streams view by view
into :class:`btfbench.data.io.native.NativeWriter` (any size, 256^2 is 5 GB); :func:`prepare` returns the
:class:`SyntheticScene` both use (``render_view(i)`` -> ``RF_v`` ``[L, H, W, 3]``); :func:`heightfield` and
:func:`visible_points` expose the geometry for tests and figures.
"""

from __future__ import annotations

import contextlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, get_sampling, sph_to_vec
from btfbench.data.io.native import NativeWriter, is_native, load_native, save_native
# The path-traced yarn materials (Mitsuba 3, the optional extra btfbench[mitsuba]): no Mitsuba import here.
from btfbench.data.synthetic.pathtraced import PATH_TRACED_MATERIALS, cache_path, path_settings, prepare_pathtraced
from btfbench.data.synthetic.analytic import klobe_luminance, klobe_truth, lafortune_luminance, lafortune_truth
from btfbench.data.synthetic.measured import measure_view, measured_meta
from btfbench.data.synthetic.render import HeightfieldRenderer, RenderSettings, march_step, visible_point_map
from btfbench.data.synthetic.surfaces import DEPTH_MATERIALS, Surface, surface

# tqdm is imported inside the function that shows the progress bar: generating without one loads no tqdm.

__all__ = ["MATERIALS", "DEPTH_MATERIALS", "PATH_TRACED_MATERIALS", "generate", "generate_to", "prepare", "scene_of",
           "SyntheticScene", "heightfield", "visible_points", "RenderSettings", "Surface"]


#: Every material :func:`generate` knows.
MATERIALS = ("corduroy", "knitted_wool", "proposte", "flat", "klobe", "lafortune") + PATH_TRACED_MATERIALS

#: Largest texel count :func:`generate` holds in memory (128^2 x 81 x 81 x 3 float32 = 1.3 GB).
MAX_IN_MEMORY_TEXELS = 128


def heightfield(material: str, texels: int = 64, seed: int = 0) -> Surface:
    """Height (texels), albedo, specular strength and shininess maps of a heightfield material."""
    return surface(material, texels, seed)


def visible_points(material: str, view, texels: int = 64, seed: int = 0) -> np.ndarray:
    """``[N, N, 2]`` visible heightfield point ``(x, y)`` (texel units, unwrapped) of each rectified texel
    for a view: a unit vector ``[3]`` or ``(theta_deg, phi_deg)``.  Identity at theta = 0 and for ``flat``."""
    v = np.asarray(view, dtype=np.float64)
    if v.shape == (2,):
        v = sph_to_vec(v[0], v[1])
    return visible_point_map(surface(material, texels, seed).height, v, step=march_step(RenderSettings(), texels))


def _as_sampling(s: str | Sampling) -> Sampling:
    return get_sampling(s) if isinstance(s, str) else s


@dataclass
class SyntheticScene:
    """A prepared material: light-only work done, :meth:`render_view` gives one reflectance field."""

    material: str
    texels: int
    view_sampling: Sampling
    light_sampling: Sampling
    seed: int
    render_view: Callable[[int], np.ndarray]
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int, int, int, int]:
        n = self.texels
        return (len(self.view_sampling), len(self.light_sampling), n, n, 3)


def prepare(material: str, texels: int = 64, sampling: str | Sampling = "ubo2003", seed: int = 0, *,
            light_sampling: str | Sampling | None = None, view_sampling: str | Sampling | None = None,
            lobes: int = 2, settings=None, spp: int | None = None) -> SyntheticScene:
    """Build a :class:`SyntheticScene`; ``light_sampling``/``view_sampling`` override ``sampling``.  ``settings``:
    a :class:`RenderSettings` (heightfield materials) or a
    :class:`~btfbench.data.synthetic.pathtrace.PathSettings` (path-traced ones); ``spp``: camera paths per texel
    of a path-traced material (default :data:`btfbench.data.synthetic.pathtraced.DEFAULT_SPP`)."""
    if material not in MATERIALS:
        raise ValueError(f"unknown material {material!r}; known: {', '.join(MATERIALS)}")
    texels = int(texels)
    if not 8 <= texels <= 256:
        raise ValueError(f"texels must be in 8..256, got {texels}")
    ls = _as_sampling(light_sampling if light_sampling is not None else sampling)
    vs = _as_sampling(view_sampling if view_sampling is not None else sampling)
    lights, views = ls.vectors, vs.vectors
    meta = {"source": f"btfbench synthetic {material}", "generator": "btfbench.data.synthetic", "material": material,
            "seed": int(seed), "texels": texels}
    if spp is not None and material not in PATH_TRACED_MATERIALS:
        raise ValueError(f"spp applies to the path-traced materials ({', '.join(PATH_TRACED_MATERIALS)}), "
                         f"not {material!r}")
    if material in PATH_TRACED_MATERIALS:
        st = path_settings(spp, settings)
        render, extra = prepare_pathtraced(material, texels, views, lights, int(seed), st)
        meta.update(extra, source=f"btfbench path-traced {material} (Mitsuba {extra['pathtrace']['mitsuba']}, "
                                  f"{extra['pathtrace']['variant']}, {st.spp} spp)")
        return SyntheticScene(material, texels, vs, ls, int(seed), render, {}, meta)
    if material in DEPTH_MATERIALS or material == "flat":
        surf = surface(material, texels, seed)
        truth = {"albedo": surf.albedo.astype(np.float32)}
        if material == "flat":
            albedo = surf.albedo.astype(np.float32)
            cos_l = np.clip(lights[:, 2], 0, None).astype(np.float32)

            def render(i):
                return np.ascontiguousarray(np.broadcast_to(cos_l[:, None, None, None] * albedo[None],
                                                            (len(lights), texels, texels, 3)))
        else:
            st = settings or RenderSettings()
            renderer = HeightfieldRenderer(surf, lights, st)
            truth.update(height=surf.height.astype(np.float32), specular=surf.specular.astype(np.float32),
                         shininess=surf.shininess.astype(np.float32))
            meta["render_settings"] = {k: getattr(st, k) for k in st.__dataclass_fields__}
            meta["depth_texels"] = surf.depth

            def render(i):
                return renderer.render_view(views[i])
    else:
        rng = np.random.default_rng([int(seed), MATERIALS.index(material)])
        meta["lobes"] = int(lobes)
        if material == "klobe":
            truth = klobe_truth(rng, texels, views, k=lobes)

            def render(i):
                y = klobe_luminance(truth["lobes"][i], lights)
                return (y[..., None] * truth["colour"][None]).astype(np.float32)
        else:
            truth = lafortune_truth(rng, texels, k=lobes)

            def render(i):
                y = lafortune_luminance(truth["rho_d"], truth["lobes"], lights, views[i])
                return (y[..., None] * truth["colour"][None]).astype(np.float32)
    return SyntheticScene(material, texels, vs, ls, int(seed), render, truth, meta)


def scene_of(clean: BTF, material: str, texels: int, seed: int, light_sampling: str | Sampling,
             view_sampling: str | Sampling) -> SyntheticScene:
    """The :class:`SyntheticScene` of a clean rendering generated before: ``render_view(i)`` reads view ``i``
    of ``clean`` back (a float32 copy) instead of rendering it, ``meta`` and ``truth`` are the rendering's.

    ``clean`` must be :func:`generate`'s clean output (in memory, or saved and loaded again with
    :func:`btfbench.data.io.load_native`) for the same ``material``, ``texels``, ``seed`` and samplings;
    the render settings and ``lobes`` are the caller's to match (the experiment runner's cache key holds
    them).  Raises ``ValueError`` naming what differs."""
    meta = {k: v for k, v in (clean.meta or {}).items() if k != "path"}  # "path": added by load_native
    wanted = {"material": material, "texels": int(texels), "seed": int(seed)}
    found = {k: meta.get(k) for k in wanted}
    if found != wanted or meta.get("generator") != "btfbench.data.synthetic" or "measured" in meta:
        raise ValueError(f"{clean.name}: not the clean synthetic rendering of {wanted} (its meta: {found}"
                         f"{', measured' if 'measured' in meta else ''})")
    ls, vs = _as_sampling(light_sampling), _as_sampling(view_sampling)
    for what, mine, theirs in (("light", ls, clean.light_sampling), ("view", vs, clean.view_sampling)):
        if mine.vectors.shape != theirs.vectors.shape or not np.array_equal(mine.vectors, theirs.vectors):
            raise ValueError(f"{clean.name}: its {what} sampling is not {mine.name!r}")
    if tuple(clean.data.shape) != (len(vs), len(ls), int(texels), int(texels), 3):
        raise ValueError(f"{clean.name}: shape {tuple(clean.data.shape)} is not that of {wanted}")

    def render(i):
        return np.array(clean.data[i], dtype=np.float32)

    return SyntheticScene(material, int(texels), vs, ls, int(seed), render, dict(clean.truth or {}), meta)


def _progress(it, total, enabled, desc):
    if not enabled:
        return it
    from tqdm import tqdm

    return tqdm(it, total=total, desc=desc, unit="view", disable=None)


def generate(material: str, texels: int = 64, sampling: str | Sampling = "ubo2003", seed: int = 0,
             progress: bool = False, *, light_sampling: str | Sampling | None = None,
             view_sampling: str | Sampling | None = None, lobes: int = 2,
             settings=None, measured=None, clean: BTF | None = None, spp: int | None = None,
             cache: bool = True) -> BTF:
    """Render a synthetic material into an in-memory BTF ``[V, L, N, N, 3]`` float32 (N <= 128).

    ``sampling``: ``"ubo2003"`` (81 x 81), ``"ubo2014"`` (151 x 151) or a :class:`Sampling` for both
    directions; ``light_sampling``/``view_sampling`` override one of them.  Known parameters go to
    ``BTF.truth``.  ``measured``: a :class:`~btfbench.data.synthetic.measured.MeasuredSettings` (or None, the
    clean rendering) applied view by view (:func:`btfbench.data.synthetic.measured.measure_view`, seeded by
    ``seed``); the name gets ``-measured``.  ``clean``: the clean rendering of this very material, generated
    before (e.g. read back from a cache): its reflectance fields are captured instead of rendered again
    (:func:`scene_of`; the same values, meta and truth as a rendering).  Use :func:`generate_to` for larger
    textures.  ``spp``: camera paths per texel of a path-traced material; its clean rendering is cached by its
    provenance unless ``cache=False`` (:mod:`btfbench.data.synthetic.pathtraced`).
    """
    if int(texels) > MAX_IN_MEMORY_TEXELS:
        raise ValueError(f"texels={texels} > {MAX_IN_MEMORY_TEXELS} does not fit in memory here; "
                         "use btfbench.data.synthetic.generate_to(path, ...) to stream it to disk")
    if material in PATH_TRACED_MATERIALS and clean is None and cache:
        clean = _cached_pathtraced(material, texels, sampling, seed, progress, light_sampling, view_sampling,
                                   settings, spp)
    if clean is not None:
        scene = scene_of(clean, material, texels, seed, light_sampling if light_sampling is not None else sampling,
                         view_sampling if view_sampling is not None else sampling)
    else:
        scene = prepare(material, texels, sampling, seed, light_sampling=light_sampling,
                        view_sampling=view_sampling, lobes=lobes, settings=settings, spp=spp)
    data = np.empty(scene.shape, dtype=np.float32)
    capture = _Capture(measured, seed)
    with contextlib.closing(_captured_views(scene, capture, progress, material)) as views:
        for i, rf in enumerate(views):
            data[i] = rf
    return BTF(data=data, view_sampling=scene.view_sampling, light_sampling=scene.light_sampling,
               name=capture.name(material), meta=capture.meta(scene.meta, data.size),
               truth=capture.truth(scene.truth))


def _cached_pathtraced(material, texels, sampling, seed, progress, light_sampling, view_sampling, settings,
                       spp) -> BTF:
    """The clean rendering of a path-traced material from the cache of
    :func:`btfbench.data.synthetic.pathtraced.cache_path` (rendered and stored there when missing; a cache that
    cannot be written is skipped)."""
    st = path_settings(spp, settings)
    ls = _as_sampling(light_sampling if light_sampling is not None else sampling)
    vs = _as_sampling(view_sampling if view_sampling is not None else sampling)
    path = cache_path(material, texels, ls, vs, seed, st)
    if path is not None and is_native(path):
        btf = load_native(path, mmap=False, verify=True)
        btf.meta.pop("path", None)
        return btf
    btf = generate(material, texels, sampling, seed, progress, light_sampling=light_sampling,
                   view_sampling=view_sampling, settings=st, cache=False)
    if path is not None:
        try:
            save_native(btf, path, overwrite=True)
        except OSError:
            pass
    return btf


#: Views rendered (and captured) side by side by :func:`generate` and :func:`generate_to`: the renderer's
#: einsum / exp / log and the capture's noise and JPEG release the GIL.
RENDER_THREADS = 2


def _captured_views(scene, capture, progress: bool, desc: str):
    """Each view's captured reflectance field ``[L, N, N, 3]``, in view order, with up to
    :data:`RENDER_THREADS` views rendered and captured at once (at most that many views ahead in memory).  The
    values do not depend on the threads: a view is rendered from the scene alone and captured from its own
    seeded stream (:func:`btfbench.data.synthetic.measured.measure_view`); its capture info is recorded in view
    order."""
    n = scene.shape[0]

    def one(i):
        return capture.process(scene.render_view(i), i)

    views = iter(_progress(range(n), n, progress, desc))
    threads = max(1, min(RENDER_THREADS, n))
    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="btfbench-render")
    try:
        pending = [pool.submit(one, i) for i in range(threads)]
        for i in views:
            rf, info = pending.pop(0).result()
            if i + threads < n:
                pending.append(pool.submit(one, i + threads))
            capture.record(info)
            yield rf
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # on an error or Ctrl-C: no render left running


class _Capture:
    """Per-view measured-like capture (or the identity for a clean one) and what it adds to meta and truth."""

    def __init__(self, measured, seed: int):
        self.settings = measured
        self.seed = int(seed)
        self.shifts: list[np.ndarray] = []
        self.clipped = 0

    def process(self, rf: np.ndarray, view: int):
        """``(captured rf, info)`` of view ``view`` (thread-safe: reads only the settings and the seed)."""
        if self.settings is None:
            return rf, None
        return measure_view(rf, view, self.settings, self.seed)

    def record(self, info) -> None:
        """Add one view's capture info (call in view order)."""
        if info is not None:
            self.shifts.append(info["shift_px"])
            self.clipped += info["clipped"]

    def name(self, material: str) -> str:
        return material if self.settings is None else f"{material}-measured"

    def meta(self, meta: dict, values: int) -> dict:
        if self.settings is None:
            return meta
        return dict(meta, measured=measured_meta(self.settings, self.seed, self.clipped, values),
                    source=meta["source"] + " (measured-like capture)")

    def truth(self, truth: dict) -> dict:
        if self.settings is None:
            return truth
        return dict(truth, registration_shift_px=np.asarray(self.shifts, np.float32))


def generate_to(path, material: str, texels: int = 64, sampling: str | Sampling = "ubo2003", seed: int = 0,
                progress: bool = False, *, light_sampling: str | Sampling | None = None,
                view_sampling: str | Sampling | None = None, lobes: int = 2,
                settings=None, dtype: str = "float32",
                overwrite: bool = False, measured=None, spp: int | None = None) -> Path:
    """Render straight into a native BTF folder at ``path``, one reflectance field at a time (atomic,
    never holds more than one view in RAM; 256^2 x 81 x 81 is 5 GB on disk in float32).  ``measured``: as in
    :func:`generate` (the same values: each view's capture draws from its own seeded stream)."""
    scene = prepare(material, texels, sampling, seed, light_sampling=light_sampling,
                    view_sampling=view_sampling, lobes=lobes, settings=settings, spp=spp)
    capture = _Capture(measured, seed)
    with NativeWriter(path, scene.shape, scene.view_sampling, scene.light_sampling, capture.name(material),
                      dtype=dtype, source=capture.meta(scene.meta, 0).get("source", ""), meta=scene.meta,
                      truth=scene.truth, overwrite=overwrite) as w:
        with contextlib.closing(_captured_views(scene, capture, progress, material)) as views:
            for i, rf in enumerate(views):
                w.write_view(i, rf)  # in order: hashed on the way, written past the page cache
        # The writer reads meta and truth when it closes: the capture's shifts and clipped count are known now.
        w.meta = capture.meta(scene.meta, int(np.prod(scene.shape)))
        w.truth = capture.truth(scene.truth)
    return Path(path)
