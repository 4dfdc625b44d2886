"""Tileable heightfield materials for the synthetic BTF generator (geometry, albedo, specular maps).

Every material is a resolution-independent function on the unit tile ``(u, v) in [0, 1)^2`` (u along the
texture's x axis, v along y), sampled at texel centres ``u = (x + 0.5) / N``; heights are converted to
**texel units** (multiplied by ``N``) so that the geometry -- and therefore shadow lengths and parallax in
texels -- scales with the resolution.  All fields are periodic, so the rendered BTF tiles seamlessly and the
ray marchers of :mod:`btfbench.data.synthetic.render` wrap around the tile.

Random detail comes from :func:`periodic_noise`, a sum of integer-frequency Fourier modes whose coefficients
depend only on the seed (never on ``N``): the same seed gives the same material at every resolution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Surface", "periodic_noise", "surface", "DEPTH_MATERIALS"]


@dataclass(frozen=True)
class Surface:
    """Sampled material maps, ``N x N`` texels, row index = y, column index = x.

    Attributes:
        height: ``[N, N]`` float64 heights in texel units (0 = the lowest point of the material).
        albedo: ``[N, N, 3]`` diffuse albedo, linear Rec.709 RGB in [0, 1].
        specular: ``[N, N]`` Blinn-Phong specular strength k_s (white highlight).
        shininess: ``[N, N]`` Blinn-Phong exponent e.
    """

    height: np.ndarray
    albedo: np.ndarray
    specular: np.ndarray
    shininess: np.ndarray

    @property
    def depth(self) -> float:
        """Peak-to-valley height in texels."""
        return float(self.height.max() - self.height.min())


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Texel-centre tile coordinates ``(u, v)``, each ``[N, N]`` (u varies along axis 1 = x)."""
    c = (np.arange(n) + 0.5) / n
    return np.meshgrid(c, c, indexing="xy")


def periodic_noise(rng: np.random.Generator, u: np.ndarray, v: np.ndarray, fmax: int = 6,
                   falloff: float = 1.0, fx_scale: float = 1.0, fy_scale: float = 1.0) -> np.ndarray:
    """Tileable band-limited noise on the unit tile, zero mean, unit standard deviation.

    ``sum_k a_k cos(2 pi (kx u + ky v) + phi_k)`` over integer frequencies ``|kx|, |ky| <= fmax`` (half plane)
    with amplitude ``|k|^-falloff``; ``fx_scale``/``fy_scale`` (integers) stretch the frequencies along one
    axis (anisotropic fibre detail).  Coefficients are drawn from ``rng`` with a shape fixed by ``fmax`` only,
    so the field is resolution independent.
    """
    k = np.arange(-fmax, fmax + 1)
    kx, ky = np.meshgrid(k, k, indexing="xy")
    keep = (ky > 0) | ((ky == 0) & (kx > 0))
    amp_draw = rng.standard_normal(kx.shape)
    phase_draw = rng.uniform(0, 2 * np.pi, kx.shape)
    kx, ky = kx[keep] * fx_scale, ky[keep] * fy_scale
    amp = amp_draw[keep] * np.hypot(kx / fx_scale, ky / fy_scale) ** -falloff
    phase = phase_draw[keep]
    out = np.zeros_like(u)
    for a, fx, fy, ph in zip(amp, kx, ky, phase):
        out += a * np.cos(2 * np.pi * (fx * u + fy * v) + ph)
    out -= out.mean()
    return out / max(out.std(), 1e-12)


def _wrap(d):
    """Signed periodic difference in [-0.5, 0.5)."""
    return (d + 0.5) % 1.0 - 0.5


def _corduroy(n: int, rng: np.random.Generator) -> Surface:
    """4 parallel wales along y: rounded tops, steep walls, flat groove floors 0.2 wale widths wide and 0.9
    wale widths deep, fine pile lines."""
    u, v = _grid(n)
    wales = 4
    wobble = 0.015 * periodic_noise(rng, u, v, fmax=3)
    s = (u * wales + wobble) % 1.0
    wale = np.clip(1.0 - ((2.0 * s - 1.0) / 0.8) ** 2, 0.0, 1.0) ** 0.4
    pile = periodic_noise(rng, u, v, fmax=6, falloff=0.5, fx_scale=1, fy_scale=4)
    height = (0.9 * wale + 0.03 * pile * wale) / wales
    fibre = periodic_noise(rng, u, v, fmax=8, falloff=0.7)
    base = np.array([0.58, 0.22, 0.11])
    albedo = base * (0.45 + 0.55 * wale)[..., None] * (1.0 + 0.12 * fibre)[..., None]
    specular = 0.05 + 0.20 * wale ** 6
    shininess = np.full_like(u, 14.0)
    return Surface(height * n, np.clip(albedo, 0, 1), specular, shininess)


