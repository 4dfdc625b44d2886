"""The heightfield materials rendered through Mitsuba, to check btfbench's own renderer independently.

The heightfield of a depth material (:func:`btfbench.data.synthetic.heightfield`) becomes a triangle mesh
(bilinear heights sampled ``subdivide`` times per texel, two triangles per cell, periodic); the path tracer of
:mod:`btfbench.data.synthetic.pathtrace` shades it with the generator's BRDF (Lambertian albedo plus the white
Blinn-Phong lobe ``k_s max(n.h, 1e-6)^e``, the same per-texel maps looked up bilinearly at the hit point, the same
normals) under direct light with shadows only (``max_depth = 1``), through the same sharp orthographic camera
(one ray per texel, from ``(x, y, h_max)`` along ``-v``).  The reference is
:class:`btfbench.data.synthetic.render.HeightfieldRenderer` with the effects Mitsuba does not model switched off:
a point-like light (``light_samples = 1``), no subsurface blur, no one-bounce interreflection.

Shadows, ``shadows=``:

* ``"texel"`` (the check): the generator's cast-shadow model, computed independently.  The generator decides
  visibility at the texel centres (a ray march over the bilinear heightfield) and interpolates those 0/1 maps
  bilinearly to the visible point; here every texel centre of the mesh casts an exact shadow ray (Embree) to every
  light and the tracer interpolates those the same way.  Both sides then compute the same physical quantity, and
  what differs is the geometry queries alone: the visible point (exact ray-triangle intersection against the
  generator's 0.35-texel ray march with a secant step) and the texel-centre visibility (exact shadow rays against
  the march and its 0.05-texel tolerance).
* ``"point"``: an exact shadow ray from the visible point itself.  Against the generator this measures its
  shadow model (shadow edges interpolated over one texel between texel centres), not an error of its ray queries.

With the sharp camera (``spp = 1``, ``footprint=False``) the Mitsuba rendering is deterministic, so the check's
tolerance is set by that discretisation, not by noise.  ``footprint=True`` jitters the camera rays uniformly over
each texel (``spp`` per texel, a box-filtered pixel): its difference to the point-sampling generator is the
footprint's bias plus Monte Carlo noise that falls as ``1/sqrt(spp)``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from btfbench.data.colour import luminance
from btfbench.data.synthetic.mitsuba_backend import MeshIntersector
from btfbench.data.synthetic.pathtrace import _CENTRE_NUDGE, PathSettings, PathTracer, ShadePoint, TileGeometry
from btfbench.data.synthetic.render import HeightfieldRenderer, RenderSettings, _bilinear, _corners, _normals
from btfbench.data.synthetic.surfaces import Surface, surface

__all__ = ["heightfield_geometry", "texel_visibility", "CrossCheck", "cross_check", "DIRECT_SETTINGS",
           "SHADOWS"]

#: The reference renderer's settings for the comparison: direct light with shadows only.
DIRECT_SETTINGS = RenderSettings(light_samples=1, subsurface=0.0, bounce=0.0)


def heightfield_geometry(surf: Surface, subdivide: int = 2, visibility: np.ndarray | None = None) -> TileGeometry:
    """The heightfield of ``surf`` as a periodic :class:`TileGeometry` (texel ``(y, x)`` centred on ``(x, y)``,
    heights in texels) shaded with the generator's BRDF from its maps.  ``visibility``: None (the tracer's shadow
    ray from each hit point), or ``[L, N, N]`` 0/1 texel-centre visibility of the tracer's lights
    (:func:`texel_visibility`), interpolated as the generator does (:attr:`ShadePoint.corners`)."""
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
    vis = None if visibility is None else np.asarray(visibility, dtype=np.float64).reshape(len(visibility), -1)

    def shade(face, b1, b2, points):
        m_ = _bilinear(maps, points[:, 0], points[:, 1]).T                        # [P, 8]
        nrm = m_[:, :3] / np.linalg.norm(m_[:, :3], axis=1, keepdims=True)
        zeros = np.zeros(len(points))
        (i00, i01, i10, i11), fx, fy = _corners((n, n), points[:, 0], points[:, 1], np.float64)
        idx = np.stack([i00, i01, i10, i11], axis=1)                              # [P, 4]
        w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
        corner_vis = None if vis is None else vis[:, idx].transpose(1, 2, 0)     # [P, 4, L]
        corners = (w, flat[:3, idx].transpose(1, 2, 0), flat[3:6, idx].transpose(1, 2, 0), corner_vis)
        return ShadePoint(n=nrm, ng=fn[face], albedo=m_[:, 3:6], tau=zeros, ks=m_[:, 6], expo=m_[:, 7], tangent=None,
                          corners=corners)

    geo.shade = shade
    return geo


def texel_visibility(surf: Surface, intersector, lights: np.ndarray) -> np.ndarray:
    """Whether each texel centre of ``surf``'s heightfield mesh sees each light: ``[L, N, N]`` float64 0/1.

    One exact shadow ray per (texel, light) through ``intersector`` (a ``MeshIntersector`` of the replicated
    :func:`heightfield_geometry`), from the mesh point at the texel centre moved off the mesh's grid lines as the
    sharp camera's rays are (a ray along a row of edges can slip between the triangles), raised ``1e-4`` texels and
    moved ``1e-2`` texels along the light (so that a neighbouring face rising faster than the ray shadows the point,
    as one rising slower does not).  No test of a face normal: a texel centre lies on the mesh's creases, and under
    the heightfield lies solid material that any ray starting below the surface meets.
    """
    h = surf.height
    n = h.shape[0]
    ys, xs = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64), indexing="ij")
    top = np.stack([xs.ravel() + _CENTRE_NUDGE[0], ys.ravel() + _CENTRE_NUDGE[1], np.full(n * n, h.max() + 1.0)],
                   axis=1)
    down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), top.shape).copy()
    t, face, _, _ = intersector.intersect(top, down)
    if (face < 0).any():
        raise RuntimeError("a vertical ray missed the heightfield mesh")
    centres = top + t[:, None] * down
    centres[:, 2] += 1e-4
    out = np.empty((len(lights), n * n))
    for i, light in enumerate(np.asarray(lights, dtype=np.float64)):
        out[i] = ~intersector.occluded(centres + 1e-2 * light, np.broadcast_to(light, centres.shape).copy())
    return out.reshape(len(lights), n, n)


@dataclass
class CrossCheck:
    """Both renderings ``[V, L, N, N, 3]`` and their luminance difference: ``mitsuba``, ``reference``,
    ``abs_dy`` ``[V, L, N, N]`` = ``|Y(mitsuba) - Y(reference)|``; ``mean_abs_dy``, ``mean_y`` (of the reference),
    ``p99_abs_dy``, ``variant``; the Mitsuba side's ``shadows``, ``spp`` and ``footprint`` (:func:`cross_check`)."""

    mitsuba: np.ndarray
    reference: np.ndarray
    abs_dy: np.ndarray
    variant: str
    shadows: str = "texel"
    spp: int = 1
    footprint: bool = False

    @property
    def mean_abs_dy(self) -> float:
        return float(self.abs_dy.mean())

    @property
    def p99_abs_dy(self) -> float:
        return float(np.percentile(self.abs_dy, 99))

    @property
    def mean_y(self) -> float:
        return float(luminance(self.reference).mean())


