"""The heightfield generator evaluated per point: each sample at its own view and light direction.

:class:`btfbench.data.synthetic.render.HeightfieldRenderer` renders a whole reflectance field at once: one view
for every texel and a fixed light set, with the light-only work (cast-shadow maps, diffuse maps) done on the
heightfield grid.  A rendered frame of a curved surface needs the material at a different (view, light) pair
for every pixel.  :class:`PointwiseRenderer` evaluates the same rendering model (module docstring of
:mod:`btfbench.data.synthetic`) for arrays of points, each with its own tangent-frame directions:

* masking / parallax: the visible point ``q`` of each sample is found by marching its own camera ray
  (:func:`visible_points_at`, the arithmetic of :func:`~btfbench.data.synthetic.render.visible_point_map`
  per point: for one common view both give the same points);
* cast shadows: each of the ``J`` directions of the sample's finite light source is marched from the 4
  heightfield grid points around ``q`` (:func:`visibility_at`, the test of
  :func:`~btfbench.data.synthetic.render.light_visibility` from arbitrary points) and the results are blended
  bilinearly at ``q``, as the generator looks up its shadow maps; so the direct diffuse ``rho E_l`` and the
  Blinn-Phong highlight are the generator's at the sample's own light;
* the two terms that are spatial blurs of the whole lit tile (the subsurface share ``s (G_0.8 * D - D)`` and
  the one-bounce interreflection) cannot be evaluated per point without rendering the tile per sample; they
  are low-pass in the light by construction (section 4.1 of the paper, the reason the generator has them),
  and are taken from the generator's own maps at ``base_lights`` (default: the 81 UBO2003 lights)
  interpolated with the 4-nearest weights of :func:`btfbench.data.directions.nearest4` in the light.
  :meth:`PointwiseRenderer.exact_light` adds a light to that set, so samples that share one light (a plane
  under a directional light) get these terms exactly too.

Frames: tangent space (z = normal), directions unit vectors pointing away from the surface.  Positions are
in texel units on the reference plane: texel ``(row, col)`` is the point ``(x, y) = (col, row)``.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.ndimage import map_coordinates

from btfbench.data.directions import Sampling, get_sampling, nearest4
from btfbench.data.synthetic.render import (HeightfieldRenderer, RenderSettings, _bilinear, _corners, _lookup,
                                            _normals, march_step)
from btfbench.data.synthetic.surfaces import Surface

__all__ = ["visible_points_at", "visibility_at", "disk_directions_at", "PointwiseRenderer", "THREADS"]


def _unit_rows(d) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


#: Steepest camera ray marched, tan(89 deg): a view closer to the horizon (the silhouette pixels of a curved
#: surface) descends at least ``step / _TAN_MAX`` per step, so its march ends; the generator's views never come
#: near it (its samplings end at 75 degrees).
_TAN_MAX = float(np.tan(np.deg2rad(89.0)))


def _heights(height: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The bilinear, periodic heightfield at ``x, y`` ``[P]`` in the marches (scipy's ``map_coordinates``, 1.8x
    the speed of the generator's lookup; the same values to 1e-14 texels)."""
    return map_coordinates(height, [y, x], order=1, mode="grid-wrap", prefilter=False)


