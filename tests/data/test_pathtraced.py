"""Path-traced yarn materials on Mitsuba 3: variant choice, tiling, energy, determinism, the cache, the CLI, and the
heightfield cross-check.  Every test that needs Mitsuba skips with the reason when it is not installed."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest

from btfbench.data.directions import from_vectors, sph_to_vec
from btfbench.data.synthetic import mitsuba_backend
from btfbench.data.synthetic.pathtrace import PathSettings, PathTracer, ShadePoint, TileGeometry

REASON = mitsuba_backend.mitsuba_reason()
needs_mitsuba = pytest.mark.skipif(REASON is not None, reason=REASON or "")

#: A few directions (tangent frame): normal, oblique, grazing.
FEW = from_vectors(sph_to_vec([0.0, 45.0, 75.0], [0.0, 100.0, 220.0]), "few")


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("BTFBENCH_PATHTRACED_CACHE", str(tmp_path / "pathtraced-cache"))


def _planes(texels, layers):
    """Horizontal planes ``[(z, albedo, tau), ...]`` as one periodic tile (Lambertian, two-sided)."""
    n = float(texels)
    verts, faces, rho, tau = [], [], [], []
    for k, (z, a, t) in enumerate(layers):
        verts += [[0, 0, z], [n, 0, z], [n, n, z], [0, n, z]]
        faces += [[4 * k, 4 * k + 1, 4 * k + 2], [4 * k, 4 * k + 2, 4 * k + 3]]
        rho += [a, a]
        tau += [t, t]
    faces = np.asarray(faces)
    rho, tau = np.asarray(rho, float), np.asarray(tau, float)

    def shade(face, b1, b2, points):
        p = len(face)
        up = np.tile([0.0, 0.0, 1.0], (p, 1))
        return ShadePoint(n=up, ng=up.copy(), albedo=np.repeat(rho[face][:, None], 3, axis=1), tau=tau[face],
                          ks=np.zeros(p), expo=np.ones(p), tangent=np.tile([1.0, 0.0, 0.0], (p, 1)))

    return TileGeometry(texels=texels, vertices=np.asarray(verts, float), faces=faces,
                        z_top=max(z for z, _, _ in layers), shade=shade, replicas=2)


def _tracer(geo, lights, fused=True, seed=0, **settings):
    intersector = mitsuba_backend.MeshIntersector(*geo.replicated())
    return PathTracer(geo, lights, PathSettings(**settings), intersector, seed=seed, fused=fused)


def test_without_mitsuba_the_reason_and_a_usage_error(monkeypatch, capsys):
    """Without an importable mitsuba: one reason line naming the extra, and ``btfbench generate yarn_*`` fails as a
    usage error before any work (no output written)."""
    from btfbench.cli import main

    monkeypatch.setitem(sys.modules, "mitsuba", None)  # import mitsuba raises ImportError
    reason = mitsuba_backend.mitsuba_reason()
    assert reason is not None and "btfbench" not in reason.split(";")[0] and ".[mitsuba]" in reason
    code = main(["generate", "yarn_twill", "-o", os.devnull + "-never", "--texels", "8"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "yarn_twill" in err[0] and "mitsuba" in err[0]
    assert not os.path.exists(os.devnull + "-never")


def test_spp_only_for_path_traced_materials():
    from btfbench.data.synthetic import prepare

    with pytest.raises(ValueError, match="spp applies to the path-traced"):
        prepare("flat", 8, spp=4)


@needs_mitsuba
def test_variant_is_the_fastest_that_works_and_recorded():
    variant = mitsuba_backend.select_variant()
    record = mitsuba_backend.variant_record()
    assert variant in mitsuba_backend.VARIANTS and record["variant"] == variant
    library = mitsuba_backend.llvm_library()
    if library is not None and mitsuba_backend._llvm_works(library):
        assert variant == "llvm_ad_rgb" and record["llvm"] == library
    else:
        assert variant == "scalar_rgb"


@needs_mitsuba
@pytest.mark.parametrize("fused", [True, False])
def test_lambertian_plane_gives_exposure_albedo_cos(fused):
    """A Lambertian plane of albedo 0.5: BTF = X rho cos(theta_l) for every view (the generator's convention),
    exactly (nothing is random on a plane: every path leaves after its first vertex)."""
    lights = FEW.vectors
    tracer = _tracer(_planes(4, [(0.0, 0.5, 0.0)]), lights, fused=fused, spp=2, max_depth=3, exposure=1.4)
    for i, v in enumerate(FEW.vectors):
        rf = tracer.render_view(v, i)
        np.testing.assert_allclose(rf, np.broadcast_to(1.4 * 0.5 * lights[:, 2, None, None, None], rf.shape),
                                   rtol=2e-5)


@needs_mitsuba
def test_translucent_sheet_over_backing_matches_the_series():
    """A translucent Lambertian sheet (albedo rho, translucency tau) just above a backing of albedo rho_b: the light
    reflected up is ``cos_l [(1 - tau) rho + (tau rho)^2 rho_b / (1 - (1 - tau) rho rho_b)]`` (all the bounces
    between the two planes); the path tracer agrees within 4 standard errors of its texel mean at 64 spp."""
    rho, tau, rho_b = 0.8, 0.5, 0.6
    lights = FEW.vectors
    tracer = _tracer(_planes(4, [(0.0, rho_b, 0.0), (0.05, rho, tau)]), lights, spp=64, max_depth=24,
                     rr_depth=4, exposure=1.0)
    rf = tracer.render_view(FEW.vectors[1], 1)[..., 0]                                      # [L, 4, 4]
    expected = lights[:, 2] * ((1 - tau) * rho + (tau * rho) ** 2 * rho_b / (1 - (1 - tau) * rho * rho_b))
    mean, stderr = rf.mean(axis=(1, 2)), rf.std(axis=(1, 2)) / 4.0
    # Each texel is already a mean of 64 paths; 16 texels give the standard error of the tile's mean.
    assert np.all(np.abs(mean - expected) <= 4 * stderr + 2e-3), (mean, expected, stderr)
    # The multiple-bounce term is a sizeable part of it (so the test sees the bounces).
    assert np.all(expected - lights[:, 2] * (1 - tau) * rho > 0.1 * expected)


@needs_mitsuba
def test_fused_and_numpy_next_event_estimation_agree():
    from btfbench.data.synthetic.yarns import yarn_geometry

    geo = yarn_geometry("knit", 8)
    kw = dict(spp=2, max_depth=3)
    a = _tracer(geo, FEW.vectors, fused=True, **kw)
    b = _tracer(geo, FEW.vectors, fused=False, **kw)
    for i, v in enumerate(FEW.vectors):
        np.testing.assert_allclose(a.render_view(v, i), b.render_view(v, i), rtol=1e-3, atol=1e-4)


def test_yarn_centrelines_are_periodic(monkeypatch):
    """Every yarn tube ends where its copy in the next tile begins (last ring = first ring + one tile)."""
    from btfbench.data.synthetic import yarns

    original = yarns._Builder.yarn
    for material in yarns.YARN_MATERIALS:
        built = []

        def spy(self, centre, *args, **kwargs):
            built.append(np.asarray(centre))
            return original(self, centre, *args, **kwargs)

        monkeypatch.setattr(yarns._Builder, "yarn", spy)
        geo = yarns.yarn_geometry(material, 16)
        assert built and geo.z_top > 0
        for c in built:
            jump = c[-1] - c[0]
            assert np.allclose(jump[2], 0.0, atol=1e-9)
            assert np.allclose(sorted(np.abs(jump[:2])), [0.0, 16.0], atol=1e-9), (material, jump)


@needs_mitsuba
@pytest.mark.parametrize("material", ["twill", "knit"])
def test_tile_edges_continue_each_other(material):
    """Rendering the tile with the camera moved by half a tile gives the tile rolled by half: the texels on either
    side of the tile's edges (now in the middle) are neighbours in one continuous rendering."""
    from btfbench.data.synthetic.yarns import yarn_geometry

    geo = yarn_geometry(material, 8)
    shifted = dataclasses.replace(geo, camera_offset=geo.camera_offset + 4.0)
    kw = dict(spp=1, max_depth=1, jitter=False)
    ta, tb = _tracer(geo, FEW.vectors, **kw), _tracer(shifted, FEW.vectors, **kw)
    for i, v in enumerate(FEW.vectors):
        a, b = ta.render_view(v, i), tb.render_view(v, i)
        rolled = np.roll(a, (-4, -4), axis=(1, 2))
        # Texels whose camera ray grazes a silhouette may differ by float rounding of the shifted origin.
        close = np.isclose(b, rolled, rtol=1e-3, atol=1e-3).all(axis=-1)
        assert close.mean() > 0.97, (material, i, close.mean())
        assert a.max() > 0.05


@needs_mitsuba
def test_generate_small_tile_provenance_seed_and_cache(tmp_path):
    """An 8 x 8 tile at a few directions through :func:`generate`: shape, finite positive values, the provenance
    (scene, variant, spp, seed), the same seed gives the same BTF (from the cache and rendered again), another seed
    another one."""
    from btfbench.data.synthetic import generate
    from btfbench.data.synthetic.pathtraced import cache_path, path_settings

    kw = dict(light_sampling=FEW, view_sampling=FEW, spp=4)
    btf = generate("yarn_knit", 8, seed=3, **kw)
    assert btf.data.shape == (3, 3, 8, 8, 3) and np.isfinite(btf.data).all() and btf.data.mean() > 0.01
    pt = btf.meta["pathtrace"]
    assert pt["variant"] == mitsuba_backend.select_variant() and pt["spp"] == 4 and pt["seed"] == 3
    assert pt["scene"]["material"] == "yarn_knit" and pt["scene"]["triangles"] > 1000
    path = cache_path("yarn_knit", 8, FEW, FEW, 3, path_settings(4))
    assert path.is_dir() and str(tmp_path) in str(path)
    again = generate("yarn_knit", 8, seed=3, **kw)                  # from the cache
    fresh = generate("yarn_knit", 8, seed=3, cache=False, **kw)     # rendered again
    other = generate("yarn_knit", 8, seed=4, cache=False, **kw)
    assert np.array_equal(btf.data, again.data) and np.array_equal(btf.data, fresh.data)
    assert not np.array_equal(btf.data, other.data)


@needs_mitsuba
@pytest.mark.slow
def test_cli_generate_writes_the_native_format(tmp_path):
    from btfbench.cli import main
    from btfbench.data.io import load_native

    out = tmp_path / "knit.btfn"
    assert main(["generate", "yarn_knit", "-o", str(out), "--texels", "8", "--spp", "1", "--quiet"]) == 0
    btf = load_native(out, verify=True)
    assert btf.data.shape == (81, 81, 8, 8, 3) and btf.meta["pathtrace"]["spp"] == 1
    assert btf.meta["pathtrace"]["scene"]["geometry"].endswith(":knit")


@needs_mitsuba
@pytest.mark.slow
def test_scalar_variant_gives_the_same_values():
    """The scalar_rgb fallback (one Python call per ray) renders what the selected variant renders."""
    script = (
        "import numpy as np, sys\n"
        "from btfbench.data.synthetic.yarns import yarn_geometry\n"
        "from btfbench.data.synthetic.pathtrace import PathTracer, PathSettings\n"
        "from btfbench.data.synthetic.mitsuba_backend import MeshIntersector\n"
        "from btfbench.data.directions import sph_to_vec\n"
        "geo = yarn_geometry('plain', 4)\n"
        "l = sph_to_vec([0.0, 60.0], [0.0, 45.0])\n"
        "t = PathTracer(geo, l, PathSettings(spp=1, max_depth=2), MeshIntersector(*geo.replicated()))\n"
        "np.save(sys.argv[1], t.render_view(sph_to_vec(30.0, 10.0), 0))\n"
        "print(t.intersector.variant)\n")
    out = {}
    for variant in ("scalar_rgb", None):
        env = dict(os.environ)
        env.pop("BTFBENCH_MITSUBA_VARIANT", None)
        if variant:
            env["BTFBENCH_MITSUBA_VARIANT"] = variant
        target = os.path.join(os.environ["BTFBENCH_PATHTRACED_CACHE"] + f"-{variant}.npy")
        os.makedirs(os.path.dirname(target), exist_ok=True)
        run = subprocess.run([sys.executable, "-c", script, target], env=env, capture_output=True, text=True,
                             timeout=300)
        assert run.returncode == 0, run.stderr
        out[run.stdout.strip()] = np.load(target)
    assert "scalar_rgb" in out
    values = list(out.values())
    np.testing.assert_allclose(values[0], values[-1], rtol=1e-3, atol=1e-4)


@needs_mitsuba
def test_cross_check_direct_light_agrees_with_the_generator():
    """corduroy at 16^2, a few directions: Mitsuba (exact mesh intersections, exact shadow rays from the texel
    centres interpolated as the generator does) and btfbench's renderer (ray marching, interpolated shadow maps),
    direct light only, agree to a mean |dY| of 0.002 at normal view (these inputs give 0.0003) and 0.006 over all
    (0.0027); the exposure left out (1 instead of 1.4) would be off by 0.06."""
    from btfbench.data.synthetic.crosscheck import cross_check

    c = cross_check("corduroy", 16, FEW.vectors, FEW.vectors)
    assert c.mitsuba.shape == c.reference.shape == (3, 3, 16, 16, 3)
    assert c.abs_dy[0].mean() < 0.002 and c.mean_abs_dy < 0.006, (c.abs_dy[0].mean(), c.mean_abs_dy)
    assert c.mean_y > 0.1


def test_pathtraced_config_validates():
    """experiments/pathtraced.toml (Table 1 on the yarn materials) passes the config checks and names them."""
    from btfbench.experiments.config import load_config

    cfg = load_config("pathtraced")
    synthetic = {m.synthetic for m in cfg.materials}
    assert {"yarn_twill", "yarn_knit"} <= synthetic and {"corduroy", "knitted_wool", "proposte"} <= synthetic
