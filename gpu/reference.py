"""CPU reference renderer: the same equation as ``gpu/shaders/btf.frag.glsl``, written again in numpy.

It shares no interpolation or shading code with the shader: view (and, for pca/raw, light) neighbours come
from :func:`btfbench.data.directions.nearest4` evaluated exactly for each pixel's direction (the shader reads them from
cube maps of finite resolution, so the two agree up to that resolution), and each model's luminance is
evaluated directly from its pinned parameter layout (the :class:`btfbench.data.fit.Fit` arrays the model
declares in ``param_shapes`` / ``shared_shapes``, described in each ``models/<id>.py`` docstring), not from the
packed textures.  The numpy evaluators here are per model by design, like the GLSL hooks: an independent
second implementation for the parity tests (a model without one raises a clear ``ValueError``).

Equation (Meseth et al. 2003, eq. 3), per pixel with tangent-frame view v and lights l:

    L_o = sum_{v' in N(v)} w_v'(v) colour_v'(x) sum_l Y_v'(x, l) L_i(l) [l_z > 0]

(RGB models: RGB_v' instead of colour * Y.)  The BTF values already contain the cosine foreshortening of the
light, so (n . l) only cuts lights below the horizon -- the same choice as the shader, see its header.
Lobe powers use :func:`safe_pow`, the same bounded log-domain power as ``gpu/shaders/lobe.glsl``.

The surface attributes per pixel come from a G-buffer: :meth:`btfbench.gpu.renderer.GLRenderer.gbuffer` (exactly the
GL coverage, used by the parity tests) or :func:`raycast_gbuffer` (analytic plane / sphere / torus in numpy,
no GL at all; used by ``btfbench render --device cpu``).
"""

from __future__ import annotations

import numpy as np

from btfbench.data.directions import nearest4

from btfbench.gpu.cubemap import cube_lookup, interpolation_cubemaps
from btfbench.gpu.packing import render_model
from btfbench.gpu.storage import stored_fit
from btfbench.gpu.scene import (TORUS_RADII, Camera, Light, image_size, sphere_position, tiling_pair,
                                torus_position)
from btfbench.data.lightsets import light_sampling_of
from btfbench.models.ptm_spec import ptm_terms
from btfbench.models.registry import model_of

# jax is imported inside the function that evaluates a plugin model: the numpy ray caster and shading load no jax.

__all__ = ["LOBE_MAX_LOG", "FILTERS", "safe_pow", "raycast_gbuffer", "shade", "render_cpu", "texel_coordinates",
           "bilinear_stencil", "texel_stencil"]

LOBE_MAX_LOG = 11.0  # must equal LOBE_MAX_LOG in gpu/shaders/lobe.glsl


