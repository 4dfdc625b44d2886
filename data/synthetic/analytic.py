"""Analytic synthetic materials with known parameters in the pinned model layouts (regression tests).

* ``flat``: Lambertian plane, ``RGB = albedo * cos(theta_l) = albedo * l_z`` for every view;
  ``truth["albedo"]`` ``[H, W, 3]``.
* ``klobe``: per-texel, per-view k-lobe reflectance fields (paper eq. 1), pinned layout
  ``truth["lobes"]`` ``[V, H, W, k, 4] = (a, b, c, n)``, ``Y(l) = sum_i max(a lx + b ly + c lz, 0) ** n``,
  ``RGB = Y * truth["colour"]`` with ``colour`` ``[H, W, 3]``, ``Y(colour) = 1``.
* ``lafortune``: per-texel Lafortune BRDFs (McAllister et al. 2002), pinned layout ``truth["rho_d"]``
  ``[H, W, 1]``, ``truth["lobes"]`` ``[H, W, k, 5] = (rho_s, Cx, Cy, Cz, n)``,
  ``Y(l, v) = rho_d + sum_i rho_s max(Cx lx vx + Cy ly vy + Cz lz vz, 0) ** n``, ``RGB = Y * colour``.

Parameters are chosen well conditioned for fitting: exponents 2..40, lobe axes well inside the hemisphere
(at most 50 deg from the normal), spatially smooth variation (low-frequency periodic noise), values in
[0, 1]-ish.
"""

from __future__ import annotations

import numpy as np

from btfbench.data.colour import luminance
from btfbench.data.directions import sph_to_vec
from btfbench.data.synthetic.surfaces import _grid, periodic_noise

__all__ = ["klobe_truth", "lafortune_truth", "klobe_luminance", "lafortune_luminance", "unit_colour"]


def _smooth01(rng, u, v) -> np.ndarray:
    """Smooth tileable field in [0, 1] (a logistic squash of unit-variance low-frequency noise)."""
    return 1.0 / (1.0 + np.exp(-1.5 * periodic_noise(rng, u, v, fmax=3, falloff=1.5)))


def unit_colour(rng, n: int) -> np.ndarray:
    """``[N, N, 3]`` smooth chromatic colour with luminance exactly 1 (the paper's per-texel colour)."""
    u, v = _grid(n)
    rgb = 0.25 + 0.6 * np.stack([_smooth01(rng, u, v) for _ in range(3)], axis=-1)
    return rgb / luminance(rgb)[..., None].astype(np.float64)


def klobe_truth(rng, n: int, views: np.ndarray, k: int = 2) -> dict[str, np.ndarray]:
    """Known k-lobe parameters ``lobes`` ``[V, N, N, k, 4]`` (float32) and ``colour`` ``[N, N, 3]``.

    Lobe 0: broad (n 2..6, amplitude 0.25..0.45) within 20 deg of the normal.  Lobe 1: glossy (n 10..40,
    amplitude 0.2..0.5) around the view's mirror direction, its polar angle capped at 50 deg.  Further
    lobes (k = 3, 4): medium (n 4..20, amplitude 0.05..0.15) at fixed tilts of 35 deg.  A lobe with
    amplitude A, exponent n and unit axis d is stored as ``(a, b, c) = A ** (1/n) * d`` so that its peak
    value is A.
    """
    if not 1 <= k <= 4:
        raise ValueError(f"klobe needs 1..4 lobes, got {k}")
    u, v = _grid(n)
    f = [_smooth01(rng, u, v) for _ in range(8)]
    views = np.asarray(views, dtype=np.float64)
    lobes = np.zeros((len(views), n, n, k, 4))

    def put(i, amp, expo, axis):  # axis [V or 1, N, N, 3]
        lobes[..., i, :3] = (amp ** (1.0 / expo))[..., None] * axis
        lobes[..., i, 3] = expo

    tilt0 = sph_to_vec(20.0 * f[0], 360.0 * f[1])[None]
    put(0, 0.25 + 0.2 * f[2], 2.0 + 4.0 * f[3], np.broadcast_to(tilt0, (len(views), n, n, 3)))
    if k >= 2:
        vt = np.rad2deg(np.arccos(np.clip(views[:, 2], -1, 1)))
        vp = np.rad2deg(np.arctan2(views[:, 1], views[:, 0]))
        theta = np.minimum(vt, 50.0)[:, None, None] * (0.8 + 0.2 * f[4])[None]
        phi = (vp + 180.0)[:, None, None] + 15.0 * (f[5] - 0.5)[None]
        put(1, 0.2 + 0.3 * f[6], 10.0 + 30.0 * f[7], sph_to_vec(theta, phi))
    for i in range(2, k):
        g = [_smooth01(rng, u, v) for _ in range(2)]
        axis = np.broadcast_to(sph_to_vec(np.full_like(g[0], 35.0), 90.0 * i + 30 * g[0])[None], (len(views), n, n, 3))
        put(i, 0.05 + 0.1 * g[1], 4.0 + 16.0 * g[0], axis)
    return {"lobes": lobes.astype(np.float32), "colour": unit_colour(rng, n).astype(np.float32)}


