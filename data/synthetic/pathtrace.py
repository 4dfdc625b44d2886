r"""A BTF path tracer: one camera pass per view evaluates every light of the sampling (numpy shading, Mitsuba rays).

Frame and units: tangent space, z = normal of the material's reference plane, texel units (the tile is
``[0, N)^2`` in x and y, periodic).  Lights ``l`` and views ``v`` are unit vectors pointing away from the
surface; lights are directional (delta) sources.

Measurement (the same as the heightfield generator's, :mod:`btfbench.data.synthetic`): the camera is orthographic;
texel ``(y, x)`` is the point ``(x + c, y + c, z_top)`` of the reference plane through the top of the material
(``c`` = :attr:`TileGeometry.camera_offset`), its rays leave along ``-v`` from points jittered uniformly inside the
texel (or from its centre: ``PathSettings.jitter=False``, the heightfield generator's sharp camera).  A BTF value is

    BTF(x, l, v) = X * pi * L_o(x, v)   for a directional light of unit irradiance (normal incidence),

so a Lambertian plane of albedo ``rho`` gives ``X rho cos(theta_l)`` (cosine foreshortening included, albedo
scaling as :mod:`btfbench.data.synthetic`), ``X`` = :attr:`PathSettings.exposure`.

Estimator: for each texel ``spp`` camera paths; at every path vertex ``y_k`` next-event estimation to *each*
light of the view with its own shadow ray:

    BTF_l += X * T_k * f~(y_k; w_o, l) * |n . l| * V(y_k, l)

``T_k`` is the path throughput (independent of the light: the path is sampled from the camera), ``f~ = pi f_r``
the BSDF scaled so that a Lambertian one is its albedo.  Continuation samples a cosine-weighted direction on the
reflection side (probability ``1 - tau``) or the transmission side (``tau``), so ``T_{k+1} = T_k f~(w_o, w_i) /
P(side)``; Russian roulette from depth :attr:`PathSettings.rr_depth` on.  Hits wrap into the central tile (the
geometry is periodic and replicated around it).  Directional lights are delta lights: NEE alone is unbiased.

BSDFs (:class:`ShadePoint`; two-sided, the shading normal is turned to face ``w_o``):

* fibre (``tangent`` given): reflection ``(1 - tau) rho + k_s max(sin_l sin_o - (t.l)(t.o), 0)^e`` (a diffuse term
  plus the Kajiya-Kay cone around the fibre tangent ``t``: the anisotropic highlight of fibres), transmission
  ``tau rho`` (diffuse translucency through the yarn's shell);
* Blinn-Phong (no tangent; the heightfield generator's BRDF): reflection ``rho + k_s max(n.h, 1e-6)^e``,
  ``h = normalize(l + v)``, no transmission.

Cost per view: ``N^2 spp`` camera paths, ``N^2 spp L`` shadow rays per bounce (all lights share the path).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["PathSettings", "ShadePoint", "TileGeometry", "PathTracer", "bsdf_eval"]

# drjit and mitsuba (the optional extra btfbench[mitsuba]) are imported inside the fused kernel's constructor: the
# numpy path, the shading and the geometry types work without them.

#: Ray-origin offsets, texel units: along the geometric normal (to the ray's side) and along the ray itself.  The
#: offset along the ray keeps a ray leaving a concave crease (a vertex shared by a steeper face) from starting
#: under the neighbouring face.
_EPS = 1e-4
_EPS_RAY = 1e-2

#: Without jitter, camera rays start this far (texels) off the texel centre: a ray from a grid point along an axis
#: or a diagonal would run exactly along mesh edges (a heightfield mesh's grid lines), where Embree's intersection
#: may miss both triangles.
_CENTRE_NUDGE = (3.1e-4, 4.7e-4)


@dataclass(frozen=True)
class PathSettings:
    """Knobs of the path tracer.

    spp: camera paths per texel.  max_depth: path vertices that receive next-event estimation (1 = direct
    light only, with shadows).  rr_depth: depth from which Russian roulette may end a path.  exposure: ``X``.
    jitter: box-filtered texel footprint (False: every path through the texel centre).  paths_per_chunk:
    camera paths traced at once (whole texels; bounds the ``[paths, lights]`` arrays).
    """

    spp: int = 64
    max_depth: int = 4
    rr_depth: int = 2
    exposure: float = 1.4
    jitter: bool = True
    paths_per_chunk: int = 8192

    def __post_init__(self):
        if int(self.spp) < 1:
            raise ValueError(f"spp must be >= 1, got {self.spp}")
        if int(self.max_depth) < 1:
            raise ValueError(f"max_depth must be >= 1, got {self.max_depth}")


@dataclass
class ShadePoint:
    """Shading inputs at ``P`` hit points: ``n`` ``[P, 3]`` unit shading normal, ``ng`` ``[P, 3]`` unit geometric
    normal, ``albedo`` ``[P, 3]`` linear RGB, ``tau`` ``[P]`` translucency, ``ks`` ``[P]`` specular strength,
    ``expo`` ``[P]`` lobe exponent, ``tangent`` ``[P, 3]`` unit fibre direction (fibre BSDF) or None
    (Blinn-Phong).  ``corners``: None, or the heightfield generator's interpolated diffuse term, ``(weights [P, 4],
    normals [P, 4, 3], albedo [P, 4, 3], visibility)`` of the four texel centres around each point: the diffuse
    radiance is then ``sum_i w_i V_i rho_i max(n_i . l, 0)`` (the generator interpolates its per-texel irradiance
    maps) instead of ``V rho max(n . l, 0)``, and the shading normal is used as it is (one-sided, as the
    generator's); the numpy path only.  ``visibility``: None (``V``, ``V_i``: the shadow ray from the point
    itself), or ``[P, 4, L]`` 0/1, whether each texel centre sees each light (the generator's cast-shadow model:
    no shadow ray from the point; the lobe is weighted by ``sum_i w_i V_i``)."""

    n: np.ndarray
    ng: np.ndarray
    albedo: np.ndarray
    tau: np.ndarray
    ks: np.ndarray
    expo: np.ndarray
    tangent: np.ndarray | None = None
    corners: tuple | None = None

    def take(self, idx: np.ndarray) -> "ShadePoint":
        return ShadePoint(self.n[idx], self.ng[idx], self.albedo[idx], self.tau[idx], self.ks[idx], self.expo[idx],
                          None if self.tangent is None else self.tangent[idx])


@dataclass
class TileGeometry:
    """A periodic material tile as triangles: ``vertices`` ``[V, 3]`` and ``faces`` ``[F, 3]`` of one tile in
    texel units (x, y in ``[0, N)``, z up, ``z_top`` the highest point), replicated ``replicas`` tiles to each side
    for the ray queries; ``shade(face, b1, b2, points)`` gives the :class:`ShadePoint` at hits on base faces
    ``face`` ``[P]`` with barycentrics ``b1, b2`` ``[P]`` at ``points`` ``[P, 3]`` (wrapped into the tile).
    ``camera_offset``: the texel centre's offset from the integer grid (0.5: texel x covers ``[x, x + 1)``;
    0: texel x is centred on ``x``, the heightfield generator's grid).  ``corners``: ``shade`` fills
    :attr:`ShadePoint.corners` (the numpy path is used)."""

    texels: int
    vertices: np.ndarray
    faces: np.ndarray
    z_top: float
    shade: Callable[..., ShadePoint]
    replicas: int = 2
    camera_offset: float = 0.5
    corners: bool = False

    def replicated(self) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices, faces)`` of the ``(2 r + 1)^2`` copies; face ``k`` of copy ``c`` is ``c F + k``."""
        n, r = float(self.texels), int(self.replicas)
        shifts = [(i * n, j * n, 0.0) for j in range(-r, r + 1) for i in range(-r, r + 1)]
        # The central copy first, so that face indices below F are the base tile's.
        shifts.sort(key=lambda s: (s[0] != 0 or s[1] != 0))
        nv = len(self.vertices)
        verts = np.concatenate([self.vertices + np.asarray(s) for s in shifts])
        faces = np.concatenate([self.faces + c * nv for c in range(len(shifts))])
        return verts, faces

    def face_normals(self) -> np.ndarray:
        """``[F, 3]`` unit geometric normals (right-handed winding)."""
        v = self.vertices
        a, b, c = v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]
        nrm = np.cross(b - a, c - a)
        return nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)


