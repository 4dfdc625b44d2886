"""View/light interpolation cube maps against the analytic 4-nearest weights (paper 5.4)."""

import numpy as np
import pytest

from btfbench.data.directions import nearest4, sph_to_vec, ubo2003, ubo2014
from btfbench.gpu.program import SHADER_DIR
from btfbench.gpu.cubemap import cube_directions, cube_lookup, cube_texels, direction_to_cube, interpolation_cubemaps


def _dense(ids, w, n):
    out = np.zeros(ids.shape[:-1] + (n,))
    flat = out.reshape(-1, n)
    rows = np.repeat(np.arange(flat.shape[0]), 4)
    np.add.at(flat, (rows, ids.reshape(-1)), w.reshape(-1))
    return flat.reshape(out.shape)


@pytest.mark.parametrize("sampling", [ubo2003(), ubo2014()], ids=["ubo2003", "ubo2014"])
def test_weights_sum_to_one_in_every_texel_and_ids_are_integers(sampling):
    maps = interpolation_cubemaps(sampling, 32)
    w = np.concatenate([maps[0][..., 1::2], maps[1][..., 1::2]], -1)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-6)
    assert np.all(w >= 0)
    ids = np.concatenate([maps[0][..., 0::2], maps[1][..., 0::2]], -1)
    assert np.all(ids == np.round(ids)) and ids.min() >= 0 and ids.max() < len(sampling)


def test_texel_centres_store_nearest4_except_snapped_texels():
    s = ubo2003()
    r = 16
    maps = interpolation_cubemaps(s, r, snap=False)
    ids, w = nearest4(s, cube_directions(r).reshape(-1, 3))
    got_ids = np.stack([maps[0][..., 0], maps[0][..., 2], maps[1][..., 0], maps[1][..., 2]], -1).reshape(-1, 4)
    got_w = np.stack([maps[0][..., 1], maps[0][..., 3], maps[1][..., 1], maps[1][..., 3]], -1).reshape(-1, 4)
    assert np.array_equal(got_ids, ids)
    np.testing.assert_allclose(got_w, w, atol=1e-7)


def test_measured_directions_are_exact():
    """The texel containing a measured direction holds it alone, so measured views render the data."""
    s = ubo2003()
    maps = interpolation_cubemaps(s, 64)
    ids, w = cube_lookup(maps, s.vectors)
    assert np.array_equal(ids[:, 0], np.arange(len(s)))
    np.testing.assert_array_equal(w, np.tile([1.0, 0, 0, 0], (len(s), 1)))
    # the pole sits on the corner of 4 texels of +Z: all four hold it
    assert sorted({(f, round(u, 6), round(t, 6)) for n, f, u, t in direction_to_cube(s.vectors[:1])}) == [(4, 0.5, 0.5)]


def test_cpu_sampler_model_picks_the_texel_whose_centre_is_given():
    r = 8
    d = cube_directions(r).reshape(-1, 3)
    face, row, col = cube_texels(d, r)
    expect = np.indices((6, r, r)).reshape(3, -1)
    assert np.array_equal(np.stack([face, row, col]), expect)


def test_lookup_error_is_bounded_by_the_resolution(rng):
    """Dense-weight L1 error of the cube map vs exact nearest4 falls ~ 1/R (bilinear weights are Lipschitz)."""
    s = ubo2003()
    theta = np.rad2deg(np.arccos(rng.uniform(0.02, 1.0, 4000)))
    d = sph_to_vec(theta, rng.uniform(0, 360, 4000))
    exact = _dense(*nearest4(s, d), len(s))
    errors = []
    for r in (32, 64, 128):
        got = _dense(*cube_lookup(interpolation_cubemaps(s, r), d), len(s))
        errors.append(np.abs(got - exact).sum(-1))
    means = [e.mean() for e in errors]
    # half a texel is at most ~ (pi / 2) / R rad; the steepest bilinear weight changes by 1 per 15 deg ring gap
    # or per azimuth step at the 15 deg ring (60 deg * sin 15 = 15.5 deg of arc): slope <= 4 / 15 deg per
    # unit angle over the four weights.
    for r, e in zip((32, 64, 128), errors):
        bound = 4 * np.rad2deg(np.pi / 2 / r) / 15.0
        assert np.percentile(e, 99) <= bound, (r, np.percentile(e, 99), bound)
    assert means[1] < 0.65 * means[0] and means[2] < 0.65 * means[1]