def klobe_luminance(lobes_v: np.ndarray, lights: np.ndarray) -> np.ndarray:
    """Eq. 1 for one view: ``lobes_v`` ``[N, N, k, 4]``, ``lights`` ``[L, 3]`` -> ``[L, N, N]``."""
    lobes_v = np.asarray(lobes_v, dtype=np.float64)
    dots = np.einsum("lc,yxkc->lyxk", lights, lobes_v[..., :3]).clip(0, None)
    return (dots ** lobes_v[None, ..., 3]).sum(axis=-1)


def lafortune_truth(rng, n: int, k: int = 2) -> dict[str, np.ndarray]:
    """Known Lafortune parameters ``rho_d`` ``[N, N, 1]``, ``lobes`` ``[N, N, k, 5]``, ``colour``.

    Lobe 0: forward-specular, ``Cx = Cy = -c_xy`` (0.8..1.0), ``Cz`` 0.8..1.0, n 8..40, rho_s 0.2..0.5.
    Lobe 1: retro-reflective, ``Cx = Cy = +0.5..0.7``, ``Cz`` 0.6..0.8, n 2..8, rho_s 0.1..0.25.
    Lobes 2, 3: off-specular with anisotropic ``Cx != Cy``, n 3..12, rho_s 0.05..0.1.  rho_d 0.05..0.25.
    """
    if not 1 <= k <= 4:
        raise ValueError(f"lafortune needs 1..4 lobes, got {k}")
    u, v = _grid(n)
    f = [_smooth01(rng, u, v) for _ in range(4 * k + 1)]
    lobes = np.zeros((n, n, k, 5))
    specs = [
        lambda a, b, c, d: (0.2 + 0.3 * a, -(0.8 + 0.2 * b), -(0.8 + 0.2 * b), 0.8 + 0.2 * c, 8 + 32 * d),
        lambda a, b, c, d: (0.1 + 0.15 * a, 0.5 + 0.2 * b, 0.5 + 0.2 * b, 0.6 + 0.2 * c, 2 + 6 * d),
        lambda a, b, c, d: (0.05 + 0.05 * a, -(0.9 * b + 0.1), -0.3 * c, 0.7 + 0.1 * c, 3 + 9 * d),
        lambda a, b, c, d: (0.05 + 0.05 * a, -0.3 * c, -(0.9 * b + 0.1), 0.7 + 0.1 * c, 3 + 9 * d),
    ]
    for i in range(k):
        lobes[:, :, i] = np.stack(specs[i](*f[4 * i:4 * i + 4]), axis=-1)
    rho_d = (0.05 + 0.2 * f[4 * k])[..., None]
    return {"rho_d": rho_d.astype(np.float32), "lobes": lobes.astype(np.float32),
            "colour": unit_colour(rng, n).astype(np.float32)}


def lafortune_luminance(rho_d: np.ndarray, lobes: np.ndarray, lights: np.ndarray, view) -> np.ndarray:
    """Lafortune BTF luminance for one view ``[3]``: ``rho_d`` ``[N, N, 1]``, ``lobes`` ``[N, N, k, 5]``,
    ``lights`` ``[L, 3]`` -> ``[L, N, N]``: the BRDF ``rho_d + sum_i rho_s,i max(C_i . (l * v), 0)^n_i`` times
    the light's cosine ``max(lz, 0)`` (BTF values include the foreshortening; McAllister et al. 2002 fit BRDF
    values).  Written independently of ``btfbench.models.lafortune``."""
    lobes = np.asarray(lobes, dtype=np.float64)
    lv = np.asarray(lights, dtype=np.float64) * np.asarray(view, dtype=np.float64)[None]   # [L, 3]
    dots = np.einsum("lc,yxkc->lyxk", lv, lobes[..., 1:4]).clip(0, None)
    specular = (lobes[None, ..., 0] * dots ** lobes[None, ..., 4]).sum(-1)
    brdf = np.asarray(rho_d, dtype=np.float64)[None, ..., 0] + specular
    return brdf * np.maximum(np.asarray(lights, dtype=np.float64)[:, 2], 0.0)[:, None, None]
