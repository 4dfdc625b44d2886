"""Tests of the synthetic BTF generator: determinism, ranges, and the physics measured on the output.

Small sizes throughout (8^2..32^2 texels, reduced samplings); depth materials alias below 32^2, so the
physics is measured at 32^2.  The PTM fits here are a plain numpy least-squares, independent of models/ptm.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.colour import luminance
from btfbench.data.directions import Sampling, from_vectors, sph_to_vec
from btfbench.data.synthetic import (DEPTH_MATERIALS, MATERIALS, PATH_TRACED_MATERIALS, generate, generate_to,
                                      heightfield, visible_points)

#: A reduced ring sampling (theta 0..75, 25 directions) for the cheap tests.
SMALL = from_vectors(sph_to_vec(np.repeat([0, 30, 50, 75], [1, 6, 8, 10]),
                                np.concatenate([[0], np.arange(6) * 60, np.arange(8) * 45, np.arange(10) * 36])),
                     name="small25")


def _rings(name, ring_theta, ring_counts) -> Sampling:
    theta = np.repeat(ring_theta, ring_counts).astype(float)
    phi = np.concatenate([np.arange(c) * 360.0 / c for c in ring_counts])
    return Sampling(name=name, theta=theta, phi=phi, ring_theta=np.asarray(ring_theta, float),
                    ring_counts=np.asarray(ring_counts), ring_offsets=np.zeros(len(ring_counts)))


#: A UBO2003-like ring sampling with fewer azimuths (45 directions, rings theta 0..75 step 15).
RINGS45 = _rings("rings45", [0, 15, 30, 45, 60, 75], [1, 4, 8, 8, 12, 12])


@pytest.fixture(scope="module")
def full32():
    """Every depth material and flat at 32^2 texels under RINGS45 x RINGS45 (a few seconds)."""
    return {m: generate(m, texels=32, sampling=RINGS45, seed=3) for m in DEPTH_MATERIALS + ("flat",)}


# --- basics -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("material", [m for m in MATERIALS if m not in PATH_TRACED_MATERIALS])
def test_deterministic_shapes_and_range(material):
    a = generate(material, texels=16, sampling=SMALL, seed=1)
    b = generate(material, texels=16, sampling=SMALL, seed=1)
    c = generate(material, texels=16, sampling=SMALL, seed=2)
    assert a.data.shape == (25, 25, 16, 16, 3)
    assert a.data.dtype == np.float32
    np.testing.assert_array_equal(a.data, b.data)
    assert np.abs(a.data - c.data).mean() > 1e-3
    assert np.isfinite(a.data).all()
    assert a.data.min() >= 0.0
    y = luminance(a.data)
    assert 0.05 < y.mean() < 0.4, y.mean()
    assert y.max() < 1.5, y.max()


def test_light_and_view_sampling_overrides():
    lights = from_vectors(sph_to_vec([0, 40, 70], [0, 90, 200]), name="three")
    btf = generate("corduroy", texels=8, sampling=SMALL, light_sampling=lights, seed=0)
    assert btf.data.shape == (25, 3, 8, 8, 3)
    assert btf.light_sampling is lights and btf.view_sampling is SMALL


def test_unknown_material_and_sizes_raise():
    with pytest.raises(ValueError, match="unknown material"):
        generate("velvet", texels=8)
    with pytest.raises(ValueError, match="texels"):
        generate("flat", texels=4)
    with pytest.raises(ValueError, match="generate_to"):
        generate("flat", texels=256)


def test_generate_to_streams_the_same_values(tmp_path):
    from btfbench.data.io.native import load_native

    path = generate_to(tmp_path / "cord", "corduroy", texels=16, sampling=SMALL, seed=4)
    on_disk = load_native(path)
    mem = generate("corduroy", texels=16, sampling=SMALL, seed=4)
    np.testing.assert_array_equal(np.asarray(on_disk.data), mem.data)
    np.testing.assert_array_equal(on_disk.truth["height"], mem.truth["height"])


def test_geometry_is_resolution_independent():
    """The same seed gives the same material at every (well-resolved) resolution: depth in tile units."""
    for m in DEPTH_MATERIALS:
        d64, d128 = heightfield(m, 64, seed=0).depth / 64, heightfield(m, 128, seed=0).depth / 128
        assert abs(d64 - d128) < 0.03 * d128, (m, d64, d128)


# --- physics ----------------------------------------------------------------------------------------------
def _normals(height):
    gx = (np.roll(height, -1, 1) - np.roll(height, 1, 1)) * 0.5
    gy = (np.roll(height, -1, 0) - np.roll(height, 1, 0)) * 0.5
    n = np.stack([-gx, -gy, np.ones_like(height)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def shadow_fraction_by_ring(btf) -> dict[float, float]:
    """Fraction of lit-facing texels (top view) darker than half their unshadowed cosine falloff,
    ``Y < 0.5 * exposure * Y(albedo) max(n . l, 0)``, per light ring theta (normal from the stored height)."""
    top = btf.view_sampling.find(0, 0)
    y = luminance(btf.data[top])                                              # [L, H, W]
    height = btf.truth.get("height", np.zeros(y.shape[1:]))
    exposure = btf.meta.get("render_settings", {}).get("exposure", 1.0)
    cosine = np.einsum("lc,yxc->lyx", btf.lights, _normals(height)).clip(0)
    ref = exposure * luminance(btf.truth["albedo"])[None] * cosine
    facing = ref > 0.03
    dark = facing & (y < 0.5 * ref)
    out = {}
    for t in np.unique(btf.light_sampling.theta):
        sel = btf.light_sampling.theta == t
        out[float(t)] = float(dark[sel].sum() / max(facing[sel].sum(), 1))
    return out


@pytest.mark.parametrize("material", DEPTH_MATERIALS)
def test_cast_shadows_grow_with_light_theta(full32, material):
    frac = shadow_fraction_by_ring(full32[material])
    assert frac[0.0] < 0.05, frac
    assert frac[75.0] > frac[45.0] > frac[15.0], frac
    assert frac[75.0] > 0.1, frac


def test_flat_has_no_cast_shadows(full32):
    assert max(shadow_fraction_by_ring(full32["flat"]).values()) == 0.0
    btf = full32["flat"]
    expected = btf.truth["albedo"][None, None] * btf.lights[None, :, 2, None, None, None]
    np.testing.assert_allclose(btf.data, np.broadcast_to(expected, btf.data.shape), atol=1e-6)


@pytest.mark.parametrize("material", DEPTH_MATERIALS)
def test_parallax_moves_the_visible_point(material):
    n = 16
    grid = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="xy"), -1).astype(float)
    at0 = visible_points(material, (0.0, 0.0), texels=n, seed=0)
    np.testing.assert_allclose(at0, grid, atol=1e-9)
    for phi in (0.0, 90.0, 225.0):
        at75 = visible_points(material, (75.0, phi), texels=n, seed=0)
        shift = np.linalg.norm(at75 - grid, axis=-1)
        assert shift.mean() > 1.0, (phi, shift.mean())
        # The point moves away from the camera: along -v in the tangent plane.
        v = sph_to_vec(75.0, phi)[:2]
        assert (((at75 - grid) @ v) <= 1e-9).all()
    # Masking: at a grazing view fewer distinct surface points are seen than at the top view.
    at75 = visible_points(material, (75.0, 0.0), texels=n, seed=0)
    distinct = len(np.unique(np.round(at75 % n, 0).reshape(-1, 2), axis=0))
    assert distinct < n * n


def test_flat_visible_point_does_not_move():
    n = 16
    grid = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="xy"), -1).astype(float)
    np.testing.assert_allclose(visible_points("flat", (75.0, 30.0), texels=n), grid, atol=1e-12)


def _biquadratic_error(y, dirs) -> float:
    """Mean abs error of a least-squares biquadratic in (dx, dy) fitted to each column set.

    ``y``: ``[F, S, P]`` F fields, S samples (directions ``dirs`` ``[S, 3]``), P texels."""
    u, v = dirs[:, 0], dirs[:, 1]
    a = np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], axis=1)         # [S, 6]
    pinv = np.linalg.pinv(a)
    coeffs = np.einsum("ks,fsp->fkp", pinv, y)
    return float(np.abs(np.einsum("sk,fkp->fsp", a, coeffs) - y).mean())


def ptm_rf_lf_errors(btf) -> tuple[float, float]:
    """(reflectance-field PTM error, light-field PTM error), mean abs luminance over all samples."""
    y = luminance(btf.data).reshape(btf.n_views, btf.n_lights, -1)            # [V, L, P]
    rf = _biquadratic_error(y, btf.lights)                                     # per view, over lights
    lf = _biquadratic_error(y.transpose(1, 0, 2), btf.views)                   # per light, over views
    return rf, lf


@pytest.mark.parametrize("material", DEPTH_MATERIALS)
def test_reflectance_fields_fit_a_ptm_better_than_light_fields(full32, material):
    rf, lf = ptm_rf_lf_errors(full32[material])
    assert rf < 0.85 * lf, (rf, lf)


def test_flat_has_no_rf_advantage(full32):
    rf, lf = ptm_rf_lf_errors(full32["flat"])
    assert rf < 0.02 and lf < 0.02, (rf, lf)
    assert abs(rf - lf) < 0.02


def ring_roughness(series, sampling) -> np.ndarray:
    """Mean abs successive (cyclic) difference along each ring (theta > 0) of ``series`` ``[S, P]``
    normalised by the texel's mean; averaged over rings -> ``[P]``."""
    s = series / series.mean(axis=0, keepdims=True)
    rings = [np.flatnonzero(sampling.ring_index() == r) for r in range(1, len(sampling.ring_counts))]
    return np.mean([np.abs(np.roll(s[idx], -1, axis=0) - s[idx]).mean(axis=0) for idx in rings], axis=0)


