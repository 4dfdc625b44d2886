"""Golden images of a few small GL renders (64 x 64, sRGB 8-bit PNGs under tests/gpu/golden/).

On a mismatch the actual, reference and (x8 amplified) difference images are written to
``tests/gpu/_output/`` (gitignored).  Regenerate the references after an intended change with::

    BTFBENCH_REGEN_GOLDEN=1 python -m pytest tests/gpu/test_golden.py

The renders use the nearest-texel filter (the bilinear filter's parity with the CPU reference is in
test_renderer.py).  Tolerance, in 8-bit sRGB counts: mean |diff| <= 0.5 and at most 1 % of the pixels off by
more than 3.  That
absorbs what legitimately differs between llvmpipe and a vendor GPU -- fast exp/log approximations,
silhouette coverage at sub-pixel precision, a cube-map texel chosen on the other side of an exact border --
while any change of the equation, a model hook, a frame convention or the interpolation shows up as a
mean error of many counts.
"""

import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from btfbench.data.colour import srgb_encode
from btfbench.gpu.renderer import GLRenderer
from btfbench.gpu.scene import Camera, Light

pytestmark = pytest.mark.gl

GOLDEN = Path(__file__).parent / "golden"
OUTPUT = Path(__file__).parent / "_output"
REGEN = os.environ.get("BTFBENCH_REGEN_GOLDEN") == "1"

# name -> (model, dtype, scene, camera, lights, tiling)
CASES = {
    "klobe_sphere": ("klobe", "f32", "sphere", Camera(60.0, 30.0), [Light.directional(45.0, 120.0, 0.25)], 2.0),
    "lafortune_torus": ("lafortune", "f32", "torus", Camera(55.0, 200.0, 4.5),
                        [Light.directional(30.0, 250.0, 0.8)], 3.0),
    "ptm_plane": ("ptm", "f32", "plane", Camera(37.0, 75.0), [Light.directional(50.0, 10.0, 0.9)], 2.0),
    "raw_sphere_f16": ("raw", "f16", "sphere", Camera(20.0, 300.0),
                       [Light.point([2.1, -1.3, 2.6], 6.0), Light.directional(70.0, 90.0, 0.3)], 1.0),
}


def _to_png(rgb):
    return np.round(np.asarray(srgb_encode(rgb)) * 255.0).astype(np.uint8)


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden(gl, fit_factory, name):
    model_id, dtype, scene, camera, lights, tiling = CASES[name]
    r = GLRenderer(fit_factory(model_id, smooth=True), dtype=dtype, cube_resolution=64)
    rgb, mask = r.render(scene, camera, lights, size=64, tiling=tiling, filter="nearest")
    r.release()
    assert mask.any() and np.all(np.isfinite(rgb))
    actual = _to_png(rgb)
    path = GOLDEN / f"{name}.png"
    if REGEN:
        GOLDEN.mkdir(exist_ok=True)
        Image.fromarray(actual).save(path, optimize=True)
        pytest.skip(f"regenerated {path}")
    assert path.is_file(), f"missing golden image {path}; run BTFBENCH_REGEN_GOLDEN=1 python -m pytest {__file__}"
    reference = np.asarray(Image.open(path).convert("RGB"))
    diff = np.abs(actual.astype(np.int16) - reference.astype(np.int16))
    ok = diff.mean() <= 0.5 and np.mean(diff.max(-1) > 3) <= 0.01
    if not ok:
        OUTPUT.mkdir(exist_ok=True)
        Image.fromarray(actual).save(OUTPUT / f"{name}.actual.png")
        Image.fromarray(reference).save(OUTPUT / f"{name}.reference.png")
        Image.fromarray(np.clip(diff * 8, 0, 255).astype(np.uint8)).save(OUTPUT / f"{name}.difference.png")
    assert ok, (f"{name}: mean |diff| {diff.mean():.3f} counts, {np.mean(diff.max(-1) > 3):.2%} pixels > 3; "
                f"images in {OUTPUT}")
