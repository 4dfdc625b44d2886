"""Heightfield BTF renderer: rectified, orthographic camera, directional (finite-size) lights.

See the package docstring of :mod:`btfbench.data.synthetic` for the model.  Coordinates: texel ``(y, x)`` has its
centre at the continuous position ``(x, y)``; heights are in texel units; all lookups wrap around the tile.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from btfbench.data.directions import sph_to_vec
from btfbench.data.synthetic.surfaces import Surface

__all__ = ["RenderSettings", "HeightfieldRenderer", "visible_point_map", "light_visibility", "march_step"]


@dataclass(frozen=True)
class RenderSettings:
    """Knobs of the rendering model (defaults give the documented materials).

    light_radius_deg: angular radius of the (disk) light source; the light is integrated over
        ``light_samples`` directions on that disk (soft shadows, broadened highlights in l only).
    subsurface: fraction of the direct diffuse radiance that is re-emitted after a Gaussian spatial blur
        of ``subsurface_sigma`` texels (light-domain low-pass, section 4.1 of the paper).
    bounce: strength of the one-bounce interreflection, ``albedo * bounce * (1 - openness) * blur(direct)``
        with a blur of ``bounce_sigma`` texels.
    march_step: ray-march step along the tangent plane, in texels of a 64^2 tile; scaled by N / 64 above
        64^2 texels (the geometry is resolution independent, so the march keeps its accuracy in tile units
        and the cost stays O(N^2) per direction instead of O(N^3)).
    exposure: overall scale of the radiance (the camera exposure of a measurement).
    """

    light_radius_deg: float = 9.0
    light_samples: int = 7
    subsurface: float = 0.3
    subsurface_sigma: float = 0.8
    bounce: float = 0.6
    bounce_sigma: float = 2.5
    march_step: float = 0.35
    exposure: float = 1.4


def march_step(settings: "RenderSettings", texels: int) -> float:
    """Ray-march step in texels for an ``texels x texels`` tile (see :class:`RenderSettings`)."""
    return settings.march_step * max(1.0, texels / 64.0)


def _corners(shape, x: np.ndarray, y: np.ndarray, dtype):
    """The periodic bilinear stencil of points ``x, y`` ``[P]`` on an ``[N_y, N_x]`` grid (``shape``): the four
    flat indices ``(y0 x0, y0 x1, y1 x0, y1 x1)`` ``[P]`` each and the weights ``fx, fy`` ``[P]`` in ``dtype``
    (the maps' dtype)."""
    n_y, n_x = shape
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0).astype(dtype)
    fy = (y - y0).astype(dtype)
    ix0 = x0.astype(np.int64) % n_x
    iy0 = y0.astype(np.int64) % n_y
    ix1 = (ix0 + 1) % n_x
    iy1 = (iy0 + 1) % n_y
    return (iy0 * n_x + ix0, iy0 * n_x + ix1, iy1 * n_x + ix0, iy1 * n_x + ix1), fx, fy


def _lookup(maps: np.ndarray, stencil) -> np.ndarray:
    """``maps`` ``[..., N_y, N_x]`` at the points of ``stencil`` (:func:`_corners`) -> ``[..., P]``:
    ``(m00 (1 - fx) + m01 fx) (1 - fy) + (m10 (1 - fx) + m11 fx) fy``, evaluated in place in that order (the same
    values as the expression, without its temporaries: the renderer's ``[L, J, P]`` lookups are its hot path)."""
    (i00, i01, i10, i11), fx, fy = stencil
    flat = maps.reshape(maps.shape[:-2] + (-1,))
    gx = 1 - fx
    top = np.take(flat, i00, axis=-1)
    top *= gx
    other = np.take(flat, i01, axis=-1)
    other *= fx
    top += other
    top *= 1 - fy
    bottom = np.take(flat, i10, axis=-1)
    bottom *= gx
    np.take(flat, i11, axis=-1, out=other)
    other *= fx
    bottom += other
    bottom *= fy
    top += bottom
    return top


