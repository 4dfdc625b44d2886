"""Photometric outlier images (btfbench.data.quality): failed lights are flagged, highlights are not.

The captures are written from a formula here (Lambertian albedo texture + a Blinn-Phong highlight under a
zenith view), independent of the module's robust fit.
"""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.container import BTF
from btfbench.data.directions import Sampling, from_vectors
from btfbench.data.quality import OUTLIER_RATIO, photometric_outliers


def _dome(n_lights: int, seed: int = 0) -> np.ndarray:
    """``[L, 3]`` unit light vectors spread over elevations 10..80 degrees (a dome's rings, jittered)."""
    rng = np.random.default_rng(seed)
    elev = np.radians(rng.uniform(10.0, 80.0, n_lights))
    azim = rng.uniform(0.0, 2.0 * np.pi, n_lights)
    return np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)], axis=-1)


def _capture(lights: np.ndarray, shininess: float = 60.0, specular: float = 0.2, seed: int = 1) -> BTF:
    """A one-view capture ``[1, L, 12, 12, 3]``: albedo * cos(theta_l) + specular * (n . h)^shininess."""
    rng = np.random.default_rng(seed)
    albedo = rng.uniform(0.2, 0.8, (12, 12, 1)) * np.array([1.0, 0.8, 0.6])
    view = np.array([0.0, 0.0, 1.0])
    half = lights + view
    half /= np.linalg.norm(half, axis=-1, keepdims=True)
    value = (albedo[None] * lights[:, 2, None, None, None]
             + specular * (half[:, 2] ** shininess)[:, None, None, None])  # [L, H, W, 3]
    return BTF(value[None].astype(np.float32), Sampling("v", [0.0], [0.0]), from_vectors(lights))


def test_a_failed_light_is_flagged_and_nothing_else():
    lights = _dome(48)
    clean = _capture(lights)
    assert not photometric_outliers(clean).mask.any()
    data = np.array(clean.data)
    data[0, 17] *= 0.3  # the lamp fired at 30 %
    out = photometric_outliers(BTF(data, clean.view_sampling, clean.light_sampling))
    assert list(out.lights()) == [17]
    assert out.ratio[0, 17] == pytest.approx(0.3, abs=0.05)
    assert out.z[0, 17] < -6


def test_highlights_and_mild_dimming_are_kept():
    lights = _dome(48)
    # A glossy capture: the near-zenith lights are many times brighter than the smooth fit predicts.
    glossy = _capture(lights, shininess=400.0, specular=40.0)
    out = photometric_outliers(glossy)
    assert out.ratio.max() > 2.0 and not out.mask.any()
    data = np.array(_capture(lights).data)
    data[0, 5] *= OUTLIER_RATIO + 0.15  # dimmer, but within the rule's factor
    assert not photometric_outliers(BTF(data, glossy.view_sampling, glossy.light_sampling)).mask.any()


def test_few_lights_and_non_finite_samples():
    few = _capture(_dome(10))
    data = np.array(few.data)
    data[0, 3] *= 0.1
    assert not photometric_outliers(BTF(data, few.view_sampling, few.light_sampling)).mask.any()  # < 12 lights
    lights = _dome(40, seed=3)
    data = np.array(_capture(lights).data)
    data[0, 2, 0, 0] = np.nan  # one bad sample does not hide the failed light or flag its own image
    data[0, 9] *= 0.25
    out = photometric_outliers(BTF(data, Sampling("v", [0.0], [0.0]), from_vectors(lights)))
    assert list(out.lights()) == [9]


def test_the_failed_images_of_the_shared_realrti_captures():
    """On the shared RealRTI captures exactly item7's image31.jpg and item12's image10.jpg are flagged."""
    import warnings
    from pathlib import Path

    from btfbench.data.io.rti import read_rti

    root = Path(__file__).resolve().parents[3] / "shared" / "data" / "rti-realrti"
    if not root.is_dir():
        pytest.skip(f"{root} is absent")
    flagged = {}
    for folder in sorted(p for p in root.iterdir() if (p / "dirs.lp").is_file()):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            btf = read_rti(folder, max_size=16)
        flagged[folder.name] = [Path(btf.meta["images"][i]).name for i in photometric_outliers(btf).lights()]
    assert {k: v for k, v in flagged.items() if v} == {"item7": ["image31.jpg"], "item12": ["image10.jpg"]}
