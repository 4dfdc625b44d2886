"""The heightfield materials rendered through Mitsuba, to check btfbench's own renderer independently.

The heightfield of a depth material (:func:`btfbench.data.synthetic.heightfield`) becomes a triangle mesh
(bilinear heights sampled ``subdivide`` times per texel, two triangles per cell, periodic); the path tracer of
:mod:`btfbench.data.synthetic.pathtrace` shades it with the generator's BRDF (Lambertian albedo plus the white
Blinn-Phong lobe ``k_s max(n.h, 1e-6)^e``, the same per-texel maps looked up bilinearly at the hit point, the same
normals) under direct light with shadows only (``max_depth = 1``), through the same sharp orthographic camera
(one ray per texel, from ``(x, y, h_max)`` along ``-v``).  The reference is
:class:`btfbench.data.synthetic.render.HeightfieldRenderer` with the effects Mitsuba does not model switched off:
a point-like light (``light_samples = 1``), no subsurface blur, no one-bounce interreflection.

What differs is the geometry alone: exact ray-triangle intersections and shadow rays against ray marching
(0.35-texel steps, secant refinement) and cast-shadow maps interpolated bilinearly between texel centres.  The
Mitsuba rendering is deterministic (no random sampling), so the tolerance is set by that discretisation, not by
noise.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from btfbench.data.colour import luminance
from btfbench.data.synthetic.pathtrace import PathSettings, PathTracer, ShadePoint, TileGeometry
from btfbench.data.synthetic.render import HeightfieldRenderer, RenderSettings, _bilinear, _corners, _normals
from btfbench.data.synthetic.surfaces import Surface, surface

__all__ = ["heightfield_geometry", "CrossCheck", "cross_check", "DIRECT_SETTINGS"]

#: The reference renderer's settings for the comparison: direct light with shadows only.
DIRECT_SETTINGS = RenderSettings(light_samples=1, subsurface=0.0, bounce=0.0)


def heightfield_geometry(surf: Surface, subdivide: int = 2) -> TileGeometry:
    """The heightfield of ``surf`` as a periodic :class:`TileGeometry` (texel ``(y, x)`` centred on ``(x, y)``,
    heights in texels) shaded with the generator's BRDF from its maps."""
    h = surf.height
    n = h.shape[0]
    s = int(subdivide)
    coords = np.arange(n * s + 1) / s                                             # [M]
    gx, gy = np.meshgrid(coords, coords, indexing="xy")
    z = _bilinear(h, gx.ravel(), gy.ravel())
    verts = np.stack([gx.ravel(), gy.ravel(), z], axis=1)
    m = n * s + 1
    i, j = np.meshgrid(np.arange(m - 1), np.arange(m - 1), indexing="ij")       # i: row (y), j: column (x)
    v00, v01, v10, v11 = i * m + j, i * m + j + 1, (i + 1) * m + j, (i + 1) * m + j + 1
    faces = np.concatenate([np.stack([v00, v01, v11], -1).reshape(-1, 3), np.stack([v00, v11, v10], -1).reshape(-1, 3)])
    maps = np.concatenate([_normals(h).transpose(2, 0, 1), surf.albedo.transpose(2, 0, 1), surf.specular[None],
                           surf.shininess[None]]).astype(np.float64)             # [8, N, N]
    geo = TileGeometry(texels=n, vertices=verts, faces=faces.astype(np.int64), z_top=float(h.max()), shade=None,
                       replicas=1, camera_offset=0.0, corners=True)
    fn = geo.face_normals()

    flat = maps.reshape(8, -1)

    def shade(face, b1, b2, points):
        m_ = _bilinear(maps, points[:, 0], points[:, 1]).T                        # [P, 8]
        nrm = m_[:, :3] / np.linalg.norm(m_[:, :3], axis=1, keepdims=True)
        zeros = np.zeros(len(points))
        (i00, i01, i10, i11), fx, fy = _corners((n, n), points[:, 0], points[:, 1], np.float64)
        idx = np.stack([i00, i01, i10, i11], axis=1)                              # [P, 4]
        w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
        corners = (w, flat[:3, idx].transpose(1, 2, 0), flat[3:6, idx].transpose(1, 2, 0))
        return ShadePoint(n=nrm, ng=fn[face], albedo=m_[:, 3:6], tau=zeros, ks=m_[:, 6], expo=m_[:, 7], tangent=None,
                          corners=corners)

    geo.shade = shade
    return geo


@dataclass
class CrossCheck:
    """Both renderings ``[V, L, N, N, 3]`` and their luminance difference: ``mitsuba``, ``reference``,
    ``abs_dy`` ``[V, L, N, N]`` = ``|Y(mitsuba) - Y(reference)|``; ``mean_abs_dy``, ``mean_y`` (of the reference),
    ``p99_abs_dy``, ``variant``."""

    mitsuba: np.ndarray
    reference: np.ndarray
    abs_dy: np.ndarray
    variant: str

    @property
    def mean_abs_dy(self) -> float:
        return float(self.abs_dy.mean())

    @property
    def p99_abs_dy(self) -> float:
        return float(np.percentile(self.abs_dy, 99))

    @property
    def mean_y(self) -> float:
        return float(luminance(self.reference).mean())


def cross_check(material: str, texels: int, views: np.ndarray, lights: np.ndarray, seed: int = 0,
                subdivide: int = 2, march_step: float | None = None) -> CrossCheck:
    """Render heightfield material ``material`` at ``texels`` for unit ``views`` ``[V, 3]`` and ``lights``
    ``[L, 3]`` with both renderers (see the module docstring) and compare them; ``march_step`` replaces the
    reference's ray-march step (:class:`RenderSettings`, texels of a 64^2 tile)."""
    from btfbench.data.synthetic.mitsuba_backend import MeshIntersector

    surf = surface(material, texels, seed)
    geo = heightfield_geometry(surf, subdivide)
    intersector = MeshIntersector(*geo.replicated())
    exposure = DIRECT_SETTINGS.exposure
    tracer = PathTracer(geo, lights, PathSettings(spp=1, max_depth=1, exposure=exposure, jitter=False),
                        intersector)
    settings = DIRECT_SETTINGS if march_step is None else replace(DIRECT_SETTINGS, march_step=float(march_step))
    reference = HeightfieldRenderer(surf, lights, settings)
    mine = np.stack([tracer.render_view(v, i) for i, v in enumerate(np.asarray(views, dtype=np.float64))])
    ref = np.stack([reference.render_view(v) for v in np.asarray(views, dtype=np.float64)])
    return CrossCheck(mine, ref, np.abs(luminance(mine) - luminance(ref)), intersector.variant)