def visible_points_at(height: np.ndarray, x: np.ndarray, y: np.ndarray, views: np.ndarray,
                      step: float = 0.35) -> np.ndarray:
    """Visible heightfield point ``[P, 2]`` ``(x, y)`` of reference-plane points ``x, y`` ``[P]`` (texel units)
    seen along unit ``views`` ``[P, 3]`` (one per point).

    The ray from ``(x, y, h_max)`` along ``-view`` is marched as in
    :func:`btfbench.data.synthetic.render.visible_point_map` (descent ``ds = min(step / tan theta, depth / 4)``
    per step, at least ``step / tan 89 deg``; secant refinement of the first sample below the surface); with every
    view equal and texel-centre points both give the same points (to 1e-9 texels: the marches' lookups use
    :func:`_heights`).  Not wrapped (lookups wrap).
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    v = _unit_rows(np.broadcast_to(views, (len(x), 3)))
    hmax, depth = float(height.max()), float(height.max() - height.min())
    out = np.stack([x, y], axis=-1)
    rho = np.hypot(v[:, 0], v[:, 1])
    moving = np.flatnonzero(rho >= 1e-9) if depth > 0 else np.zeros(0, np.int64)
    if moving.size == 0:
        return out
    xm, ym, vm, rm = x[moving], y[moving], v[moving], rho[moving]
    tan_t = rm / np.maximum(vm[:, 2], 1e-6)
    dx, dy = -vm[:, 0] / rm, -vm[:, 1] / rm
    ds = np.maximum(np.minimum(step / tan_t, depth / 4), step / _TAN_MAX)
    n_steps = np.ceil(depth / ds).astype(np.int64) + 1
    s_hit = np.full(len(moving), depth)
    start = hmax - _bilinear(height, xm, ym)           # ray height minus surface at s = 0 (>= 0)
    prev_gap = start.copy()
    live = np.arange(len(moving))                      # points not yet below the surface, within their steps
    for k in range(1, int(n_steps.max()) + 1):
        live = live[n_steps[live] >= k]
        if live.size == 0:
            break
        s = np.minimum(k * ds[live], depth)
        gap = (hmax - s) - _heights(height, xm[live] + s * tan_t[live] * dx[live],
                                    ym[live] + s * tan_t[live] * dy[live])
        new = gap <= 0
        if new.any():
            hit = live[new]
            frac = prev_gap[hit] / np.maximum(prev_gap[hit] - gap[new], 1e-12)
            s_hit[hit] = s[new] - ds[hit] + frac * ds[hit]
        prev_gap[live] = gap
        live = live[~new]
    s_hit = np.where(start <= 0, 0.0, np.clip(s_hit, 0.0, depth))
    out[moving, 0] = xm + s_hit * tan_t * dx
    out[moving, 1] = ym + s_hit * tan_t * dy
    return out


def visibility_at(height: np.ndarray, x: np.ndarray, y: np.ndarray, directions: np.ndarray, step: float = 0.35,
                  eps: float = 0.05) -> np.ndarray:
    """``[P]`` float32: 1 where the heightfield point above ``(x, y)`` ``[P]`` sees unit direction ``[P, 3]``.

    The cast-shadow test of :func:`btfbench.data.synthetic.render.light_visibility` from arbitrary points: the ray
    from ``(x, y, h(x, y))`` (bilinear, periodic) towards the direction, in steps of ``step`` texels along the
    tangent plane until it rises above the highest point of the tile, is shadowed when a sample of the
    heightfield lies above it by more than ``eps`` texels.  Directions at or below the horizon see nothing.
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    d = _unit_rows(np.broadcast_to(directions, (len(x), 3)))
    hmax, hmin = float(height.max()), float(height.min())
    out = (d[:, 2] > 0).astype(np.float32)
    rho = np.hypot(d[:, 0], d[:, 1])
    live = np.flatnonzero((d[:, 2] > 0) & (rho >= 1e-9))
    if live.size == 0 or hmax <= hmin:
        return out
    rise = d[live, 2] / rho[live]
    dx, dy = d[live, 0] / rho[live], d[live, 1] / rho[live]
    xs, ys = x[live], y[live]
    z0 = _bilinear(height, xs, ys)
    alive = np.ones(live.size, bool)
    # Every ray is marched until it is shadowed or above the top of the tile (which also ends the generator's
    # n_steps = ceil((hmax - hmin) / rise / step) + 1 steps); the arrays are compacted only when a quarter of
    # them is done, so most steps gather nothing.
    for k in range(1, 1 << 30):
        t = k * step
        ray_z = z0 + t * rise
        alive &= ray_z < hmax
        n_alive = int(np.count_nonzero(alive))
        if n_alive == 0:
            break
        if n_alive < 0.75 * alive.size:
            live, rise, dx, dy, xs, ys, z0, ray_z = (a[alive] for a in (live, rise, dx, dy, xs, ys, z0, ray_z))
            alive = np.ones(live.size, bool)
        hs = _heights(height, xs + t * dx, ys + t * dy)
        shadowed = alive & (hs > ray_z + eps)
        if shadowed.any():
            out[live[shadowed]] = 0.0
            alive &= ~shadowed
    return out