def _knitted_wool(n: int, rng: np.random.Generator) -> Surface:
    """Stockinette-like interlocking loops: 4 rows of yarn tubes, each a sinusoid (4 loops per row) in
    antiphase with its neighbours so adjacent rows overlap; the upper tube at a crossing alternates."""
    u, v = _grid(n)
    rows, loops = 4, 3
    amp, radius = 0.45 / rows, 0.62 / rows
    fuzz = periodic_noise(rng, u, v, fmax=10, falloff=0.4)
    height = np.zeros_like(u)
    row_id = np.zeros(u.shape, dtype=np.int64)
    along = np.zeros_like(u)
    phase_u = 2 * np.pi * loops * u
    for k in range(rows):
        sign = 1.0 if k % 2 == 0 else -1.0
        centre = (k + 0.5) / rows + sign * amp * np.sin(phase_u)
        slope = sign * amp * 2 * np.pi * loops * np.cos(phase_u)
        d = _wrap(v - centre) / np.sqrt(1.0 + slope ** 2)
        tube = np.sqrt(np.clip(radius ** 2 - d ** 2, 0.0, None))
        lift = 0.3 * radius * (1.0 + sign * np.cos(phase_u)) * 0.5
        h_k = np.where(tube > 0, tube + lift, 0.0)
        top = h_k > height
        height = np.where(top, h_k, height)
        row_id = np.where(top, k, row_id)
        along = np.where(top, d / radius, along)
    height = height * (1.0 + 0.04 * fuzz)
    # Two-colour jacquard: cream stitches in a diamond pattern on deep blue rows.
    loop_idx = np.floor(u * loops * 2).astype(np.int64)
    cream = ((row_id + loop_idx) % 4 == 0)
    blue, white = np.array([0.10, 0.17, 0.45]), np.array([0.70, 0.60, 0.45])
    albedo = np.where(cream[..., None], white, blue)
    ply = 0.85 + 0.15 * np.cos(2 * np.pi * (3 * loops * u + 1.5 * along))
    in_gap = height <= 0
    albedo = albedo * ply[..., None] * (1.0 + 0.10 * fuzz)[..., None]
    albedo = np.where(in_gap[..., None], albedo * 0.35, albedo)
    specular = 0.03 + 0.05 * np.clip(1.0 - np.abs(along), 0, 1)
    shininess = np.full_like(u, 6.0)
    return Surface(height * n, np.clip(albedo, 0, 1), specular, shininess)


def _proposte(n: int, rng: np.random.Generator) -> Surface:
    """Embossed brocade weave: 8 warp x 8 weft threads (gaps of 1/8 thread width) in a 3/1 twill whose
    face (warp- or weft-faced) flips inside a diamond motif, plus an embossed ridge along a large diamond."""
    u, v = _grid(n)
    threads = 8
    i = np.arange(threads)
    ii, jj = np.meshgrid(i, i, indexing="xy")
    twill = ((ii + jj) % 4) != 0
    diamond = (np.abs(ii - 3.5) + np.abs(jj - 3.5)) < 3.6
    warp_over = np.where(diamond, ~twill, twill).astype(np.float64)  # [weft j, warp i]

    def thread_height(across, along, over_table):
        k = np.floor(across * threads).astype(np.int64) % threads
        s = (across * threads) % 1.0
        t = along * threads - 0.5
        j0 = np.floor(t).astype(np.int64)
        f = t - j0
        f = f * f * (3 - 2 * f)
        o = over_table(k, j0 % threads) * (1 - f) + over_table(k, (j0 + 1) % threads) * f
        profile = np.sqrt(np.clip(1.0 - ((2.0 * s - 1.0) / 0.75) ** 2, 0.0, None))
        return (0.25 + 0.75 * o) * profile * 1.0 / threads, profile

    warp_h, warp_p = thread_height(u, v, lambda k, j: warp_over[j, k])
    weft_h, weft_p = thread_height(v, u, lambda k, j: 1.0 - warp_over[k, j])
    warp_top = warp_h >= weft_h
    emboss_field = np.abs(_wrap(u)) + np.abs(_wrap(v))  # diamond distance, periodic
    emboss = 0.6 / threads * np.exp(-((emboss_field - 0.3) / 0.06) ** 2)
    slub = periodic_noise(rng, u, v, fmax=8, falloff=0.6)
    height = np.maximum(warp_h, weft_h) + emboss + 0.01 / threads * slub
    gold, teal = np.array([0.62, 0.40, 0.10]), np.array([0.05, 0.20, 0.22])
    prof = np.where(warp_top, warp_p, weft_p)
    albedo = np.where(warp_top[..., None], gold, teal) * (0.55 + 0.45 * prof)[..., None]
    albedo = albedo * (1.0 + 0.08 * slub)[..., None]
    specular = np.where(warp_top, 0.35, 0.10) * prof
    shininess = np.where(warp_top, 40.0, 15.0)
    return Surface(height * n, np.clip(albedo, 0, 1), specular, shininess)


def _flat_albedo(n: int, rng: np.random.Generator) -> np.ndarray:
    u, v = _grid(n)
    a = np.stack([periodic_noise(rng, u, v, fmax=4) for _ in range(3)], axis=-1)
    return np.clip(0.45 + 0.12 * a, 0.05, 0.95)


def _flat(n: int, rng: np.random.Generator) -> Surface:
    """A plane: zero height, smooth coloured Lambertian albedo, no specular."""
    zeros = np.zeros((n, n))
    return Surface(zeros, _flat_albedo(n, rng), zeros.copy(), np.ones((n, n)))


_BUILDERS = {"corduroy": _corduroy, "knitted_wool": _knitted_wool, "proposte": _proposte, "flat": _flat}

#: Materials rendered from a heightfield by :mod:`btfbench.data.synthetic.render` (``flat`` is the zero-depth control).
DEPTH_MATERIALS = ("corduroy", "knitted_wool", "proposte")


def surface(material: str, texels: int = 64, seed: int = 0) -> Surface:
    """The maps of a heightfield material (``corduroy``, ``knitted_wool``, ``proposte``, ``flat``)."""
    if material not in _BUILDERS:
        raise ValueError(f"no heightfield for material {material!r}; known: {sorted(_BUILDERS)}")
    if not 8 <= int(texels) <= 256:
        raise ValueError(f"texels must be in 8..256, got {texels}")
    # One stream per material so materials with the same seed are independent.
    rng = np.random.default_rng([int(seed), sorted(_BUILDERS).index(material)])
    s = _BUILDERS[material](int(texels), rng)
    h = s.height - s.height.min()
    return Surface(h, s.albedo.astype(np.float64), s.specular.astype(np.float64), s.shininess.astype(np.float64))