def _dot(a, b):
    return np.einsum("...c,...c->...", a, b)


def bsdf_eval(sp: ShadePoint, wo: np.ndarray, wl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``f~`` of each point for each direction: ``wo`` ``[P, 3]`` (towards the viewer of the vertex), ``wl``
    ``[L, 3]`` (shared by all points) or ``[P, L, 3]``.  ``sp.n`` must already face ``wo``.  Returns
    ``(colour [P, L, 3], cos [P, L])``: the BSDF (see the module docstring) and ``n . wl`` (negative on the
    transmission side)."""
    shared = wl.ndim == 2
    cos_l = sp.n @ wl.T if shared else _dot(sp.n[:, None, :], wl)                        # [P, L]
    refl = cos_l > 0
    diffuse = np.where(refl, (1.0 - sp.tau)[:, None], sp.tau[:, None])                 # [P, L]
    if sp.tangent is None:
        half = (wl[None] if shared else wl) + wo[:, None, :]
        half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-12)
        lobe = np.maximum(_dot(sp.n[:, None, :], half), 1e-6)
    else:
        tl = sp.tangent @ wl.T if shared else _dot(sp.tangent[:, None, :], wl)           # [P, L]
        to = _dot(sp.tangent, wo)[:, None]
        lobe = np.sqrt(np.clip(1.0 - tl * tl, 0.0, 1.0)) * np.sqrt(np.clip(1.0 - to * to, 0.0, 1.0)) - tl * to
        lobe = np.maximum(lobe, 1e-6)
    spec = np.where(refl, sp.ks[:, None] * np.exp(sp.expo[:, None] * np.log(lobe)), 0.0)   # [P, L]
    colour = diffuse[..., None] * sp.albedo[:, None, :] + spec[..., None]
    return colour, cos_l


def _cosine_hemisphere(rng, n: np.ndarray) -> np.ndarray:
    """``[P, 3]`` cosine-weighted directions around unit normals ``n`` ``[P, 3]``."""
    p = len(n)
    u1, u2 = rng.random(p), rng.random(p)
    r, phi = np.sqrt(u1), 2 * np.pi * u2
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(1 - u1, 0.0))], axis=1)
    helper = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    e1 = np.cross(helper, n)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    return local[:, :1] * e1 + local[:, 1:2] * e2 + local[:, 2:3] * n


class _FusedNEE:
    """Next-event estimation to every light as one drjit kernel per bounce (the ``llvm_ad_rgb`` variant): the
    BSDF of :func:`bsdf_eval`, the shadow ray of every (vertex, light) pair and the sum into the accumulator are
    fused, so the ``[P, L]`` work runs on every core without numpy temporaries.  Same values as
    :meth:`PathTracer._nee_numpy` up to float32 rounding."""

    def __init__(self, scene, lights: np.ndarray):
        import drjit as dr
        import mitsuba as mi

        self.dr, self.mi, self.scene = dr, mi, scene
        self.n_lights = len(lights)
        lg = np.ascontiguousarray(lights, dtype=np.float32)
        self.lights = mi.Vector3f(mi.Float(lg[:, 0]), mi.Float(lg[:, 1]), mi.Float(lg[:, 2]))

    def zeros(self, paths: int):
        return self.dr.zeros(self.mi.Float, paths * self.n_lights * 3)

    def _vec(self, a):
        mi = self.mi
        a = np.ascontiguousarray(a, dtype=np.float32)
        return mi.Vector3f(mi.Float(a[:, 0]), mi.Float(a[:, 1]), mi.Float(a[:, 2]))

    def add(self, acc, alive, point, sp: ShadePoint, wo, throughput) -> None:
        """``acc[(alive[p] L + l) 3 + c] +=`` the NEE of vertex ``p`` to light ``l`` (see :meth:`_nee_numpy`)."""
        dr, mi = self.dr, self.mi
        n_l = self.n_lights
        blinn = sp.tangent is None
        idx = dr.arange(mi.UInt32, len(alive) * n_l)
        p = idx // n_l
        li = idx - p * n_l

        def g(x):
            return dr.gather(type(x), x, p)

        pt, ng, n = g(self._vec(point)), g(self._vec(sp.ng)), g(self._vec(sp.n))
        rho, thr, o = g(self._vec(sp.albedo)), g(self._vec(throughput)), g(self._vec(wo))
        tau, ks = g(mi.Float(sp.tau.astype(np.float32))), g(mi.Float(sp.ks.astype(np.float32)))
        expo = g(mi.Float(sp.expo.astype(np.float32)))
        wl = dr.gather(mi.Vector3f, self.lights, li)
        cos_l = dr.dot(n, wl)
        refl = cos_l > 0
        diffuse = dr.select(refl, 1.0 - tau, tau)
        if blinn:
            lobe = dr.dot(n, dr.normalize(wl + o))
        else:
            t = g(self._vec(sp.tangent))
            tl, to = dr.dot(t, wl), dr.dot(t, o)
            lobe = dr.safe_sqrt(1.0 - tl * tl) * dr.safe_sqrt(1.0 - to * to) - tl * to
        lobe = dr.maximum(lobe, 1e-6)
        spec = dr.select(refl, ks * dr.exp(expo * dr.log(lobe)), 0.0)
        weight = (diffuse * rho + spec) * dr.abs(cos_l) * thr
        gs = dr.dot(ng, wl)
        active = ((gs > 0) == refl) & (dr.max(weight) > 0)
        origin = pt + ng * (_EPS * dr.sign(gs)) + wl * _EPS_RAY
        hit = self.scene.ray_test(mi.Ray3f(origin, wl), active)
        keep = active & ~hit
        target = (g(mi.UInt32(alive.astype(np.uint32))) * n_l + li) * 3
        for c in range(3):
            dr.scatter_reduce(dr.ReduceOp.Add, acc, weight[c], target + c, keep)
        dr.eval(acc)


class PathTracer:
    """Renders reflectance fields of a :class:`TileGeometry` for a fixed light set.

    ``intersector``: an object with ``intersect(o, d)`` and ``occluded(o, d)`` on numpy batches (a
    :class:`btfbench.data.synthetic.mitsuba_backend.MeshIntersector` of ``geometry.replicated()``).  With a
    vectorised intersector (``llvm_ad_rgb``) next-event estimation runs as one drjit kernel per bounce
    (:class:`_FusedNEE`) unless ``fused=False`` (the numpy path, also the ``scalar_rgb`` one).
    """

    def __init__(self, geometry: TileGeometry, lights: np.ndarray, settings: PathSettings, intersector,
                 seed: int = 0, fused: bool = True):
        self.geometry, self.settings, self.seed = geometry, settings, int(seed)
        self.lights = np.asarray(lights, dtype=np.float64)
        self.intersector = intersector
        self.n_faces = len(geometry.faces)
        self.face_normals = geometry.face_normals()
        self.rays = 0
        vectorised = getattr(intersector, "vectorised", False) and fused and not geometry.corners
        self._fused = _FusedNEE(intersector.scene, self.lights) if vectorised else None

    def _nee_numpy(self, acc, alive, point, sp, wo, throughput) -> None:
        """Add next-event estimation at ``point`` ``[P, 3]`` to every light into ``acc[alive]`` (numpy)."""
        lights = self.lights
        colour, cos_l = bsdf_eval(sp, wo, lights)
        geo_side = sp.ng @ lights.T                                                   # [P, L]
        if sp.corners is None:
            weight = colour * np.abs(cos_l)[..., None] * throughput[:, None, :]      # [P, L, 3]
            consistent = (geo_side > 0) == (cos_l > 0)
        else:
            w, normals, albedo, corner_vis = sp.corners
            ndl = np.maximum(np.matmul(normals, lights.T), 0.0)                       # [P, 4, L]
            spec = (colour - (1.0 - sp.tau)[:, None, None] * sp.albedo[:, None, :]) * np.maximum(cos_l, 0)[..., None]
            if corner_vis is not None:                                                # the generator's shadows
                wv = corner_vis * w[:, :, None]                                       # [P, 4, L]
                diffuse = np.matmul((wv * ndl).transpose(0, 2, 1), albedo)            # [P, L, 3]
                spec *= wv.sum(axis=1)[..., None]
                acc[alive] += (diffuse + spec) * throughput[:, None, :]
                return
            diffuse = np.matmul((ndl * w[:, :, None]).transpose(0, 2, 1), albedo)
            weight = (diffuse + spec) * throughput[:, None, :]
            # Under a heightfield lies solid material: a shadow ray towards a light behind the hit face starts
            # below it and meets the surface, so the ray alone decides (a test of the face's normal would misjudge
            # points on the mesh's creases, such as the texel centres the sharp camera hits at the normal view).
            consistent = np.ones_like(geo_side, dtype=bool)
        pi, li = np.nonzero(consistent & (weight.max(axis=-1) > 0))
        if pi.size:
            o = point[pi] + _EPS * sp.ng[pi] * np.sign(geo_side[pi, li])[:, None] + _EPS_RAY * lights[li]
            blocked = self.intersector.occluded(o, lights[li])
            self.rays += len(o)
            keep = ~blocked
            acc[alive[pi[keep]], li[keep]] += weight[pi[keep], li[keep]]  # (path, light) pairs are unique

    def render_view(self, view, view_index: int = 0) -> np.ndarray:
        """``RF_v``: ``[L, N, N, 3]`` float32 for unit ``view`` ``[3]``; ``view_index`` seeds the view's paths
        (the same seed and index give the same values)."""
        v = np.asarray(view, dtype=np.float64)
        v = v / np.linalg.norm(v)
        st, n = self.settings, self.geometry.texels
        out = np.empty((n * n, len(self.lights), 3), dtype=np.float64)
        per = max(1, int(st.paths_per_chunk) // int(st.spp))
        for c, t0 in enumerate(range(0, n * n, per)):
            texels = np.arange(t0, min(n * n, t0 + per))
            rng = np.random.default_rng([self.seed, int(view_index), c])
            out[texels] = self._trace(texels, v, rng)
        out *= st.exposure
        return np.ascontiguousarray(out.reshape(n, n, len(self.lights), 3).transpose(2, 0, 1, 3), dtype=np.float32)

    def _trace(self, texels: np.ndarray, v: np.ndarray, rng) -> np.ndarray:
        """Mean over ``spp`` paths of texels ``texels`` ``[T]`` (flat ``y N + x``) -> ``[T, L, 3]``."""
        st, geo = self.settings, self.geometry
        n, spp, lights = geo.texels, int(st.spp), self.lights
        ty, tx = np.divmod(np.repeat(texels, spp), n)
        p_count = len(tx)
        if st.jitter:
            jx, jy = rng.random(p_count) - 0.5, rng.random(p_count) - 0.5
        else:
            jx, jy = np.full(p_count, _CENTRE_NUDGE[0]), np.full(p_count, _CENTRE_NUDGE[1])
        origin = np.stack([tx + geo.camera_offset + jx, ty + geo.camera_offset + jy,
                           np.full(p_count, geo.z_top)], axis=1)
        origin += v * 1e-3  # just above the reference plane (nothing is higher than z_top)
        direction = np.broadcast_to(-v, (p_count, 3)).copy()
        throughput = np.ones((p_count, 3))
        alive = np.arange(p_count)
        acc = np.zeros((p_count, len(lights), 3))
        acc_dr = self._fused.zeros(p_count) if self._fused is not None else None
        for depth in range(int(st.max_depth)):
            if alive.size == 0:
                break
            t, face, b1, b2 = self.intersector.intersect(origin, direction)
            self.rays += len(origin)
            hit = face >= 0
            alive, origin, direction, throughput = alive[hit], origin[hit], direction[hit], throughput[hit]
            t, face, b1, b2 = t[hit], face[hit] % self.n_faces, b1[hit], b2[hit]
            if alive.size == 0:
                break
            point = origin + t[:, None] * direction
            point[:, :2] = np.mod(point[:, :2], n)
            sp = geo.shade(face, b1, b2, point)
            wo = -direction
            side = np.where(_dot(sp.ng, wo) >= 0, 1.0, -1.0)[:, None]       # two-sided: normals face w_o
            sp.ng = sp.ng * side
            if sp.corners is None:
                sp.n = sp.n * np.where(_dot(sp.n, wo) >= 0, 1.0, -1.0)[:, None]
            # Next-event estimation to every light.
            if self._fused is not None:
                self._fused.add(acc_dr, alive, point, sp, wo, throughput)
                self.rays += len(alive) * len(lights)
            else:
                self._nee_numpy(acc, alive, point, sp, wo, throughput)
            if depth + 1 >= int(st.max_depth):
                break
            # Continue the path: reflection (1 - tau) or transmission (tau), cosine-weighted.
            transmit = rng.random(len(alive)) < sp.tau
            wi = _cosine_hemisphere(rng, np.where(transmit[:, None], -sp.n, sp.n))
            p_side = np.where(transmit, sp.tau, 1.0 - sp.tau)
            colour, _ = bsdf_eval(sp, wo, wi[:, None, :])
            throughput = throughput * colour[:, 0, :] / np.maximum(p_side, 1e-12)[:, None]
            gside = _dot(sp.ng, wi)
            ok = (gside > 0) != transmit                                                  # no leaks through the mesh
            if depth + 1 >= int(st.rr_depth):
                q = np.clip(throughput.max(axis=1), 0.05, 0.95)
                ok &= rng.random(len(alive)) < q
                throughput = throughput / q[:, None]
            alive, throughput, wi, gside = alive[ok], throughput[ok], wi[ok], gside[ok]
            origin = point[ok] + _EPS * sp.ng[ok] * np.sign(gside)[:, None] + _EPS_RAY * wi
            direction = wi
        if acc_dr is not None:
            acc += np.array(acc_dr, dtype=np.float64).reshape(acc.shape)
        return acc.reshape(len(texels), spp, len(lights), 3).mean(axis=1)
