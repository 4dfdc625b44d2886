"""The heightfield generator per point (:mod:`btfbench.data.synthetic.pointwise`) against the generator itself."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.directions import Sampling, sph_to_vec
from btfbench.data.synthetic import heightfield
from btfbench.data.synthetic.pointwise import PointwiseRenderer, visibility_at, visible_points_at
from btfbench.data.synthetic.render import (HeightfieldRenderer, RenderSettings, light_visibility, march_step,
                                            visible_point_map)

N = 16
#: A few base lights keep the generator's light-only work small.
BASE = Sampling(name="five", theta=np.array([0.0, 30.0, 45.0, 60.0, 75.0]),
                phi=np.array([0.0, 90.0, 200.0, 300.0, 20.0]))


def _grid(n=N):
    ys, xs = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    return xs.ravel(), ys.ravel()


@pytest.fixture(scope="module", params=["corduroy", "proposte"])
def surf(request):
    return heightfield(request.param, N, 0)


@pytest.mark.parametrize("view", [(0, 0), (45, 30), (75, 200)])
def test_visible_points_equal_the_generator_for_one_view(surf, view):
    v = sph_to_vec(*view)
    step = march_step(RenderSettings(), N)
    x, y = _grid()
    expect = visible_point_map(surf.height, v, step=step).reshape(-1, 2)
    got = visible_points_at(surf.height, x, y, np.broadcast_to(v, (N * N, 3)), step)
    np.testing.assert_allclose(got, expect, rtol=0, atol=1e-9)       # the same march; lookups agree to 1e-14


def test_visibility_equals_the_generators_shadow_maps(surf):
    dirs = sph_to_vec(np.array([30.0, 60.0, 80.0]), np.array([10.0, 120.0, 250.0]))
    maps = light_visibility(surf.height, dirs, step=0.35)
    x, y = _grid()
    for d, m in zip(dirs, maps):
        np.testing.assert_array_equal(visibility_at(surf.height, x, y, np.broadcast_to(d, (N * N, 3))), m.ravel())


@pytest.mark.parametrize("view, light", [((60, 30), (50, 200)), ((75, 100), (78, 10)), ((0, 0), (0, 0))])
def test_radiance_at_an_exact_light_is_the_generator(surf, view, light):
    v, l = sph_to_vec(*view), sph_to_vec(*light)
    expect = HeightfieldRenderer(surf, l[None]).render_view(v)[0].reshape(-1, 3)
    renderer = PointwiseRenderer(surf, base_lights=BASE)
    renderer.exact_light(l)
    x, y = _grid()
    np.testing.assert_allclose(renderer.radiance(x, y, v, l), expect, rtol=0, atol=1e-6)


def test_radiance_at_a_base_light_is_the_generator_and_interpolates_between(surf):
    renderer = PointwiseRenderer(surf, base_lights=BASE)
    x, y = _grid()
    v = sph_to_vec(40, 15)
    l = BASE.vectors[2]
    expect = HeightfieldRenderer(surf, l[None]).render_view(v)[0].reshape(-1, 3)
    np.testing.assert_allclose(renderer.radiance(x, y, v, l), expect, rtol=0, atol=1e-6)
    # between base lights only the tile-blur terms are interpolated: not equal to the generator, and off by less
    # than those terms themselves (5 base lights are coarse; the data's 81 lights interpolate them more closely)
    l_off = sph_to_vec(52, 230)
    exact = HeightfieldRenderer(surf, l_off[None]).render_view(v)[0].reshape(-1, 3)
    diff = np.abs(renderer.radiance(x, y, v, l_off) - exact)
    renderer.exact_light(l_off)
    blur_terms = renderer._exact[next(iter(renderer._exact))]
    assert 0 < diff.mean() < 0.2 * exact.mean()
    assert diff.mean() < RenderSettings().exposure * np.abs(blur_terms).mean() * 2


def test_per_point_directions_and_light_below_the_horizon(surf):
    renderer = PointwiseRenderer(surf, base_lights=BASE)
    x, y = np.array([3.0, 3.0, 7.5]), np.array([5.0, 5.0, 2.25])
    views = sph_to_vec(np.array([20.0, 70.0, 89.9]), np.array([0.0, 90.0, 45.0]))
    lights = np.array([sph_to_vec(30, 0), [0.6, 0.0, -0.8], sph_to_vec(60, 180)])
    rgb = renderer.radiance(x, y, views, lights)
    assert rgb.shape == (3, 3) and np.all(np.isfinite(rgb))
    np.testing.assert_array_equal(rgb[1], 0.0)
    single = renderer.radiance(x[:1], y[:1], views[0], lights[0])
    np.testing.assert_allclose(single[0], rgb[0], atol=1e-7)