def test_energy_light_series_smoother_than_view_series(full32):
    """Paper section 4.1 / fig. 3 on corduroy: E_l (sum over views) is smoother than E_v (sum over lights)."""
    btf = full32["corduroy"]
    assert btf.light_sampling.is_ring and btf.view_sampling.is_ring
    y = luminance(btf.data).reshape(btf.n_views, btf.n_lights, -1)
    e_l, e_v = y.sum(axis=0), y.sum(axis=1)                                   # [L, P], [V, P]
    r_l, r_v = ring_roughness(e_l, btf.light_sampling), ring_roughness(e_v, btf.view_sampling)
    assert r_l.mean() < 0.8 * r_v.mean(), (r_l.mean(), r_v.mean())
    assert (r_l < r_v).mean() > 0.7


# --- analytic materials -----------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [1, 2, 3])
def test_klobe_reproduces_its_truth(k):
    btf = generate("klobe", texels=16, sampling=SMALL, seed=5, lobes=k)
    lobes, colour = btf.truth["lobes"].astype(np.float64), btf.truth["colour"].astype(np.float64)
    assert lobes.shape == (25, 16, 16, k, 4) and colour.shape == (16, 16, 3)
    np.testing.assert_allclose(luminance(colour.astype(np.float32)), 1.0, atol=1e-5)
    l = btf.lights
    dots = np.maximum(np.einsum("lc,vyxkc->vlyxk", l, lobes[..., :3]), 0.0)
    y = (dots ** lobes[:, None, ..., 3]).sum(-1)
    np.testing.assert_allclose(btf.data, y[..., None] * colour, atol=1e-5)
    assert lobes[..., 3].min() >= 2.0 and lobes[..., 3].max() <= 40.0


