"""Meshes, frames, cameras and light parsing."""

import argparse

import numpy as np
import pytest

from btfbench.cli.checks import direction, direction_list
from btfbench.gpu.scene import Camera, image_size, lights_from_directions, make_mesh


@pytest.mark.parametrize("scene", ["plane", "sphere", "torus"])
def test_tangent_frame_convention(scene):
    """Unit normals and tangents, tangent = direction of increasing u, N x T = direction of decreasing v."""
    m = make_mesh(scene)
    np.testing.assert_allclose(np.linalg.norm(m.normals, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(m.tangents, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(np.sum(m.normals * m.tangents, 1), 0, atol=1e-12)
    # finite differences along the grid where the position is well defined
    tri = m.indices[len(m.indices) // 3]
    p, uv = m.positions[tri], m.uvs[tri]
    duv = uv[1:] - uv[0]
    dp = p[1:] - p[0]
    dp_du, dp_dv = np.linalg.solve(duv, dp)                   # rows: dP/du, dP/dv
    n, t = m.normals[tri[0]], m.tangents[tri[0]]
    assert np.dot(dp_du, t) > 0.9 * np.linalg.norm(dp_du)
    assert np.dot(-dp_dv, np.cross(n, t)) > 0.9 * np.linalg.norm(dp_dv)


def test_camera_projection_centres_the_origin_and_rays_agree():
    cam = Camera(60.0, 30.0, distance=4.0)
    clip = cam.view_projection(aspect=1.5) @ np.array([0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(clip[:2] / clip[3], 0.0, atol=1e-12)
    origin, d = cam.rays(3, 3)
    np.testing.assert_allclose(d[1, 1], -cam.direction, atol=1e-12)
    # a ray through a pixel centre projects back onto that pixel's NDC
    origin, d = cam.rays(6, 4)
    p = origin + 2.5 * d[0, 5]
    c = cam.view_projection(aspect=1.5) @ np.append(p, 1.0)
    np.testing.assert_allclose(c[:2] / c[3], [(5.5 / 6) * 2 - 1, 1 - (0.5 / 4) * 2], atol=1e-9)


def test_parsing():
    assert image_size(512) == (512, 512) and image_size("1920x1080") == (1920, 1080)
    with pytest.raises(ValueError, match="not N or WxH"):
        image_size("big")
    assert direction()("30,45") == (30.0, 45.0)  # parsed once, at the command line
    with pytest.raises(argparse.ArgumentTypeError, match="THETA,PHI"):
        direction()("30")
    assert direction_list()("0,0; 45,90") == ((0.0, 0.0), (45.0, 90.0))
    lights = lights_from_directions(direction_list()("0,0;45,90"), point=True, distance=2.0)
    np.testing.assert_allclose(lights[0].position, [0, 0, 2], atol=1e-12)
    np.testing.assert_allclose(lights[1].intensity, 4.0)


def test_material_tiling_gives_square_texels_at_the_density_and_seamless_wraps():
    import math

    from btfbench.gpu.scene import MATERIAL_DENSITY, SURFACE_EXTENT, material_tiling, tiling_pair

    assert material_tiling("plane", (64, 64)) == (1.0, 1.0)
    assert material_tiling("sphere", (64, 64)) == (4.0, 2.0) == material_tiling("torus", (64, 64))
    for texels in [(8, 8), (32, 64), (64, 64), (256, 256)]:
        tu, tv = material_tiling("sphere", texels)
        assert tu == round(tu) >= 1                                  # the u seam wraps
        lu, lv = SURFACE_EXTENT["sphere"]
        assert math.isclose(lu / (tu * texels[1]), lv / (tv * texels[0]))   # square texels
        tu, tv = material_tiling("torus", texels)
        assert tu == round(tu) >= 1 and tv == round(tv) >= 1        # the torus wraps both ways
    # the density: 64 texels along u at 40 per unit on the 2 pi equator
    assert material_tiling("sphere", (64, 64), density=MATERIAL_DENSITY) == (round(2 * math.pi * 40 / 64), 2.0)
    assert tiling_pair(2) == (2.0, 2.0) and tiling_pair((3, 1.5)) == (3.0, 1.5)
    for bad in (0, -1, (1, 0), (1, 2, 3), float("nan")):
        with pytest.raises(ValueError, match="tiling"):
            tiling_pair(bad)
    with pytest.raises(ValueError, match="unknown scene"):
        material_tiling("cube", (8, 8))