@pytest.mark.gl
def test_gl_sampler_reads_what_the_tables_hold(gl, rng):
    """Sample the view cube maps in a shader at random directions: ids equal, weights within the cube-map
    resolution error of the analytic nearest4, sum 1."""
    import moderngl

    s = ubo2003()
    r = 64
    maps = interpolation_cubemaps(s, r)
    n = 4096
    theta = np.rad2deg(np.arccos(rng.uniform(-0.2, 1.0, n)))   # some below the horizon: folded
    d = sph_to_vec(theta, rng.uniform(0, 360, n)).astype(np.float32)
    cubes = [gl.texture_cube((r, r), 4, np.ascontiguousarray(m), dtype="f4") for m in maps]
    for c in cubes:
        c.filter = (moderngl.NEAREST, moderngl.NEAREST)
    dirs = gl.texture((64, n // 64), 4, np.concatenate([d, np.zeros((n, 1), np.float32)], 1), dtype="f4")
    dirs.filter = (moderngl.NEAREST, moderngl.NEAREST)

    prog = gl.program(
        vertex_shader="#version 450 core\nin vec2 p; void main() { gl_Position = vec4(p, 0, 1); }",
        fragment_shader="#version 450 core\n" + (SHADER_DIR / "view_interp.glsl").read_text() + """
        uniform samplerCube a; uniform samplerCube b; uniform sampler2D dirs;
        layout(location = 0) out vec4 o_ids; layout(location = 1) out vec4 o_w;
        void main() { ivec4 ids; vec4 w; interp4(a, b, texelFetch(dirs, ivec2(gl_FragCoord.xy), 0).xyz, ids, w);
                      o_ids = vec4(ids); o_w = w; }""")
    prog["a"].value, prog["b"].value, prog["dirs"].value = 0, 1, 2
    cubes[0].use(0), cubes[1].use(1), dirs.use(2)
    fbo = gl.framebuffer([gl.renderbuffer((64, n // 64), 4, dtype="f4") for _ in range(2)])
    quad = gl.buffer(np.array([-1, -1, 1, -1, -1, 1, 1, 1], np.float32).tobytes())
    vao = gl.vertex_array(prog, [(quad, "2f", "p")])
    fbo.use()
    vao.render(moderngl.TRIANGLE_STRIP)
    ids = np.frombuffer(fbo.read(components=4, attachment=0, dtype="f4"), np.float32).reshape(n, 4)
    w = np.frombuffer(fbo.read(components=4, attachment=1, dtype="f4"), np.float32).reshape(n, 4)
    for obj in (vao, quad, fbo, dirs, prog, *cubes):
        obj.release()
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-6)
    # exactly the texel the CPU sampler model predicts (texel-border ties may differ: allow 0.5 %)
    cpu_ids, cpu_w = cube_lookup(maps, d)
    same = np.all(ids == cpu_ids, axis=1) & np.all(w == cpu_w.astype(np.float32), axis=1)
    assert same.mean() > 0.995
    # against the analytic weights: ids equal where all four weights are clear of 0 (no ambiguity) ...
    exact_ids, exact_w = nearest4(s, d)
    clear = np.all(exact_w > 0.05, axis=1) & ~np.all(w == [1, 0, 0, 0], axis=1)
    assert clear.sum() > 300
    assert np.array_equal(ids[clear].astype(np.int64), exact_ids[clear])
    # ... and the weights within the resolution error
    err = np.abs(_dense(ids.astype(np.int64), w, len(s)) - _dense(exact_ids, exact_w, len(s))).sum(-1)
    assert np.percentile(err, 99) <= 4 * np.rad2deg(np.pi / 2 / r) / 15.0
