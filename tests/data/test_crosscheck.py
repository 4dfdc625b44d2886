"""The heightfield cross-check's shadow models: texel-centre shadow rays against the generator's ray march and an
analytic wall, the generator's shadow model against exact shadows from the visible point, and the camera footprint's
noise.  Every test skips with the reason when Mitsuba is not installed."""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.colour import luminance
from btfbench.data.directions import from_vectors, get_sampling, sph_to_vec
from btfbench.data.synthetic import mitsuba_backend

REASON = mitsuba_backend.mitsuba_reason()
pytestmark = pytest.mark.skipif(REASON is not None, reason=REASON or "")

#: A few directions (tangent frame): normal, oblique, grazing.
FEW = from_vectors(sph_to_vec([0.0, 45.0, 75.0], [0.0, 100.0, 220.0]), "few")


def _wall(n=16, height=3.5):
    """A wall along y: texel columns x = 0, 1 at ``height`` texels, the rest a floor at 0 (bilinear between)."""
    from btfbench.data.synthetic.surfaces import Surface

    h = np.zeros((n, n))
    h[:, :2] = height
    return Surface(h, np.full((n, n, 3), 0.5), np.zeros((n, n)), np.ones((n, n)))


def test_texel_visibility_and_the_generators_march_match_an_analytic_wall():
    """Under a 45 deg light the floor point x is shadowed where the ray reaches the wall's top edge below its height
    3.5: towards -x (wall top at x = 1) the floor x = 2, 3, 4 ((x - 1) < 3.5), towards +x (the next tile's wall at
    x = 16) x = 13, 14, 15; every other texel centre is lit.  Mitsuba's exact shadow rays and the generator's march
    give that map exactly."""
    from btfbench.data.synthetic.crosscheck import heightfield_geometry, texel_visibility
    from btfbench.data.synthetic.render import light_visibility

    surf = _wall()
    s = np.sqrt(0.5)
    lights = np.array([[-s, 0.0, s], [s, 0.0, s], [0.0, 0.0, 1.0]])
    expected = np.ones((3, 16, 16))
    expected[0][:, [2, 3, 4]] = 0
    expected[1][:, [13, 14, 15]] = 0
    intersector = mitsuba_backend.MeshIntersector(*heightfield_geometry(surf).replicated())
    np.testing.assert_array_equal(texel_visibility(surf, intersector, lights), expected)
    np.testing.assert_array_equal(light_visibility(surf.height, lights), expected)


def test_flat_material_both_shadow_models_equal_the_generator():
    """On the zero-depth control nothing is shadowed and the visible point is the texel: texel-centre and
    point shadows give the same Mitsuba rendering, equal to the generator's to float precision."""
    from btfbench.data.synthetic.crosscheck import cross_check

    a = cross_check("flat", 8, FEW.vectors, FEW.vectors, shadows="texel")
    b = cross_check("flat", 8, FEW.vectors, FEW.vectors, shadows="point")
    np.testing.assert_allclose(a.mitsuba, b.mitsuba, rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.mitsuba, a.reference, rtol=0, atol=1e-3)
    assert a.mean_y > 0.3


def test_proposte_agrees_with_the_generator_under_its_shadow_model():
    """proposte at 32^2, three views x 81 lights: with the generator's shadow model (exact shadow rays from the
    texel centres, interpolated) Mitsuba agrees to a mean |dY| under 0.01 (these inputs give 0.0062); exact shadows
    from the visible point differ by more than 0.015 (0.0197): that gap is the generator's shadow-map interpolation,
    not its ray queries."""
    from btfbench.data.synthetic.crosscheck import cross_check

    lights = get_sampling("ubo2003").vectors
    texel = cross_check("proposte", 32, FEW.vectors, lights, shadows="texel")
    point = cross_check("proposte", 32, FEW.vectors, lights, shadows="point")
    assert texel.mean_abs_dy < 0.01, texel.mean_abs_dy
    assert point.mean_abs_dy > 0.015, point.mean_abs_dy
    assert texel.shadows == "texel" and point.shadows == "point"


def test_footprint_noise_falls_with_spp_and_the_seed_repeats():
    """Camera rays jittered over the texel: the same path seed gives the same rendering; the seed-to-seed mean |dY|
    falls by about sqrt(4) = 2 from 4 to 16 spp (corduroy 8^2, these inputs: 0.0058 -> 0.0031, a ratio of 1.86)."""
    from btfbench.data.synthetic.crosscheck import cross_check

    noise = []
    for spp in (4, 16):
        a, b, again = (cross_check("corduroy", 8, FEW.vectors, FEW.vectors, spp=spp, footprint=True, path_seed=k)
                       for k in (0, 1, 0))
        np.testing.assert_array_equal(a.mitsuba, again.mitsuba)
        assert a.spp == spp and a.footprint
        noise.append(float(np.abs(luminance(a.mitsuba) - luminance(b.mitsuba)).mean()))
    assert 1.4 < noise[0] / noise[1] < 2.8, noise


def test_cross_check_refuses_an_unknown_shadow_model():
    from btfbench.data.synthetic.crosscheck import cross_check

    with pytest.raises(ValueError, match="shadows must be one of"):
        cross_check("flat", 8, FEW.vectors, FEW.vectors, shadows="soft")
