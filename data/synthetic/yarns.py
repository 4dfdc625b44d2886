r"""Periodic 3D yarn geometry for the path-traced materials: woven and knitted tiles of yarn tubes.

Every material is built on the unit tile ``(u, v) in [0, 1)^2`` and scaled to texel units (``x = u N``), so the
geometry is resolution independent; every yarn centreline is periodic (it leaves the tile where its copy in
the neighbouring tile enters), so the tile repeats seamlessly.  Tangent space: z = normal of the cloth's plane.

A yarn is a tube with an elliptical cross-section (half-width ``a`` in the cloth's plane, half-height ``b``)
around its centreline, triangulated with ``around`` segments per ring.  Each vertex carries the shading inputs
of :class:`btfbench.data.synthetic.pathtrace.ShadePoint`: the tube's normal, the *fibre* tangent (the yarn's
direction turned by the twist angle ``alpha`` about the normal: the fibres of a twisted yarn run as helices),
the albedo (with ply stripes along the helices), translucency ``tau``, and the Kajiya-Kay strength and exponent.
Below the cloth lies a matte backing plane (the sample holder).

Materials (:data:`YARN_MATERIALS`):

* ``twill``: a 2/2 twill of 4 warp x 4 weft yarns per tile (warp along y over two wefts, under two, shifted by
  one per weft: diagonal wales), indigo warp, ecru weft, cotton-like (twist 25 deg, e = 12, tau = 0.3).
* ``plain``: a plain weave (over one, under one) of 4 x 4 yarns, two greens, tau = 0.35.
* ``knit``: stockinette (jersey), 2 wales x 2 courses per tile; each course is the loop curve
  ``x = (t + 0.75 sin 2t) / 2 pi``, ``y = y_k + 0.6 cos t``, ``z = 0.12 (cos 2t + 1) + r`` (in loop widths and
  course heights), a round yarn of radius ``r = 0.17`` loop widths, so that the heads of one course reach into
  the loops of the next; red and cream courses, wool-like (twist 35 deg, e = 6, tau = 0.4).
"""

from __future__ import annotations

import numpy as np

from btfbench.data.synthetic.pathtrace import ShadePoint, TileGeometry

__all__ = ["YARN_MATERIALS", "yarn_geometry", "tube"]

#: The yarn materials :func:`yarn_geometry` builds.
YARN_MATERIALS = ("twill", "plain", "knit")


def tube(centre: np.ndarray, a: float, b: float, around: int = 12):
    """Triangulated elliptical tube around a centreline ``centre`` ``[K + 1, 3]`` (the last point is the first of
    the next period, so the tube is open at both ends where its periodic copy continues it).

    Returns ``vertices`` ``[(K + 1) M, 3]``, ``faces`` ``[2 K M, 3]`` (outward winding), ``normals``, ``tangents``
    (unit yarn direction) ``[(K + 1) M, 3]``, ``phi`` (angle around the tube) and ``s`` (arc length) ``[(K + 1) M]``.
    """
    c = np.asarray(centre, dtype=np.float64)
    k1 = len(c)
    d = np.gradient(c, axis=0)
    d[0] = d[-1] = c[1] - c[0] + c[-1] - c[-2]  # the periodic derivative at the seam
    t = d / np.linalg.norm(d, axis=1, keepdims=True)
    side = np.cross(np.array([0.0, 0.0, 1.0]), t)
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
    up = np.cross(t, side)
    phi = 2 * np.pi * np.arange(around) / around
    cos, sin = np.cos(phi)[None, :, None], np.sin(phi)[None, :, None]
    verts = c[:, None] + a * cos * side[:, None] + b * sin * up[:, None]
    nrm = cos / a * side[:, None] + sin / b * up[:, None]
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    i, j = np.meshgrid(np.arange(k1 - 1), np.arange(around), indexing="ij")
    v00, v01 = i * around + j, i * around + (j + 1) % around
    v10, v11 = v00 + around, v01 + around
    faces = np.concatenate([np.stack([v00, v10, v11], -1).reshape(-1, 3), np.stack([v00, v11, v01], -1).reshape(-1, 3)])
    tang = np.broadcast_to(t[:, None], verts.shape)
    return (verts.reshape(-1, 3), faces, nrm.reshape(-1, 3), np.ascontiguousarray(tang).reshape(-1, 3),
            np.tile(phi, k1), np.repeat(arc, around))