def safe_pow(d, n):
    """``max(d, 0) ** n`` as ``exp(min(n log d, 11))`` for d > 0, else 0: finite for any stored d, n."""
    d = np.asarray(d, np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        e = np.minimum(n * np.log(np.where(d > 0, d, 1.0)), LOBE_MAX_LOG)
        return np.where(d > 0, np.exp(e), 0.0)


# --- G-buffers without GL ------------------------------------------------------------------------------

def raycast_gbuffer(scene: str, camera: Camera, size) -> dict:
    """Analytic G-buffer ``{mask, position, normal, tangent, uv, orthographic}`` (as GLRenderer.gbuffer).

    ``plane``: rectified sample, pixel centres map to uv.  ``sphere``: ray-sphere intersection.  ``torus``:
    sphere tracing of the torus distance function (radii :data:`btfbench.gpu.scene.TORUS_RADII`).
    """
    w, h = image_size(size)
    if scene == "plane":
        u, v = np.meshgrid((np.arange(w) + 0.5) / w, (np.arange(h) + 0.5) / h)
        pos = np.stack([u - 0.5, 0.5 - v, np.zeros_like(u)], -1)
        return {"mask": np.ones((h, w), bool), "position": pos, "normal": np.broadcast_to([0.0, 0, 1], pos.shape),
                "tangent": np.broadcast_to([1.0, 0, 0], pos.shape), "uv": np.stack([u, v], -1), "orthographic": True}
    origin, d = camera.rays(w, h)
    if scene == "sphere":
        b = d @ origin
        disc = b * b - (origin @ origin - 1.0)
        mask = disc >= 0
        t = -b - np.sqrt(np.maximum(disc, 0))
        p = origin + t[..., None] * d
        uu = (np.arctan2(p[..., 1], p[..., 0]) / (2 * np.pi) + 0.5) % 1.0
        vv = np.arccos(np.clip(p[..., 2], -1, 1)) / np.pi
        _, normal, tangent = sphere_position(uu, vv)
    elif scene == "torus":
        big, small = TORUS_RADII
        t = np.zeros(d.shape[:-1])
        for _ in range(256):
            p = origin + t[..., None] * d
            dist = np.hypot(np.hypot(p[..., 0], p[..., 1]) - big, p[..., 2]) - small
            t = np.minimum(t + dist, 1e3)
        p = origin + t[..., None] * d
        dist = np.hypot(np.hypot(p[..., 0], p[..., 1]) - big, p[..., 2]) - small
        mask = np.abs(dist) < 1e-5
        a = np.arctan2(p[..., 1], p[..., 0])
        radial = np.hypot(p[..., 0], p[..., 1]) - big
        b = np.arctan2(p[..., 2], radial)
        uu, vv = (a / (2 * np.pi) + 0.5) % 1.0, (0.5 - b / (2 * np.pi)) % 1.0
        _, normal, tangent = torus_position(uu, vv)
    else:
        raise ValueError(f"unknown scene {scene!r} for the CPU renderer; known: plane, sphere, torus")
    return {"mask": mask, "position": p, "normal": normal, "tangent": tangent,
            "uv": np.stack([uu, vv], -1), "orthographic": False}


# --- shading ---------------------------------------------------------------------------------------------

def texel_coordinates(uv, tiling: float, texels: tuple[int, int], index=None):
    """``(row, column)`` ``[P]`` of the sample texel at surface ``uv`` ``[P, 2]`` (texel-centred, wrapping).

    Computed in float32 like the shader, so boundary pixels pick the same texel.  With an index texture
    ``[H', W', 2]`` the uv first selects an index texel whose (row, column) is returned.  ``tiling``: one
    number or ``(along u, along v)``.
    """
    f = np.asarray(uv, np.float32) * np.asarray(tiling_pair(tiling), np.float32)
    f = f - np.floor(f)
    size = texels if index is None else np.asarray(index).shape[:2]
    col = np.minimum(np.floor(f[:, 0] * np.float32(size[1])).astype(np.int64), size[1] - 1)
    row = np.minimum(np.floor(f[:, 1] * np.float32(size[0])).astype(np.int64), size[0] - 1)
    if index is None:
        return row, col
    idx = np.asarray(index)[row, col]
    return idx[:, 0].astype(np.int64), idx[:, 1].astype(np.int64)


#: Texel filters of :func:`texel_stencil`, :func:`shade` and the shader (``TEXEL_FILTER`` 0 / 1).
FILTERS = ("nearest", "bilinear")


def _bilinear_axis(f, n: int):
    """Lower texel, upper texel (wrapping) and the upper weight along one axis of ``n`` texels, for ``f`` in
    [0, 1) (float32, the shader's arithmetic: texel i's centre is at (i + 0.5) / n)."""
    x = f * np.float32(n) - np.float32(0.5)
    x0 = np.floor(x)
    frac = (x - x0).astype(np.float32)
    lo = np.mod(x0.astype(np.int64), n)
    return lo, np.mod(lo + 1, n), frac


def bilinear_stencil(uv, tiling: float, texels: tuple[int, int], index=None):
    """The 4 texels around surface ``uv`` and their bilinear weights, wrapping at the sample's edges.

    ``uv`` ``[P, 2]`` (u -> column, v -> row, untiled; any real values), ``tiling``: repetitions of the sample
    over the unit uv square, one number or ``(along u, along v)``, ``texels``: ``(H, W)`` of the sample.
    Returns ``(rows, cols, weights)``, each ``[P, 4]``: rows/cols int64 sample texels in the order (r0, c0), (r0, c1), (r1, c0), (r1, c1) and float32
    weights ``(1-fx)(1-fy), fx(1-fy), (1-fx)fy, fx fy`` (non-negative, summing to 1), where texel i's centre
    sits at tiled coordinate (i + 0.5) / n, so a pixel at a texel centre has weight 1 on that texel alone.
    Computed in float32 like the shader's ``texel_taps`` (``gpu/shaders/frame.glsl``).

    With an index texture ``index`` ``[H', W', 2]`` (int (row, column) into the sample, from texture synthesis)
    the stencil is taken over the index texels (wrapping at ``(H', W')``) and each tap returns the sample texel
    its index texel stores: the blend is over the 4 nearest texels of the synthesised texture.

    A renderer blends the model's OUTPUT (radiance) at the 4 texels with these weights, never its parameters,
    so the filtering is valid for non-linear models.
    """
    f = np.asarray(uv, np.float32).reshape(-1, 2) * np.asarray(tiling_pair(tiling), np.float32)
    f = f - np.floor(f)
    size = texels if index is None else np.asarray(index).shape[:2]
    c0, c1, fx = _bilinear_axis(f[:, 0], int(size[1]))
    r0, r1, fy = _bilinear_axis(f[:, 1], int(size[0]))
    rows = np.stack([r0, r0, r1, r1], -1)
    cols = np.stack([c0, c1, c0, c1], -1)
    gx, gy = np.float32(1) - fx, np.float32(1) - fy
    weights = np.stack([gx * gy, fx * gy, gx * fy, fx * fy], -1).astype(np.float32)
    if index is None:
        return rows, cols, weights
    idx = np.asarray(index)[rows, cols]                                  # [P, 4, 2]
    return idx[..., 0].astype(np.int64), idx[..., 1].astype(np.int64), weights


def texel_stencil(uv, tiling: float, texels: tuple[int, int], index=None, filter: str = "bilinear"):
    """``(rows, cols, weights)`` ``[P, K]`` of the texel filter ``filter``: ``"bilinear"`` (K = 4,
    :func:`bilinear_stencil`) or ``"nearest"`` (K = 1, :func:`texel_coordinates`, weight 1).  The blend of a
    per-texel quantity ``q [H, W, ...]`` is ``sum_k weights[:, k, None] * q[rows[:, k], cols[:, k]]``."""
    if filter == "bilinear":
        return bilinear_stencil(uv, tiling, texels, index)
    if filter == "nearest":
        row, col = texel_coordinates(np.asarray(uv).reshape(-1, 2), tiling, texels, index)
        return row[:, None], col[:, None], np.ones((len(row), 1), np.float32)
    raise ValueError(f"unknown texel filter {filter!r}; known: {', '.join(FILTERS)}")


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _luminance_klobe(p, ids, row, col, l, v, fit, cube):
    lobes = p["lobes"][ids, row[:, None], col[:, None]]                  # [P, 4, k, 4]
    d = np.einsum("pvkc,plc->pvlk", lobes[..., :3], l)
    return safe_pow(d, lobes[:, :, None, :, 3]).sum(-1)                  # [P, 4, nl]


def _luminance_ptm(p, ids, row, col, l, v, fit, cube):
    a = p["coeffs"][ids, row[:, None], col[:, None]]                     # [P, 4, T]
    terms = np.stack(ptm_terms(l[..., 0], l[..., 1], model_of(fit).order), -1)   # [P, nl, T]
    return np.einsum("pvc,plc->pvl", a, terms)


def _luminance_lafortune(p, ids, row, col, l, v, fit, cube):
    lobes = p["lobes"][row, col]                                         # [P, k, 5]
    rho_d = p["rho_d"][row, col, 0]                                      # [P]
    d = np.einsum("pkc,plc,pc->plk", lobes[..., 1:4], l, v)
    y = rho_d[:, None] + (lobes[:, None, :, 0] * safe_pow(d, lobes[:, None, :, 4])).sum(-1)
    if model_of(fit).cosine:
        y = y * np.maximum(l[..., 2], 0.0)                               # the light's cosine (lz, tangent frame)
    return y[:, None, :]                                                 # [P, 1, nl]


def _luminance_neural(p, ids, row, col, l, v, fit, cube):
    """models/neural.py: ReLU MLP over (latent, l, v), written out in numpy (float64).  ``[P, 1, nl]``."""
    latent = p["latent"][row, col]                                       # [P, c]
    n_pix, n_l = l.shape[:2]
    x = np.concatenate([np.broadcast_to(latent[:, None], (n_pix, n_l, latent.shape[-1])), l,
                        np.broadcast_to(v[:, None], (n_pix, n_l, 3))], axis=-1)
    k = 0
    while f"w{k}" in p:
        x = np.maximum(x @ p[f"w{k}"] + p[f"b{k}"], 0.0)
        k += 1
    return (x @ p["w_out"] + p["b_out"][0])[:, None, :]


def _neighbours(sampling, vectors, cube_resolution):
    """Exact 4-nearest ids/weights, or (``cube_resolution`` given) those a cube map of that size stores."""
    if cube_resolution is None:
        return nearest4(sampling, vectors)
    return cube_lookup(interpolation_cubemaps(sampling, cube_resolution), vectors)


def _light_neighbours(fit, l, cube_resolution):
    lid, lw = _neighbours(light_sampling_of(fit), l.reshape(-1, 3), cube_resolution)
    return lid.reshape(l.shape[:-1] + (4,)), lw.reshape(l.shape[:-1] + (4,))   # [P, nl, 4]


def _luminance_pca(p, ids, row, col, l, v, fit, cube):
    weights = p["weights"][ids, row[:, None], col[:, None]]              # [P, 4, c]
    lid, lw = _light_neighbours(fit, l, cube)
    basis_t = p["basis"].transpose(0, 2, 1)                              # [V, L, c]
    f, j = ids[:, :, None, None], lid[:, None]                           # [P,4,1,1], [P,1,nl,4]
    value = p["mean"][f, j] + np.einsum("pvc,pvlqc->pvlq", weights, basis_t[f, j])
    return (value * lw[:, None]).sum(-1)                                 # [P, 4, nl]


def _rgb_raw(p, ids, row, col, l, v, fit, cube):
    lid, lw = _light_neighbours(fit, l, cube)
    f, j = ids[:, :, None, None], lid[:, None]
    r, c = row[:, None, None, None], col[:, None, None, None]
    sel = p["rgb"][f, r, c, j]                                           # [P, 4, nl, 4, 3]
    return (sel * lw[:, None, :, :, None]).sum(-2)                       # [P, 4, nl, 3]


def _luminance_model(p, ids, row, col, l, v, fit, cube):
    """Any other registered luminance model without shared arrays (a plugin has no numpy twin here): its own
    jax ``evaluate``, vmapped over pixels, neighbouring fields and lights.  ``[P, K, nl]``."""
    import jax
    import jax.numpy as jnp

    model = render_model(fit)
    if fit.shared or model.rgb_native:
        raise ValueError(f"the CPU reference has no evaluator for model {fit.model_id!r} (shared arrays or RGB "
                         f"output); render it with --device gl")
    n_pix, k = ids.shape
    n_l = l.shape[1]
    if fit.per_view:
        texel = {name: a[ids, row[:, None], col[:, None]] for name, a in p.items()}         # [P, K, *s]
    else:
        texel = {name: np.broadcast_to(a[row, col][:, None], (n_pix, k) + a.shape[2:]) for name, a in p.items()}
    flat = {name: jnp.asarray(np.repeat(a.reshape((n_pix * k, 1) + a.shape[2:]), n_l, axis=1)
                              .reshape((n_pix * k * n_l,) + a.shape[2:]), jnp.float32) for name, a in texel.items()}
    lights = jnp.asarray(np.broadcast_to(l[:, None], (n_pix, k, n_l, 3)).reshape(-1, 3), jnp.float32)
    views = jnp.asarray(np.broadcast_to(v[:, None, None], (n_pix, k, n_l, 3)).reshape(-1, 3), jnp.float32)
    y = jax.vmap(model.evaluate)(flat, lights, views)
    return np.asarray(y, np.float64).reshape(n_pix, k, n_l)


_EVALUATE = {"klobe": _luminance_klobe, "ptm": _luminance_ptm, "lafortune": _luminance_lafortune,
             "pca": _luminance_pca, "raw": _rgb_raw, "neural": _luminance_neural}


def shade(fit, gbuffer: dict, camera: Camera, lights: list[Light], tiling: float = 1.0, dtype: str = "f32",
          index=None, cube_resolution: int | None = None, filter: str = "bilinear") -> np.ndarray:
    """Linear RGB ``[S, S, 3]`` float32 of ``fit`` on a G-buffer (0 outside ``gbuffer["mask"]``).

    ``filter``: ``"bilinear"`` evaluates the model at the 4 texels of :func:`bilinear_stencil` and blends the
    resulting radiance (not the parameters) with its weights; ``"nearest"`` evaluates the one texel of
    :func:`texel_coordinates`.  The shader does the same (``TEXEL_FILTER``).

    ``cube_resolution``: None evaluates the exact 4-nearest weights (:func:`btfbench.data.directions.nearest4`) per
    pixel; an int instead reads them from the cube-map tables of that size the shader samples
    (:func:`btfbench.gpu.cubemap.cube_lookup`, a CPU model of the NEAREST sampler), which isolates the shader's
    arithmetic from the cube-map discretisation in parity tests.

    ``dtype``: the storage precision (``f32`` | ``f16`` | ``u8``): the fit is first turned into what the
    shader's textures hold (:func:`btfbench.gpu.storage.stored_fit`: rounded to half, or dequantised from its
    8-bit codes exactly as the shader does); arithmetic is float64.
    """
    model = render_model(fit)
    evaluate = _EVALUATE.get(fit.model_id, _luminance_model)
    mask = gbuffer["mask"]
    out = np.zeros(mask.shape + (3,), np.float32)
    if not mask.any():
        return out
    stored = stored_fit(fit, dtype)                                     # what the shader's textures hold
    p = {k: np.asarray(a, np.float64) for k, a in stored.params.items() if k != "light_dirs"}
    pos = np.asarray(gbuffer["position"], np.float64)[mask]
    n = _unit(np.asarray(gbuffer["normal"], np.float64)[mask])
    t = np.asarray(gbuffer["tangent"], np.float64)[mask]
    t = _unit(t - n * np.sum(n * t, -1, keepdims=True))
    tbn = np.stack([t, np.cross(n, t), n], axis=1)                       # rows T, B, N: world -> tangent
    if gbuffer.get("orthographic"):
        v_world = np.broadcast_to(camera.direction, pos.shape)
    else:
        v_world = _unit(camera.eye - pos)
    v = np.einsum("pij,pj->pi", tbn, v_world)
    v[:, 2] = np.maximum(v[:, 2], 0.0)                                   # fold beyond the horizon
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    v = np.where(norm > 1e-8, v / np.maximum(norm, 1e-300), [0.0, 0.0, 1.0])

    l_list, e_list = [], []
    for light in lights:
        xyzw, rgb = light.packed()
        if xyzw[3] > 0.5:
            to_light = xyzw[:3] - pos
            falloff = 1.0 / np.maximum(np.sum(to_light ** 2, -1), 1e-12)
        else:
            to_light = np.broadcast_to(xyzw[:3], pos.shape)
            falloff = np.ones(len(pos))
        l = np.einsum("pij,pj->pi", tbn, _unit(to_light))
        active = l[:, 2] > 0                                             # n . l <= 0: no contribution
        l_list.append(l)
        e_list.append(rgb[None, :] * (falloff * active)[:, None])
    l = np.stack(l_list, axis=1)                                         # [P, nl, 3]
    e = np.stack(e_list, axis=1)                                         # [P, nl, 3]

    h, w = fit.texel_shape
    rows, cols, taps = texel_stencil(np.asarray(gbuffer["uv"])[mask], tiling, (h, w), index, filter)   # [P, K]
    if fit.per_view:
        ids, wv = _neighbours(fit.view_sampling, v, cube_resolution)                       # [P, 4]
    else:
        ids, wv = np.zeros((len(pos), 1), np.int64), np.ones((len(pos), 1))
    colour = None if model.rgb_native else np.asarray(stored.colour, np.float64)
    radiance = np.zeros((len(pos), 3))
    for k in range(rows.shape[1]):                                       # the model's radiance per texel tap
        row, col = rows[:, k], cols[:, k]
        value = evaluate(p, ids, row, col, l, v, fit, cube_resolution)
        if model.rgb_native:
            field = np.einsum("pvlc,plc->pvc", value, e)
        else:
            c = colour[ids, row[:, None], col[:, None]] if colour.ndim == 4 else colour[row, col][:, None]
            field = np.einsum("pvl,plc->pvc", value, e) * c
        radiance += taps[:, k, None].astype(np.float64) * np.einsum("pv,pvc->pc", wv, field)
    out[mask] = radiance
    return out


def render_cpu(fit, scene: str, camera: Camera, lights: list[Light], size=512, tiling: float = 1.0,
               dtype: str = "f32", index=None, gbuffer: dict | None = None, cube_resolution: int | None = None,
               filter: str = "bilinear"):
    """``(rgb [S, S, 3] float32, mask [S, S] bool)`` without GL (analytic G-buffer unless one is given;
    ``filter`` as in :func:`shade`)."""
    gb = gbuffer if gbuffer is not None else raycast_gbuffer(scene, camera, size)
    return shade(fit, gb, camera, lights, tiling, dtype, index, cube_resolution, filter), gb["mask"]
