"""The image-space evaluation protocol ``btfbench-eval/1``: which frames, their truth, the tone mapping.

A *frame* is one rendered image: a scene (``plane``, ``sphere`` or ``torus`` of :mod:`btfbench.gpu.scene`), a
camera direction, one directional light of unit irradiance, a square size in pixels, the material's tiling
over the surface's uv square (along u and v: :func:`btfbench.gpu.scene.material_tiling`, the sample at a fixed
texel density, once on the plane) and the texel filter.  Directions are ``(theta, phi)`` degrees in the world frame
(z up); on the ``plane`` scene the world frame is the sample's tangent frame, so they are the view and light
directions of every pixel.

Frames of one data source are a pure function of (data content hash, protocol version, frame index):
frame ``i`` is drawn from ``numpy.random.default_rng([seed, i])`` with ``seed`` the first 8 bytes of
``sha256(protocol + data hash)``, so the first ``n`` frames are the same for any larger ``n``
(:func:`frame_set`).  Scenes cycle plane, sphere, torus; frames ``i % 4 == 0`` put the light at
theta in [70, 80] degrees, frames ``i % 4 == 1`` the camera at theta in [60, 75] degrees (grazing, where
the paper says models fail; the UBO samplings' last ring is at 75 degrees, so lights beyond it are
extrapolated by every model), the others draw the camera in [0, 60) and the light in [0, 70) with
``cos theta`` uniform; azimuths are uniform.  Directions are continuous: off the measurement grid.

Measured data (nothing is known off the grid) use :func:`measured_frame_set`: orthographic planes at held-out
(view, light) pairs of :func:`heldout_split`.

Tone mapping (:func:`exposure_of`, :func:`tone_map`): one exposure per material, ``1 / p99`` of the truth's
linear luminance over the covered pixels of all its frames, then clip to [0, 1] and the exact sRGB encoding.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass

import numpy as np

from btfbench.data.colour import luminance, srgb_encode
from btfbench.gpu.scene import Camera, Light, material_tiling

# btfbench.fitting.view_holdout (jax, through btfbench.fitting.evaluation) is imported inside heldout_split:
# `import btfbench.experiments.imageeval.protocol` loads no jax.

__all__ = ["PROTOCOL", "SCENES", "tiling_of", "DEFAULT_FRAMES", "DEFAULT_SIZE", "FILTER", "Frame", "frame_seed",
           "frame_set", "heldout_split", "measured_frame_set", "exposure_of", "tone_map", "EXPOSURE_PERCENTILE"]

#: Name and version of the protocol, stored in every result; a change of anything below is a new version.
PROTOCOL = "btfbench-eval/1"
SCENES = ("plane", "sphere", "torus")
DEFAULT_FRAMES = 12
DEFAULT_SIZE = 256
#: Texel filter of every frame (truth and renders): the bilinear blend of the 4 nearest texels' values.
FILTER = "bilinear"
#: Percentile of the truth's covered luminance that the exposure maps to 1.
EXPOSURE_PERCENTILE = 99.0

_GRAZING_LIGHT = (70.0, 80.0)
_GRAZING_VIEW = (60.0, 75.0)
_VIEW_MAX, _LIGHT_MAX = 60.0, 70.0


@dataclass(frozen=True)
class Frame:
    """One evaluation frame.

    ``view``, ``light``: ``(theta, phi)`` degrees, world frame (z up; the tangent frame on the plane);
    ``size``: pixels per side; ``tiling``: sample repetitions over uv ``(along u, along v)``; ``filter``: texel
    filter.
    ``view_index`` / ``light_index``: the measured sample pair of a measured-data frame (else None).
    """

    index: int
    scene: str
    view: tuple[float, float]
    light: tuple[float, float]
    size: int
    tiling: tuple[float, float]
    filter: str = FILTER
    view_index: int | None = None
    light_index: int | None = None

    def to_json(self) -> dict:
        d = asdict(self)
        d["view"], d["light"], d["tiling"] = list(self.view), list(self.light), list(self.tiling)
        return d

    @staticmethod
    def from_json(d: dict) -> "Frame":
        return Frame(**{**d, "view": tuple(d["view"]), "light": tuple(d["light"]), "tiling": tuple(d["tiling"])})

    @property
    def camera(self):
        """The :class:`btfbench.gpu.scene.Camera` of this frame."""
        return Camera(float(self.view[0]), float(self.view[1]))

    @property
    def lights(self):
        """``[Light]``: the frame's one directional light, unit irradiance at normal incidence."""
        return [Light.directional(float(self.light[0]), float(self.light[1]))]


def _check(n: int, size: int) -> None:
    if int(n) < 1:
        raise ValueError(f"the number of frames must be at least 1, got {n}")
    if int(size) < 1:
        raise ValueError(f"the frame size must be at least 1 pixel, got {size}")


def tiling_of(scene: str, texels: tuple[int, int]) -> tuple[float, float]:
    """``(along u, along v)`` repetitions of an ``(H, W)`` sample on ``scene``
    (:func:`btfbench.gpu.scene.material_tiling`: ``(1, 1)`` on the plane)."""
    return tuple(float(t) for t in material_tiling(scene, (int(texels[0]), int(texels[1]))))


def frame_seed(data_hash: str, protocol: str = PROTOCOL) -> int:
    """The frames' seed: the first 8 bytes of ``sha256(protocol + "|" + data_hash)`` as an integer."""
    return int.from_bytes(hashlib.sha256(f"{protocol}|{data_hash}".encode()).digest()[:8], "little")