def disk_directions_at(centres: np.ndarray, radius_deg: float, count: int) -> np.ndarray:
    """``[P, J, 3]`` directions of the finite light source around each unit ``centres`` ``[P, 3]``: the centre,
    then a ring at 0.7 of ``radius_deg`` (the generator's ``_disk_directions`` for many centres at once)."""
    c = _unit_rows(centres)
    if count <= 1 or radius_deg <= 0:
        return c[:, None]
    helper = np.where((np.abs(c[:, 2]) < 0.9)[:, None], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    e1 = _unit_rows(np.cross(c, helper))
    e2 = np.cross(c, e1)
    r = np.tan(np.deg2rad(radius_deg)) * 0.7
    ang = 2 * np.pi * np.arange(count - 1) / (count - 1)
    ring = c[:, None] + r * (np.cos(ang)[None, :, None] * e1[:, None] + np.sin(ang)[None, :, None] * e2[:, None])
    d = np.concatenate([c[:, None], ring], axis=1)
    d[..., 2] = np.maximum(d[..., 2], 0.02)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


#: Samples evaluated at once by :meth:`PointwiseRenderer.radiance` (bounds the ``[P, 4, J]`` temporaries).
_CHUNK = 16384
#: Chunks rendered side by side (numpy's array work releases the GIL); the values do not depend on it.
THREADS = 2


class PointwiseRenderer:
    """The rendering model of a heightfield :class:`Surface` at arbitrary per-sample directions.

    ``base_lights``: the light directions at which the tile-blur terms are taken from the generator's maps and
    interpolated (a :class:`Sampling` or its name; default ``"ubo2003"``).  See the module docstring.
    """

    def __init__(self, surf: Surface, settings: RenderSettings | None = None,
                 base_lights: Sampling | str = "ubo2003"):
        self.surface = surf
        self.settings = settings or RenderSettings()
        self.n = surf.height.shape[0]
        self.step = march_step(self.settings, self.n)
        self.base = get_sampling(base_lights) if isinstance(base_lights, str) else base_lights
        self.normal_maps = np.ascontiguousarray(_normals(surf.height).transpose(2, 0, 1))          # [3, N, N]
        self.albedo_maps = np.ascontiguousarray(surf.albedo.transpose(2, 0, 1))                   # [3, N, N]
        self._residual = None                   # [L, 3, N, N] at the base lights, made on first use
        self._exact: dict[tuple, np.ndarray] = {}
        self._lock = threading.Lock()

    def _residuals(self, lights: np.ndarray) -> np.ndarray:
        """The tile-blur terms (subsurface share and interreflection) ``[L, 3, N, N]`` of the generator at unit
        ``lights`` ``[L, 3]``: its diffuse maps minus the direct diffuse ``rho E_l`` on the grid."""
        r = HeightfieldRenderer(self.surface, np.asarray(lights, np.float64), self.settings)
        ndl = np.einsum("ljc,yxc->ljyx", r.jitter, r.normals).clip(0, None)
        direct = (r.visibility * ndl).mean(axis=1)[:, None] * self.albedo_maps[None]            # [L, 3, N, N]
        return (r.diffuse.astype(np.float64) - direct).astype(np.float32)

    def exact_light(self, light) -> None:
        """Evaluate the tile-blur terms exactly at unit ``light`` ``[3]`` for every later sample with that
        light (to float tolerance 1e-9), instead of interpolating them."""
        key = tuple(np.round(_unit_rows(light), 12))
        if key not in self._exact:
            self._exact[key] = self._residuals(np.asarray(key)[None])[0]

    def _residual_at(self, lights: np.ndarray, stencil) -> np.ndarray:
        """``[3, P]`` tile-blur terms at the visible points (``stencil``) for unit ``lights`` ``[P, 3]``."""
        out = np.zeros((3, len(lights)))
        done = np.zeros(len(lights), bool)
        (i00, i01, i10, i11), fx, fy = stencil
        for key, maps in self._exact.items():
            hit = ~done & (np.abs(lights - np.asarray(key)).max(axis=1) < 1e-9)
            if hit.any():
                sub = ((i00[hit], i01[hit], i10[hit], i11[hit]), fx[hit], fy[hit])
                out[:, hit] = _lookup(maps.astype(np.float64), sub)
                done |= hit
        rest = np.flatnonzero(~done)
        if rest.size:
            with self._lock:
                if self._residual is None:
                    self._residual = self._residuals(self.base.vectors)
            ids, weights = nearest4(self.base, lights[rest])                                     # [R, 4]
            flat = self._residual.reshape(len(self.base), 3, -1)
            for k in range(ids.shape[1]):
                lids = ids[:, k]
                w00 = (1 - fx[rest]) * (1 - fy[rest])
                w01 = fx[rest] * (1 - fy[rest])
                w10 = (1 - fx[rest]) * fy[rest]
                w11 = fx[rest] * fy[rest]
                value = (flat[lids, :, i00[rest]] * w00[:, None] + flat[lids, :, i01[rest]] * w01[:, None]
                         + flat[lids, :, i10[rest]] * w10[:, None] + flat[lids, :, i11[rest]] * w11[:, None])
                out[:, rest] += (value * weights[:, k, None]).T
        return out

    def radiance(self, x: np.ndarray, y: np.ndarray, views: np.ndarray, lights: np.ndarray) -> np.ndarray:
        """Linear RGB ``[P, 3]`` float32 of the material at reference-plane points ``x, y`` ``[P]`` (texel
        units) seen from unit ``views`` ``[P, 3]`` under a directional light of unit irradiance at normal
        incidence from unit ``lights`` ``[P, 3]`` (tangent frame).  0 where the light is at or below the
        horizon (``l_z <= 0``, as the renderer cuts it)."""
        x = np.asarray(x, dtype=np.float64).ravel()
        y = np.asarray(y, dtype=np.float64).ravel()
        views = _unit_rows(np.broadcast_to(views, (len(x), 3)))
        lights = _unit_rows(np.broadcast_to(lights, (len(x), 3)))
        out = np.zeros((len(x), 3), np.float32)
        chunks = [slice(p0, p0 + _CHUNK) for p0 in range(0, len(x), _CHUNK)]

        def one(sl):
            out[sl] = self._radiance_chunk(x[sl], y[sl], views[sl], lights[sl])

        if len(chunks) <= 1 or THREADS <= 1:
            for sl in chunks:
                one(sl)
            return out
        with ThreadPoolExecutor(max_workers=min(THREADS, len(chunks)), thread_name_prefix="btfbench-truth") as pool:
            list(pool.map(one, chunks))
        return out

    def _radiance_chunk(self, x, y, v, l):
        st, surf, height = self.settings, self.surface, self.surface.height
        n = self.n
        lit = l[:, 2] > 0
        q = visible_points_at(height, x, y, v, self.step)
        stencil = _corners((n, n), q[:, 0], q[:, 1], np.float64)
        corners = np.stack(stencil[0], axis=1)                                                    # [P, 4] flat
        normal = _lookup(self.normal_maps, stencil)                                               # [3, P]
        normal = (normal / np.linalg.norm(normal, axis=0, keepdims=True)).T                       # [P, 3]
        ks = _lookup(surf.specular, stencil)
        shin = _lookup(surf.shininess, stencil)
        jitter = disk_directions_at(np.where(lit[:, None], l, [0.0, 0.0, 1.0]), st.light_radius_deg,
                                    st.light_samples)                                             # [P, J, 3]
        n_p, n_j = jitter.shape[:2]
        # Cast shadows on the heightfield grid, as the generator's maps, at the 4 grid points around q, each
        # marched towards this sample's own light directions; bilinear at q like the generator's lookups.
        # Samples of one pixel (its texel stencil) share the light and mostly the grid points: each distinct
        # (grid point, light) pair is marched once.
        # (Runs of equal lights number the lights without a sort; a light that comes back later only costs a
        # second march of the same rays.)
        light_id = np.concatenate([[0], np.cumsum(np.any(l[1:] != l[:-1], axis=1))])
        keys = (np.repeat(light_id, 4) * (n * n) + corners.ravel()).astype(np.int64)
        unique_keys, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        pair_corner = unique_keys % (n * n)
        pair_light = l[first // 4]
        pair_jitter = disk_directions_at(pair_light, st.light_radius_deg, st.light_samples).reshape(-1, 3)
        vis_pairs = visibility_at(height, np.repeat((pair_corner % n).astype(np.float64), n_j),
                                  np.repeat((pair_corner // n).astype(np.float64), n_j), pair_jitter, self.step)
        vis_c = vis_pairs.reshape(len(unique_keys), n_j)[inverse.ravel()].reshape(n_p, 4, n_j)          # [P, 4, J]
        fx, fy = stencil[1], stencil[2]
        w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)       # [P, 4]
        n_c = self.normal_maps.reshape(3, -1)[:, corners].transpose(1, 2, 0)                      # [P, 4, 3]
        albedo_c = self.albedo_maps.reshape(3, -1)[:, corners].transpose(1, 2, 0)                 # [P, 4, 3]
        ndl_c = np.einsum("pjc,pkc->pkj", jitter, n_c).clip(0, None)
        direct = ((vis_c * ndl_c).mean(axis=2)[..., None] * albedo_c * w[..., None]).sum(axis=1)  # [P, 3]
        vis = (vis_c * w[..., None]).sum(axis=1)                                                  # [P, J]
        ndl = np.einsum("pjc,pc->pj", jitter, normal).clip(0, None)
        half = jitter + v[:, None]
        half /= np.linalg.norm(half, axis=-1, keepdims=True)
        lobe = np.exp(shin[:, None] * np.log(np.einsum("pjc,pc->pj", half, normal).clip(1e-6, None)))
        spec = ks * (vis * ndl * lobe).mean(axis=1)
        radiance = direct + self._residual_at(l, stencil).T + spec[:, None]
        radiance *= st.exposure
        radiance[~lit] = 0.0
        return radiance