@pytest.mark.parametrize("k", [1, 2, 4])
def test_lafortune_reproduces_its_truth(k):
    btf = generate("lafortune", texels=16, sampling=SMALL, seed=6, lobes=k)
    rho_d, lobes = btf.truth["rho_d"].astype(np.float64), btf.truth["lobes"].astype(np.float64)
    colour = btf.truth["colour"].astype(np.float64)
    assert rho_d.shape == (16, 16, 1) and lobes.shape == (16, 16, k, 5)
    lv = btf.lights[None, :, :] * btf.views[:, None, :]                        # [V, L, 3]
    dots = np.maximum(np.einsum("vlc,yxkc->vlyxk", lv, lobes[..., 1:4]), 0.0)
    brdf = rho_d[None, None, ..., 0] + (lobes[..., 0] * dots ** lobes[..., 4]).sum(-1)
    y = brdf * np.maximum(btf.lights[None, :, 2], 0.0)[..., None, None]        # BTF value: times cos(theta_l)
    np.testing.assert_allclose(btf.data, y[..., None] * colour, atol=1e-5)


def test_klobe_truth_is_well_conditioned():
    lobes = generate("klobe", texels=16, sampling=SMALL, seed=7, lobes=4).truth["lobes"].astype(np.float64)
    axis = lobes[..., :3] / np.linalg.norm(lobes[..., :3], axis=-1, keepdims=True)
    assert axis[..., 2].min() >= np.cos(np.deg2rad(50.0)) - 1e-6
    peak = np.linalg.norm(lobes[..., :3], axis=-1) ** lobes[..., 3]
    assert peak.min() > 0.04 and peak.max() < 0.55
    assert 2.0 <= lobes[..., 3].min() and lobes[..., 3].max() <= 40.0
    # Spatially smooth: neighbouring texels differ far less than the parameter range.
    assert np.abs(np.diff(lobes[..., 3], axis=2)).mean() < 0.1 * np.ptp(lobes[..., 3])