class _Builder:
    """Collects yarn tubes and their per-vertex shading attributes."""

    def __init__(self):
        self.parts: list[dict] = []

    def yarn(self, centre, a, b, albedo, *, tau, ks, expo, twist_deg, plies=3, around=12):
        verts, faces, nrm, tang, phi, arc = tube(centre, a, b, around)
        alpha = np.deg2rad(twist_deg)
        circum = np.cross(nrm, tang)
        fibre = np.cos(alpha) * tang + np.sin(alpha) * circum
        fibre /= np.linalg.norm(fibre, axis=1, keepdims=True)
        # Ply stripes: the plies wind along helices of the twist angle (pitch 2 pi r / tan alpha).
        r = 0.5 * (a + b)
        helix = plies * (phi - arc * np.tan(alpha) / r)
        shade = 0.8 + 0.2 * np.cos(helix)
        rgb = np.asarray(albedo, dtype=np.float64)[None] * shade[:, None]
        self.parts.append(dict(v=verts, f=faces, n=nrm, t=fibre, rho=rgb, tau=np.full(len(verts), tau),
                               ks=np.full(len(verts), ks), expo=np.full(len(verts), expo)))

    def backing(self, size: float, z: float, albedo):
        verts = np.array([[0, 0, z], [size, 0, z], [size, size, z], [0, size, z]], dtype=np.float64)
        nv = len(verts)
        self.parts.append(dict(v=verts, f=np.array([[0, 1, 2], [0, 2, 3]]), n=np.tile([0.0, 0.0, 1.0], (nv, 1)),
                               t=np.tile([1.0, 0.0, 0.0], (nv, 1)), rho=np.tile(albedo, (nv, 1)).astype(float),
                               tau=np.zeros(nv), ks=np.zeros(nv), expo=np.ones(nv)))

    def geometry(self, texels: int) -> TileGeometry:
        offset, faces = 0, []
        for p in self.parts:
            faces.append(p["f"] + offset)
            offset += len(p["v"])
        attr = {k: np.concatenate([p[k] for p in self.parts]) for k in ("v", "n", "t", "rho", "tau", "ks", "expo")}
        faces = np.concatenate(faces).astype(np.int64)
        verts = attr["v"]
        fn = _face_normals(verts, faces)

        def shade(face, b1, b2, points):
            idx = faces[face]                                                            # [P, 3]
            w = np.stack([1.0 - b1 - b2, b1, b2], axis=1)[..., None]                     # [P, 3, 1]

            def interp(x):
                return (x[idx] * (w if x.ndim == 2 else w[..., 0])).sum(axis=1)

            n = interp(attr["n"])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            t = interp(attr["t"])
            t -= np.einsum("pc,pc->p", t, n)[:, None] * n
            t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
            return ShadePoint(n=n, ng=fn[face], albedo=interp(attr["rho"]), tau=interp(attr["tau"]),
                              ks=interp(attr["ks"]), expo=interp(attr["expo"]), tangent=t)

        z_top = float(verts[:, 2].max())
        return TileGeometry(texels=int(texels), vertices=verts, faces=faces, z_top=z_top, shade=shade, replicas=2,
                            camera_offset=0.5)