def _theta(rng, lo: float, hi: float) -> float:
    """A polar angle in [lo, hi) degrees with cos(theta) uniform."""
    c = rng.uniform(np.cos(np.deg2rad(hi)), np.cos(np.deg2rad(lo)))
    return float(np.rad2deg(np.arccos(c)))


def frame_set(data_hash: str, n: int = DEFAULT_FRAMES, size: int = DEFAULT_SIZE, scenes=SCENES,
              protocol: str = PROTOCOL, texels: tuple[int, int] = (64, 64)) -> list[Frame]:
    """The ``n`` frames of a data source with content hash ``data_hash`` and ``texels`` ``(H, W)`` per sample
    (which sets the tiling, :func:`tiling_of`); see the module docstring."""
    _check(n, size)
    if protocol != PROTOCOL:
        raise ValueError(f"unknown evaluation protocol {protocol!r}; this btfbench implements {PROTOCOL}")
    scenes = tuple(scenes)
    unknown = [s for s in scenes if s not in SCENES]
    if not scenes or unknown:
        raise ValueError(f"unknown scene(s) {unknown}; known: {', '.join(SCENES)}")
    seed = frame_seed(data_hash, protocol)
    frames = []
    for i in range(int(n)):
        rng = np.random.default_rng([seed, i])
        if i % 4 == 0:
            view_t, light_t = _theta(rng, 0.0, _VIEW_MAX), _theta(rng, *_GRAZING_LIGHT)
        elif i % 4 == 1:
            view_t, light_t = _theta(rng, *_GRAZING_VIEW), _theta(rng, 0.0, _LIGHT_MAX)
        else:
            view_t, light_t = _theta(rng, 0.0, _VIEW_MAX), _theta(rng, 0.0, _LIGHT_MAX)
        view_p, light_p = (float(x) for x in rng.uniform(0.0, 360.0, 2))
        scene = scenes[i % len(scenes)]
        frames.append(Frame(i, scene, (round(view_t, 6), round(view_p, 6)), (round(light_t, 6), round(light_p, 6)),
                            int(size), tiling_of(scene, texels)))
    return frames


def heldout_split(view_sampling, light_sampling, every: int = 2):
    """The measured-data split: ``(fitted_views, heldout_views, fitted_lights, heldout_lights)`` int64 arrays.

    Views: :func:`btfbench.fitting.view_holdout.view_split` (every other azimuth of each ring fitted).  Lights:
    the same rule on the light sampling, so the held-out lights lie between fitted ones.  A data source with
    one view (an RTI capture) keeps its view in both: only lights are held out.
    """
    from btfbench.fitting.view_holdout import view_split

    if len(view_sampling) > 1:
        fv, hv, _ = view_split(view_sampling, every)
    else:
        fv = hv = np.arange(len(view_sampling), dtype=np.int64)
    fl, hl, _ = view_split(light_sampling, every)
    return fv, hv, fl, hl


def measured_frame_set(data_hash: str, view_sampling, light_sampling, n: int = DEFAULT_FRAMES,
                       size: int = DEFAULT_SIZE, protocol: str = PROTOCOL) -> list[Frame]:
    """``n`` orthographic plane frames at held-out (view, light) pairs of :func:`heldout_split`, drawn without
    repetition (seeded as :func:`frame_set`), with the same grazing quotas where the held-out pairs allow:
    frames ``i % 4 == 0`` take the pair with the most grazing light among ``8`` candidates, ``i % 4 == 1`` the
    most grazing view."""
    _check(n, size)
    if protocol != PROTOCOL:
        raise ValueError(f"unknown evaluation protocol {protocol!r}; this btfbench implements {PROTOCOL}")
    _, hv, _, hl = heldout_split(view_sampling, light_sampling)
    pairs = [(int(v), int(l)) for v in hv for l in hl]
    seed = frame_seed(data_hash, protocol)
    frames, used = [], set()
    vt, vp = np.asarray(view_sampling.theta, float), np.asarray(view_sampling.phi, float)
    lt, lp = np.asarray(light_sampling.theta, float), np.asarray(light_sampling.phi, float)
    for i in range(min(int(n), len(pairs))):
        rng = np.random.default_rng([seed, i])
        free = [p for p in pairs if p not in used]
        pick = [free[j] for j in rng.choice(len(free), size=min(8, len(free)), replace=False)]
        if i % 4 == 0:
            pair = max(pick, key=lambda p: lt[p[1]])
        elif i % 4 == 1:
            pair = max(pick, key=lambda p: vt[p[0]])
        else:
            pair = pick[0]
        used.add(pair)
        v, l = pair
        frames.append(Frame(i, "plane", (float(vt[v]), float(vp[v])), (float(lt[l]), float(lp[l])), int(size),
                            tiling_of("plane", (1, 1)), view_index=v, light_index=l))
    return frames


def exposure_of(truths, masks) -> float:
    """The material's exposure: ``1 / p99`` of the linear luminance of the truth frames ``[S, S, 3]`` over their
    covered pixels (``masks`` ``[S, S]`` bool); 1 when nothing is lit."""
    values = [luminance(t[m]) for t, m in zip(truths, masks) if m.any()]
    if not values:
        return 1.0
    p = float(np.percentile(np.concatenate(values), EXPOSURE_PERCENTILE))
    return 1.0 / p if p > 0 else 1.0


def tone_map(rgb, exposure: float) -> np.ndarray:
    """sRGB-encoded ``[S, S, 3]`` float32 in [0, 1]: ``srgb_encode(clip(exposure * rgb, 0, 1))``."""
    lin = np.clip(np.nan_to_num(np.asarray(rgb, np.float64) * exposure, nan=0.0), 0.0, 1.0)
    return np.asarray(srgb_encode(lin), np.float32)
