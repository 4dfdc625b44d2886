"""Scenes, meshes, cameras and lights for the BTF renderer.

World frame: right-handed, z up.  Every mesh carries per-vertex positions, normals, tangents and uvs; the
tangent frame used for shading is x = tangent (direction of increasing u), z = normal, y = z cross x, which
points towards *decreasing* v.  Texture row 0 (v = 0) is the top row of a BTF image, so y is "up" in the
image, as in the measured data's frame (btfbench.data.directions).

Scenes:
* ``plane``: the measured sample itself, the unit square in z = 0 seen *rectified* and orthographically: the
  frame is filled with the sample, pixel (row i, column j) shows texel (i, j) when the size equals the
  sample's, and the view direction is the same constant vector at every pixel, (theta, phi) of the camera in
  the sample's frame -- exactly how a measured BTF image is stored.  This is the scene to compare with data.
* ``sphere`` (radius 1) and ``torus`` (radii 1 and 0.4, curvature in two directions): perspective camera at
  ``distance`` in direction (theta, phi) looking at the origin, z up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from btfbench.data.directions import sph_to_vec

__all__ = ["image_size", "Mesh", "Camera", "Light", "SCENES", "make_mesh", "plane_mesh", "sphere_mesh", "torus_mesh",
           "TORUS_RADII", "lights_from_directions", "tiling_pair", "material_tiling",
           "SURFACE_EXTENT", "MATERIAL_DENSITY"]

TORUS_RADII = (1.0, 0.4)


def image_size(size) -> tuple[int, int]:
    """``(width, height)`` from an int (square), a ``(width, height)`` pair or a ``"WxH"`` string."""
    if isinstance(size, str):
        parts = size.lower().split("x")
        try:
            dims = [int(p) for p in parts]
        except ValueError:
            raise ValueError(f"image size {size!r} is not N or WxH") from None
        size = dims[0] if len(dims) == 1 else tuple(dims)
    if isinstance(size, (int, np.integer)):
        return int(size), int(size)
    w, h = (int(x) for x in size)
    if w < 1 or h < 1:
        raise ValueError(f"image size must be positive, got {w}x{h}")
    return w, h


@dataclass(frozen=True)
class Mesh:
    """Indexed triangles: ``positions``, ``normals``, ``tangents`` ``[N, 3]``, ``uvs`` ``[N, 2]``,
    ``indices`` ``[M, 3]`` (int32)."""

    positions: np.ndarray
    normals: np.ndarray
    tangents: np.ndarray
    uvs: np.ndarray
    indices: np.ndarray

    def interleaved(self) -> np.ndarray:
        """``[N, 11]`` float32 rows ``(position, normal, tangent, uv)`` for a vertex buffer."""
        return np.concatenate([self.positions, self.normals, self.tangents, self.uvs], axis=1).astype(np.float32)


def _grid(nu: int, nv: int):
    u = np.linspace(0.0, 1.0, nu + 1)
    v = np.linspace(0.0, 1.0, nv + 1)
    uu, vv = np.meshgrid(u, v)  # [nv+1, nu+1]
    i = np.arange((nv + 1) * (nu + 1)).reshape(nv + 1, nu + 1)
    a, b, c, d = i[:-1, :-1], i[:-1, 1:], i[1:, :-1], i[1:, 1:]
    tris = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return uu.ravel(), vv.ravel(), tris.astype(np.int32)


def plane_mesh() -> Mesh:
    """The unit square z = 0, x in [-0.5, 0.5] with u, y in [-0.5, 0.5] with 1 - v (v = 0 at the top)."""
    u, v, tris = _grid(1, 1)
    pos = np.stack([u - 0.5, 0.5 - v, np.zeros_like(u)], -1)
    n = np.tile([0.0, 0.0, 1.0], (len(u), 1))
    t = np.tile([1.0, 0.0, 0.0], (len(u), 1))
    return Mesh(pos, n, t, np.stack([u, v], -1), tris)


def sphere_position(u, v):
    """Unit sphere point, normal and tangent at (u, v): phi = 2 pi (u - 1/2) (east), polar angle = pi v
    (v = 0 north).  The texture centre u = 1/2 faces +x, the default camera; the seam is at the back."""
    phi, pol = 2 * np.pi * (np.asarray(u) - 0.5), np.pi * np.asarray(v)
    n = np.stack([np.sin(pol) * np.cos(phi), np.sin(pol) * np.sin(phi), np.cos(pol)], -1)
    t = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], -1)
    return n, n, t


def torus_position(u, v, radii=TORUS_RADII):
    """Torus point, normal, tangent: major angle 2 pi (u - 1/2), tube angle -2 pi (v - 1/2) (so that
    y = N x T = -dP/dv); the texture centre faces +x on the outer equator."""
    big, small = radii
    a, b = 2 * np.pi * (np.asarray(u) - 0.5), -2 * np.pi * (np.asarray(v) - 0.5)
    n = np.stack([np.cos(b) * np.cos(a), np.cos(b) * np.sin(a), np.sin(b)], -1)
    centre = np.stack([big * np.cos(a), big * np.sin(a), np.zeros_like(a)], -1)
    t = np.stack([-np.sin(a), np.cos(a), np.zeros_like(a)], -1)
    return centre + small * n, n, t


def sphere_mesh(segments: int = 96) -> Mesh:
    u, v, tris = _grid(segments, segments // 2)
    p, n, t = sphere_position(u, v)
    return Mesh(p, n, t, np.stack([u, v], -1), tris)


def torus_mesh(segments: int = 128) -> Mesh:
    u, v, tris = _grid(segments, segments // 2)
    p, n, t = torus_position(u, v)
    return Mesh(p, n, t, np.stack([u, v], -1), tris)


SCENES = {"plane": plane_mesh, "sphere": sphere_mesh, "torus": torus_mesh}


def make_mesh(scene: str) -> Mesh:
    try:
        return SCENES[scene]()
    except KeyError:
        raise ValueError(f"unknown scene {scene!r}; known: {sorted(SCENES)}") from None


def tiling_pair(tiling) -> tuple[float, float]:
    """``(along u, along v)`` repetitions from one number (both) or a pair; ``ValueError`` unless positive and
    finite."""
    t = np.broadcast_to(np.asarray(tiling, np.float64), (2,)) if np.ndim(tiling) == 0 else np.asarray(tiling, float)
    if t.shape != (2,) or not np.all(np.isfinite(t)) or not np.all(t > 0):
        raise ValueError(f"tiling must be a positive number or a pair (u, v) of them, got {tiling!r}")
    return float(t[0]), float(t[1])


#: World length of each scene's uv square along u and along v at its reference line (plane: the unit square;
#: sphere: the equator and a meridian of the unit sphere; torus: the tube's centre circle and its cross-section).
SURFACE_EXTENT = {"plane": (1.0, 1.0), "sphere": (2 * np.pi, np.pi),
                  "torus": (2 * np.pi * TORUS_RADII[0], 2 * np.pi * TORUS_RADII[1])}
#: Texels per world unit of :func:`material_tiling` (the unit sphere's radius is 1): at the default camera a
#: 256^2 frame shows about 98 pixels per unit, so a texel covers ~2.4 pixels there (~1.2 at 128^2).
MATERIAL_DENSITY = 40.0


def material_tiling(scene: str, texels: tuple[int, int], density: float = MATERIAL_DENSITY) -> tuple[float, float]:
    """``(along u, along v)`` repetitions of an ``(H, W)`` sample that show it at a realistic scale:
    ``density`` texels per world unit along u, rounded to whole repetitions (>= 1) so the u seam stays
    seamless; along v the sphere (no v seam: v runs pole to pole) takes the repetitions that make texels
    square, the torus (its v wraps) whole ones again.  The plane is the rectified sample itself: ``(1, 1)``.
    A 64^2 sample: sphere ``(4, 2)``, torus ``(4, 2)``."""
    if scene == "plane":
        return 1.0, 1.0
    if scene not in SURFACE_EXTENT:
        raise ValueError(f"unknown scene {scene!r}; known: {sorted(SURFACE_EXTENT)}")
    (lu, lv), (h, w) = SURFACE_EXTENT[scene], texels
    tu = float(max(1, round(lu * density / w)))
    if scene == "sphere":
        return tu, tu * (lv / lu) * (w / h)
    return tu, float(max(1, round(lv * density / h)))


@dataclass(frozen=True)
class Camera:
    """Camera in direction (``theta``, ``phi``) degrees from the origin at ``distance``, vertical ``fov`` degrees.

    For the ``plane`` scene only the direction matters (rectified orthographic view, see module docstring).
    """

    theta: float = 0.0
    phi: float = 0.0
    distance: float = 4.0
    fov: float = 36.0

    @property
    def direction(self) -> np.ndarray:
        """Unit vector from the origin towards the camera ``[3]``."""
        return sph_to_vec(self.theta, self.phi)

    @property
    def eye(self) -> np.ndarray:
        return self.distance * self.direction

    def basis(self):
        """``(right, up, forward)`` unit vectors of the perspective camera (forward looks at the origin)."""
        fwd = -self.direction
        ref = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.999 else np.array([0.0, 1.0, 0.0])
        right = np.cross(fwd, ref)
        right /= np.linalg.norm(right)
        return right, np.cross(right, fwd), fwd

    def view_projection(self, aspect: float = 1.0, near: float = 0.05, far: float = 100.0) -> np.ndarray:
        """``[4, 4]`` world -> clip matrix (perspective, ``fov`` vertical, aspect = width / height), row-major."""
        right, up, fwd = self.basis()
        view = np.eye(4)
        view[0, :3], view[1, :3], view[2, :3] = right, up, -fwd
        view[:3, 3] = -view[:3, :3] @ self.eye
        f = 1.0 / np.tan(np.deg2rad(self.fov) / 2)
        proj = np.zeros((4, 4))
        proj[0, 0], proj[1, 1] = f / aspect, f
        proj[2, 2], proj[2, 3] = (far + near) / (near - far), 2 * far * near / (near - far)
        proj[3, 2] = -1.0
        return proj @ view

    def rays(self, width: int, height: int | None = None):
        """Ray origin ``[3]`` and unit directions ``[height, width, 3]`` per pixel centre (row 0 = top)."""
        height = width if height is None else height
        right, up, fwd = self.basis()
        cx = ((np.arange(width) + 0.5) / width * 2 - 1) * width / height
        cy = (np.arange(height) + 0.5) / height * 2 - 1
        x, y = np.meshgrid(cx, -cy)
        h = np.tan(np.deg2rad(self.fov) / 2)
        d = fwd + h * x[..., None] * right + h * y[..., None] * up
        return self.eye, d / np.linalg.norm(d, axis=-1, keepdims=True)


@dataclass(frozen=True)
class Light:
    """A directional light (``position`` None; ``direction`` towards the light) or a point light.

    ``intensity``: RGB.  Directional: irradiance at normal incidence.  Point: radiant intensity, the
    irradiance at distance d falls off as intensity / d^2.
    """

    direction: np.ndarray | None = None
    position: np.ndarray | None = None
    intensity: np.ndarray = field(default_factory=lambda: np.ones(3))

    @staticmethod
    def directional(theta: float, phi: float, intensity=1.0) -> "Light":
        return Light(direction=sph_to_vec(theta, phi), intensity=np.broadcast_to(np.asarray(intensity, float), (3,)))

    @staticmethod
    def point(position, intensity=1.0) -> "Light":
        rgb = np.broadcast_to(np.asarray(intensity, float), (3,))
        return Light(position=np.asarray(position, float), intensity=rgb)

    def packed(self) -> tuple[np.ndarray, np.ndarray]:
        """``(xyzw, rgb)``: w = 0 direction for directional lights, w = 1 position for point lights."""
        if self.position is not None:
            return np.append(self.position, 1.0), np.asarray(self.intensity, float)
        return np.append(self.direction, 0.0), np.asarray(self.intensity, float)


def lights_from_directions(directions, point: bool = False, distance: float = 3.0) -> list[Light]:
    """``((theta, phi), ...)`` (degrees, tangent frame of the scene: z up) -> lights of intensity 1.  Point lights
    sit at ``distance`` in that direction with intensity ``distance^2`` so that the irradiance at the origin is
    1, as for a directional light.  The command line parses the directions (``btfbench.cli.checks.direction_list``)."""
    out = []
    for theta, phi in directions:
        if point:
            out.append(Light.point(distance * sph_to_vec(theta, phi), distance ** 2))
        else:
            out.append(Light.directional(theta, phi))
    return out