def _bilinear(maps: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Periodic bilinear lookup of ``maps`` ``[..., N, N]`` at points ``x, y`` ``[P]`` -> ``[..., P]``."""
    return _lookup(maps, _corners(maps.shape[-2:], x, y, maps.dtype))


def light_visibility(height: np.ndarray, directions: np.ndarray, step: float = 0.35,
                     eps: float = 0.05) -> np.ndarray:
    """Binary cast-shadow maps: ``[D, N, N]`` float32, 1 where the grid point sees direction ``d``.

    For each texel-centre point ``p`` on the heightfield (at height ``h(p)``) the ray ``p + t d`` is marched
    in steps of ``step`` texels along the tangent plane until it rises above the highest point of the tile;
    the point is shadowed if any sample of the (bilinear, periodic) heightfield lies above the ray by more
    than ``eps`` texels.  ``directions``: ``[D, 3]`` unit vectors with ``d_z > 0``.
    """
    n = height.shape[0]
    ys, xs = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64), indexing="ij")
    xs, ys, h0 = xs.ravel(), ys.ravel(), height.ravel()
    hmax = height.max()
    out = np.ones((len(directions), n * n), dtype=np.float32)
    for i, d in enumerate(np.asarray(directions, dtype=np.float64)):
        rho = np.hypot(d[0], d[1])
        if rho < 1e-9 or d[2] <= 0:
            out[i] = 1.0 if d[2] > 0 else 0.0
            continue
        rise = d[2] / rho
        dx, dy = d[0] / rho, d[1] / rho
        n_steps = int(np.ceil((hmax - height.min()) / rise / step)) + 1
        lit = np.ones(n * n, dtype=bool)
        # Only the points still lit whose ray is still below the top can change: march those alone (the same
        # arithmetic per point, so the same maps as marching every point, for a fraction of the work).
        idx, px, py, pz = np.arange(n * n), xs, ys, h0
        for k in range(1, n_steps + 1):
            t = k * step
            ray_z = pz + t * rise
            active = ray_z < hmax
            if not active.all():
                idx, px, py, pz, ray_z = idx[active], px[active], py[active], pz[active], ray_z[active]
            if idx.size == 0:
                break
            hs = _bilinear(height, px + t * dx, py + t * dy)
            shadowed = hs > ray_z + eps
            if shadowed.any():
                lit[idx[shadowed]] = False
                keep = ~shadowed
                idx, px, py, pz = idx[keep], px[keep], py[keep], pz[keep]
        out[i] = lit
    return out.reshape(len(directions), n, n)


def visible_point_map(height: np.ndarray, view, step: float = 0.35) -> np.ndarray:
    """Where each rectified texel's camera ray hits the heightfield: ``[N, N, 2]`` float64 ``(x, y)``.

    The texel ``(y, x)`` is the point ``(x, y, h_max)`` of the reference plane (the top of the material).
    The ray from there along ``-view`` descends ``s`` texels while moving ``s tan(theta_v)`` texels along
    ``-(cos phi_v, sin phi_v)``; the first sample below the heightfield is refined by a secant step.  The
    result is not wrapped (a displacement can exceed the tile); lookups wrap.  At ``theta_v = 0`` it is the
    texel itself; on a flat surface (zero depth) it is the texel itself for every view.
    """
    v = np.asarray(view, dtype=np.float64)
    v = v / np.linalg.norm(v)
    n = height.shape[0]
    ys, xs = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64), indexing="ij")
    xs, ys = xs.ravel(), ys.ravel()
    hmax, depth = height.max(), height.max() - height.min()
    rho = np.hypot(v[0], v[1])
    if rho < 1e-9 or depth <= 0:
        return np.stack([xs, ys], axis=-1).reshape(n, n, 2)
    tan_t = rho / max(v[2], 1e-6)
    dx, dy = -v[0] / rho, -v[1] / rho
    # Descent per step so that the tangent-plane move is `step` texels (and at least a small depth step).
    ds = min(step / tan_t, depth / 4)
    n_steps = int(np.ceil(depth / ds)) + 1
    s_hit = np.full(n * n, depth)
    found = np.zeros(n * n, dtype=bool)
    prev_gap = np.full(n * n, hmax - height.ravel())  # ray height minus surface at s = 0 (>= 0)
    for k in range(1, n_steps + 1):
        s = min(k * ds, depth)
        gap = (hmax - s) - _bilinear(height, xs + s * tan_t * dx, ys + s * tan_t * dy)
        new = (~found) & (gap <= 0)
        if new.any():
            # Secant between the last sample above the surface and this one below it.
            frac = prev_gap[new] / np.maximum(prev_gap[new] - gap[new], 1e-12)
            s_hit[new] = s - ds + frac * ds
            found |= new
        if found.all():
            break
        prev_gap = gap
    start_exact = (hmax - height.ravel()) <= 0
    s_hit = np.where(start_exact, 0.0, np.clip(s_hit, 0.0, depth))
    return np.stack([xs + s_hit * tan_t * dx, ys + s_hit * tan_t * dy], axis=-1).reshape(n, n, 2)


def _normals(height: np.ndarray) -> np.ndarray:
    """``[N, N, 3]`` unit normals from periodic central differences (texel units)."""
    gx = (np.roll(height, -1, axis=1) - np.roll(height, 1, axis=1)) * 0.5
    gy = (np.roll(height, -1, axis=0) - np.roll(height, 1, axis=0)) * 0.5
    n = np.stack([-gx, -gy, np.ones_like(height)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _disk_directions(centre: np.ndarray, radius_deg: float, count: int) -> np.ndarray:
    """``count`` directions on a cone of half-angle ``radius_deg`` around ``centre`` (centre first, then a
    ring at 0.7 radius), pushed above the horizon: the finite-size light source."""
    c = centre / np.linalg.norm(centre)
    if count <= 1 or radius_deg <= 0:
        return c[None]
    helper = np.array([0.0, 0.0, 1.0]) if abs(c[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(c, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(c, e1)
    r = np.tan(np.deg2rad(radius_deg)) * 0.7
    ang = 2 * np.pi * np.arange(count - 1) / (count - 1)
    d = c[None] + r * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
    d = np.concatenate([c[None], d])
    d[:, 2] = np.maximum(d[:, 2], 0.02)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


#: Fixed direction set for the sky openness (pole + 3 rings of 8), independent of the BTF sampling.
def _openness_dirs() -> np.ndarray:
    th = np.concatenate([[0.0], np.repeat([25.0, 50.0, 72.0], 8)])
    ph = np.concatenate([[0.0], np.tile(np.arange(8) * 45.0 + 22.5, 3)])
    return sph_to_vec(th, ph)


#: Texels shaded at once in :meth:`HeightfieldRenderer.render_view`.
_CHUNK = 8192


class HeightfieldRenderer:
    """Renders one reflectance field ``RF_v`` at a time from a :class:`Surface`.

    Construction precomputes everything that depends on the light only (once per light, never per view):
    the soft cast-shadow maps on the heightfield, the diffuse radiance maps (direct + subsurface blur +
    one-bounce interreflection) and the normals.  :meth:`render_view` then finds the visible point of every
    texel for that view (once per view) and shades all lights there.
    """

    def __init__(self, surf: Surface, lights: np.ndarray, settings: RenderSettings = RenderSettings()):
        self.surface, self.settings = surf, settings
        h = surf.height
        n = h.shape[0]
        self.n = n
        lights = np.asarray(lights, dtype=np.float64)
        j = settings.light_samples
        self.jitter = np.stack([_disk_directions(l, settings.light_radius_deg, j) for l in lights])  # [L,J,3]
        self.normals = _normals(h)
        self.step = march_step(settings, n)
        vis = light_visibility(h, self.jitter.reshape(-1, 3), step=self.step)
        self.visibility = vis.reshape(len(lights), j, n, n)                                      # [L,J,N,N]
        ndl = np.einsum("ljc,yxc->ljyx", self.jitter, self.normals).clip(0, None)
        irradiance = (self.visibility * ndl).mean(axis=1)                                         # [L,N,N]
        direct = irradiance[..., None] * surf.albedo[None]                                        # [L,N,N,3]
        blur = lambda a, s: gaussian_filter(a, sigma=(0, s, s, 0), mode="wrap")  # noqa: E731
        ss = settings.subsurface
        diffuse = (1 - ss) * direct + ss * blur(direct, settings.subsurface_sigma)
        openness_vis = light_visibility(h, _openness_dirs(), step=self.step)
        w = _openness_dirs()[:, 2]
        self.openness = np.einsum("d,dyx->yx", w, openness_vis) / w.sum()                         # [N,N]
        bounce = settings.bounce * (1 - self.openness)[None, ..., None] * surf.albedo[None]
        diffuse = diffuse + bounce * blur(direct, settings.bounce_sigma)
        # Channels-first for the gathers: [L, 3, N, N].
        self.diffuse = np.ascontiguousarray(diffuse.transpose(0, 3, 1, 2), dtype=np.float32)
        self.point_maps = np.concatenate([self.normals.transpose(2, 0, 1), surf.specular[None],
                                          surf.shininess[None]]).astype(np.float64)        # [5,N,N]

    def visible_points(self, view) -> np.ndarray:
        """``[N, N, 2]`` visible point ``(x, y)`` of every texel for unit ``view`` ``[3]``."""
        return visible_point_map(self.surface.height, view, step=self.step)

    def render_view(self, view) -> np.ndarray:
        """``RF_v``: ``[L, N, N, 3]`` float32 linear RGB for unit ``view`` ``[3]`` (tangent frame)."""
        v = np.asarray(view, dtype=np.float64)
        v = v / np.linalg.norm(v)
        n = self.n
        q = self.visible_points(v).reshape(-1, 2)
        half = self.jitter + v
        half /= np.linalg.norm(half, axis=-1, keepdims=True)
        rgb = np.empty((len(self.jitter), 3, n * n), dtype=np.float32)
        # Chunks of texels bound the [L, J, P] temporaries (~100 MB) at 256^2.
        # Evaluated in place where that gives the same values (renders of every view bit for bit those of the
        # plain expressions), to save the temporaries' allocation and passes over memory.
        for p0 in range(0, n * n, _CHUNK):
            qx, qy = q[p0:p0 + _CHUNK, 0], q[p0:p0 + _CHUNK, 1]
            index, fx, fy = stencil = _corners((n, n), qx, qy, self.point_maps.dtype)  # float64 weights
            stencil32 = (index, fx.astype(np.float32), fy.astype(np.float32))  # = _corners(..., np.float32)
            diffuse = _lookup(self.diffuse, stencil32)                               # [L,3,P]
            pm = _lookup(self.point_maps, stencil)                                   # [5,P]
            normal = pm[:3] / np.linalg.norm(pm[:3], axis=0, keepdims=True)          # [3,P]
            ks, shin = pm[3], pm[4]
            vis = _lookup(self.visibility, stencil32)                                # [L,J,P]
            lobe = np.einsum("ljc,cp->ljp", half, normal)                            # n . h
            np.clip(lobe, 1e-6, None, out=lobe)
            np.log(lobe, out=lobe)
            lobe *= shin
            np.exp(lobe, out=lobe)                                                   # max(n . h, 1e-6) ^ e
            ndl = np.einsum("ljc,cp->ljp", self.jitter, normal).clip(0, None)
            lit = vis * ndl
            lit *= lobe
            spec = lit.mean(axis=1)
            spec *= ks                                                               # [L,P]
            radiance = diffuse + spec[:, None, :]                                    # float64, as the sum
            radiance *= self.settings.exposure
            rgb[:, :, p0:p0 + _CHUNK] = radiance
        return np.ascontiguousarray(rgb.reshape(len(rgb), 3, n, n).transpose(0, 2, 3, 1), dtype=np.float32)