def _face_normals(verts, faces):
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    n = np.cross(b - a, c - a)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def _weave(texels: int, over: np.ndarray, warp_rgb, weft_rgb, *, tau, ks, expo, twist) -> TileGeometry:
    """A weave of ``over.shape`` = (warps, wefts) yarns per tile; ``over[i, j]``: warp ``i`` lies over weft ``j``."""
    n_warp, n_weft = over.shape
    size = float(texels)
    sx, sy = size / n_warp, size / n_weft
    a_w, a_f = 0.45 * sx, 0.45 * sy                     # half-widths: small gaps between neighbours
    b = 0.16 * min(sx, sy)                              # half-height
    amp = 1.05 * b                                      # crossing: centres 2.1 b apart
    k_per = 16                                          # centreline points per crossing
    b_ = _Builder()

    def profile(levels, count):
        """Periodic smooth height through ``levels`` at the crossing centres ``(j + 0.5) / count``."""
        s = (np.arange(count * k_per + 1) + 0.5 * k_per) / (count * k_per)     # starts at a crossing centre
        pos = s * count - 0.5
        j0 = np.floor(pos).astype(np.int64)
        f = pos - j0
        f = f * f * (3 - 2 * f)
        z = levels[j0 % count] * (1 - f) + levels[(j0 + 1) % count] * f
        return s, z

    for i in range(n_warp):
        s, z = profile(np.where(over[i], amp, -amp), n_weft)
        centre = np.stack([np.full_like(s, (i + 0.5) * sx), s * size, z], axis=1)
        b_.yarn(centre, a_w, b, warp_rgb, tau=tau, ks=ks, expo=expo, twist_deg=twist)
    for j in range(n_weft):
        s, z = profile(np.where(over[:, j], -amp, amp), n_warp)
        centre = np.stack([s * size, np.full_like(s, (j + 0.5) * sy), z], axis=1)
        b_.yarn(centre, a_f, b, weft_rgb, tau=tau, ks=ks, expo=expo, twist_deg=twist)
    b_.backing(size, -amp - 1.6 * b, (0.08, 0.08, 0.08))
    return b_.geometry(texels)


def _knit(texels: int, wales: int = 2, courses: int = 2) -> TileGeometry:
    size = float(texels)
    lx, ly = size / wales, size / courses
    k_per = 48
    t = 2 * np.pi * np.arange(wales * k_per + 1) / k_per
    radius = 0.17 * lx
    colours = [(0.55, 0.08, 0.07), (0.70, 0.64, 0.52)]
    b_ = _Builder()
    for k in range(courses):
        x = (t + 0.75 * np.sin(2 * t)) / (2 * np.pi) * lx
        y = (k + 0.5) * ly + 0.6 * ly * np.cos(t)
        z = 0.12 * lx * (np.cos(2 * t) + 1.0) + radius
        b_.yarn(np.stack([x, y, z], axis=1), radius, radius, colours[k % 2], tau=0.4, ks=0.12, expo=6.0,
                twist_deg=35.0, plies=2, around=10)
    b_.backing(size, -0.2 * radius, (0.06, 0.06, 0.06))
    return b_.geometry(texels)


def yarn_geometry(material: str, texels: int) -> TileGeometry:
    """The :class:`TileGeometry` of yarn material ``material`` (one of :data:`YARN_MATERIALS`) at ``texels`` per
    side (texel units)."""
    if material == "twill":
        i, j = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
        return _weave(texels, ((i - j) % 4) < 2, (0.05, 0.08, 0.20), (0.62, 0.58, 0.50), tau=0.3, ks=0.15,
                      expo=12.0, twist=25.0)
    if material == "plain":
        i, j = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
        return _weave(texels, ((i + j) % 2) == 0, (0.12, 0.35, 0.15), (0.35, 0.55, 0.20), tau=0.35, ks=0.12,
                      expo=10.0, twist=20.0)
    if material == "knit":
        return _knit(texels)
    raise ValueError(f"unknown yarn material {material!r}; known: {', '.join(YARN_MATERIALS)}")