def test_generate_to_float16_keeps_truth(tmp_path):
    from btfbench.data.io.native import load_native

    path = generate_to(tmp_path / "kl", "klobe", texels=8, sampling=SMALL, seed=1, dtype="float16")
    btf = load_native(path)
    assert btf.data.dtype == np.float16
    mem = generate("klobe", texels=8, sampling=SMALL, seed=1)
    np.testing.assert_array_equal(btf.truth["lobes"], mem.truth["lobes"])
    np.testing.assert_allclose(np.asarray(btf.data, np.float32), mem.data, atol=2e-3)


# --- the renderer's fast paths against the plain formulas they replace (same values, bit for bit) ----------------


def _plain_bilinear(maps, x, y):
    n_y, n_x = maps.shape[-2:]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0).astype(maps.dtype), (y - y0).astype(maps.dtype)
    ix0, iy0 = x0.astype(np.int64) % n_x, y0.astype(np.int64) % n_y
    ix1, iy1 = (ix0 + 1) % n_x, (iy0 + 1) % n_y
    flat = maps.reshape(maps.shape[:-2] + (n_y * n_x,))
    return ((flat[..., iy0 * n_x + ix0] * (1 - fx) + flat[..., iy0 * n_x + ix1] * fx) * (1 - fy)
            + (flat[..., iy1 * n_x + ix0] * (1 - fx) + flat[..., iy1 * n_x + ix1] * fx) * fy)


def _plain_visibility(height, directions, step, eps=0.05):
    """Every point marched every step until no ray is below the top (the renderer marches the candidates only)."""
    n = height.shape[0]
    ys, xs = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64), indexing="ij")
    xs, ys, h0, hmax = xs.ravel(), ys.ravel(), height.ravel(), height.max()
    out = np.ones((len(directions), n * n), np.float32)
    for i, d in enumerate(directions):
        rho = np.hypot(d[0], d[1])
        if rho < 1e-9 or d[2] <= 0:
            out[i] = 1.0 if d[2] > 0 else 0.0
            continue
        rise, dx, dy = d[2] / rho, d[0] / rho, d[1] / rho
        lit = np.ones(n * n, bool)
        for k in range(1, int(np.ceil((hmax - height.min()) / rise / step)) + 2):
            ray_z = h0 + k * step * rise
            active = ray_z < hmax
            if not active.any():
                break
            lit &= ~(active & (_plain_bilinear(height, xs + k * step * dx, ys + k * step * dy) > ray_z + eps))
        out[i] = lit
    return out.reshape(len(directions), n, n)


@pytest.mark.parametrize("material", sorted(DEPTH_MATERIALS))
def test_shadow_march_and_lookups_equal_the_plain_formulas(material):
    from btfbench.data.synthetic.render import _bilinear, light_visibility

    h = heightfield(material, texels=16, seed=1).height
    rng = np.random.default_rng(0)
    d = rng.normal(size=(40, 3))
    d[:, 2] = np.abs(d[:, 2]) * rng.uniform(0.05, 1.0, 40)  # many grazing directions: long marches
    d = np.concatenate([d / np.linalg.norm(d, axis=1, keepdims=True), [[0, 0, 1.0], [1.0, 0, 0]]])
    vis = light_visibility(h, d, step=0.35)
    assert 0.05 < vis.mean() < 0.99 and np.array_equal(vis, _plain_visibility(h, d, 0.35))
    x, y = rng.uniform(-20, 40, 500), rng.uniform(-20, 40, 500)
    for maps in (h, rng.random((3, 4, 16, 16)).astype(np.float32)):
        got, want = _bilinear(maps, x, y), _plain_bilinear(maps, x, y)
        assert got.dtype == want.dtype and np.array_equal(got, want)