#: What :func:`cross_check`'s ``shadows`` may be (see the module docstring).
SHADOWS = ("texel", "point")


def cross_check(material: str, texels: int, views: np.ndarray, lights: np.ndarray, seed: int = 0,
                subdivide: int = 2, march_step: float | None = None, shadows: str = "texel", spp: int = 1,
                footprint: bool = False, path_seed: int = 0) -> CrossCheck:
    """Render heightfield material ``material`` at ``texels`` for unit ``views`` ``[V, 3]`` and ``lights``
    ``[L, 3]`` with both renderers (see the module docstring) and compare them; ``march_step`` replaces the
    reference's ray-march step (:class:`RenderSettings`, texels of a 64^2 tile); ``shadows``: ``"texel"`` or
    ``"point"``; ``spp`` camera rays per texel, jittered over the texel when ``footprint`` (seeded by
    ``path_seed``), all through the texel centre otherwise."""
    if shadows not in SHADOWS:
        raise ValueError(f"shadows must be one of {SHADOWS}, got {shadows!r}")
    lights = np.asarray(lights, dtype=np.float64)
    surf = surface(material, texels, seed)
    geo = heightfield_geometry(surf, subdivide)
    intersector = MeshIntersector(*geo.replicated())
    if shadows == "texel":
        geo = heightfield_geometry(surf, subdivide, texel_visibility(surf, intersector, lights))
    exposure = DIRECT_SETTINGS.exposure
    tracer = PathTracer(geo, lights, PathSettings(spp=int(spp), max_depth=1, exposure=exposure,
                                                  jitter=bool(footprint)), intersector, seed=path_seed)
    settings = DIRECT_SETTINGS if march_step is None else replace(DIRECT_SETTINGS, march_step=float(march_step))
    reference = HeightfieldRenderer(surf, lights, settings)
    mine = np.stack([tracer.render_view(v, i) for i, v in enumerate(np.asarray(views, dtype=np.float64))])
    ref = np.stack([reference.render_view(v) for v in np.asarray(views, dtype=np.float64)])
    return CrossCheck(mine, ref, np.abs(luminance(mine) - luminance(ref)), intersector.variant, shadows, int(spp),
                      bool(footprint))
