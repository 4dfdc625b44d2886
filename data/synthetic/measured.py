r"""Measured-like captures: what a real gonioreflectometer adds to a clean synthetic BTF.

The synthetic materials (:mod:`btfbench.data.synthetic`) are exact renderings: perfectly registered, noiseless,
unclipped float values.  A measured BTF such as the Bonn UBO2003 set (Sattler, Sarlette, Klein 2003, "Efficient
and Realistic Visualization of Cloth", EGSR; Mueller, Meseth, Sattler, Sarlette, Klein 2005, "Acquisition,
Synthesis and Rendering of Bidirectional Texture Functions", Computer Graphics Forum 24(1)) is captured by a
digital camera, rectified onto the sample plane and distributed as 8-bit sRGB JPEG images.
:func:`measure_view` applies those steps to one clean reflectance field ``RF_v`` ``[L, H, W, 3]`` (linear RGB,
1.0 = the 8-bit white), in the order a capture applies them:

1. **Exposure** (``exposure``, default 1.0): the signal is scaled by ``exposure`` so that full scale (the
   sensor's saturation and the 8-bit white) lies at ``1 / exposure`` in data units.  The synthetic materials
   are scaled like an 8-bit measurement (their renderer's exposure X = 1.4; maximum luminance 0.84-1.13 at
   64^2), so at the default the brightest highlights saturate, as in an 8-bit (LDR) capture.
2. **Sensor noise** (``photons``, default 10000 electrons at full scale; ``read_noise``, default 10 electrons
   RMS): the Poisson-Gaussian model of raw sensor data (Foi, Trimeche, Katkovnik, Egiazarian 2008,
   "Practical Poissonian-Gaussian noise modeling and fitting for single-image raw-data", IEEE TIP 17(10); the
   photon-transfer model of the EMVA 1288 standard): ``e ~ Poisson(photons * x) + N(0, read_noise^2)``, value
   ``e / photons``, so ``Var = x / photons + (read_noise / photons)^2`` (:func:`noise_variance`).  The
   magnitudes are those typical of EMVA 1288 data sheets (saturation capacity ~1e4 e-, temporal dark noise
   ~10 e-), taken per rectified texel and independently per colour channel (no demosaicing correlation);
   ``photons = 0`` turns the noise off.
3. **Clipping** at full scale (saturation; an 8-bit capture cannot store more) and at 0.
4. **Registration error** (``registration_px``, default 0.5; ``registration_per``, default ``"view"``):
   rectification maps every image onto the sample plane from markers, and the residual misregistration
   makes the images of one texel come from slightly different surface points (the Bonn papers above name
   rectification as a source of error and blur; Meseth et al. 2003 sec. 4.1).  Each view (or, with
   ``registration_per = "image"``, each image) is translated by a random sub-texel vector: uniform direction,
   length uniform in ``[0, registration_px]`` texels, applied by bilinear resampling with periodic wrap (the
   synthetic tiles are periodic; bilinear like a rectification warp: no ringing, values stay in [0, 1]).
   Output texel ``(y, x)`` shows the clean value at ``(y - dy, x - dx)``; the vectors are returned (and
   :func:`apply` stores them in ``BTF.truth["registration_shift_px"]``, ``[V, 2]`` or ``[V, L, 2]``,
   ``(dy, dx)`` in texels).  The default of 0.5 texels is our assumption: the papers give no figure we could
   check offline.
5. **8-bit sRGB and JPEG** (``jpeg_quality``, default 75; ``jpeg_subsampling``, default ``"4:2:0"``): exact
   sRGB encoding, rounding to 8-bit codes (:func:`btfbench.data.io.images.quantise_srgb`), then a real JPEG
   encode and decode with Pillow (the UBO2003 images are distributed as JPEG files).  The Bonn files' quality
   is not known here; the default is the quality measured from the quantisation tables of the real RTI
   captures in ``../shared/data`` (IJG quality 75 with 4:2:0 chroma subsampling in 5 of the 7; one 85, one
   100).  ``jpeg_quality = 0`` keeps the 8-bit sRGB quantisation only (a PNG).
6. **Decode** to linear with the exact sRGB EOTF (:func:`btfbench.data.io.images.decode_lut`) and divide by
   ``exposure``: the result is in the clean data's units; with ``exposure = 1`` every value is one of the 256
   decoded 8-bit levels.

Everything is seeded: view ``v`` of seed ``s`` draws from ``numpy.random.default_rng([s, STREAM, v])``, so a
streamed generation (one view at a time) gives the same values as an in-memory one.
"""

from __future__ import annotations

import io
import math
from dataclasses import asdict, dataclass

import numpy as np
from PIL import Image
from scipy import ndimage

from btfbench.data.container import BTF
from btfbench.data.io.images import decode_lut, quantise_srgb

__all__ = ["MeasuredSettings", "MEASURED_KEYS", "STREAM", "measured_settings", "measured_meta", "measure_view",
           "apply", "sensor_noise", "noise_variance", "register", "draw_shifts", "jpeg_roundtrip"]

#: A fixed entropy word (b"meas") that separates the capture's random stream from the material's own.
STREAM = 0x6D656173

#: Setting -> (kind, range (inclusive) or choices): the one list the CLI and the config checker read.
MEASURED_KEYS = {
    "registration_px": ("float", (0.0, 4.0)),
    "registration_per": ("str", ("view", "image")),
    "photons": ("float", (0.0, 1e9)),
    "read_noise": ("float", (0.0, 1e6)),
    "exposure": ("float", (1e-3, 1e3)),
    "jpeg_quality": ("int", (0, 100)),
    "jpeg_subsampling": ("str", ("4:4:4", "4:2:2", "4:2:0")),
}

_PIL_SUBSAMPLING = {"4:4:4": 0, "4:2:2": 1, "4:2:0": 2}


@dataclass(frozen=True)
class MeasuredSettings:
    """The capture's knobs (module docstring gives each one's source); every value is checked on creation.

    ``registration_px``: largest registration shift, texels; ``registration_per``: ``"view"`` (one shift per
    view, shared by its lights) or ``"image"`` (one per view and light); ``photons``: electrons at full scale
    (0: no sensor noise); ``read_noise``: electrons RMS; ``exposure``: gain before the sensor (full scale at
    ``1 / exposure`` data units); ``jpeg_quality``: IJG quality 1..100 (0: no JPEG, 8-bit sRGB only);
    ``jpeg_subsampling``: chroma subsampling of the JPEG.
    """

    registration_px: float = 0.5
    registration_per: str = "view"
    photons: float = 10000.0
    read_noise: float = 10.0
    exposure: float = 1.0
    jpeg_quality: int = 75
    jpeg_subsampling: str = "4:2:0"

    def __post_init__(self):
        for key, (kind, spec) in MEASURED_KEYS.items():
            problem = _problem(kind, spec, getattr(self, key))
            if problem:
                raise ValueError(f"measured {key}: {problem}")

    def to_json(self) -> dict:
        return asdict(self)


def _problem(kind: str, spec, value) -> str | None:
    """None when ``value`` is a valid ``kind`` within ``spec``, else the problem in words."""
    if kind == "str":
        return None if isinstance(value, str) and value in spec else f"{value!r} is not one of {list(spec)}"
    is_int = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if kind == "int" and not is_int:
        return f"expected an integer, got {value!r}"
    if kind == "float" and not (is_int or isinstance(value, (float, np.floating))):
        return f"expected a number, got {value!r}"
    if not math.isfinite(float(value)):
        return f"must be finite, got {value!r}"
    lo, hi = spec
    if not lo <= value <= hi:
        return f"{value!r} lies outside [{lo:g}, {hi:g}]"
    return None


def measured_settings(options: bool | dict | MeasuredSettings | None) -> MeasuredSettings | None:
    """``None``/``False`` -> None (a clean capture); ``True`` -> the defaults; a dict -> those keys over the
    defaults (an unknown key or a bad value raises ``ValueError`` naming it)."""
    if options is None or options is False:
        return None
    if options is True:
        return MeasuredSettings()
    if isinstance(options, MeasuredSettings):
        return options
    if not isinstance(options, dict):
        raise ValueError(f"measured: expected true/false or a table of {sorted(MEASURED_KEYS)}, got {options!r}")
    unknown = sorted(set(options) - set(MEASURED_KEYS))
    if unknown:
        raise ValueError(f"measured: unknown keys {unknown} (known: {sorted(MEASURED_KEYS)})")
    return MeasuredSettings(**options)


def noise_variance(signal, photons: float, read_noise: float) -> np.ndarray:
    """Variance of :func:`sensor_noise` at ``signal`` (full-scale units): ``signal / photons + (read_noise /
    photons)^2`` (Foi et al. 2008: ``a * y + b``)."""
    return np.asarray(signal, np.float64) / photons + (read_noise / photons) ** 2


def sensor_noise(signal, photons: float, read_noise: float, rng) -> np.ndarray:
    """Poisson shot noise on ``photons * signal`` electrons plus Gaussian read noise, back in full-scale units.

    ``signal``: any shape, full-scale units (1.0 = saturation), values < 0 count as 0 electrons.  Returns
    float64 of the same shape, not clipped; ``photons = 0`` returns the signal unchanged.
    """
    x = np.asarray(signal, np.float64)
    if photons == 0:
        return x.copy()
    electrons = rng.poisson(np.maximum(x, 0.0) * photons).astype(np.float64)
    if read_noise > 0:
        electrons += rng.normal(0.0, read_noise, size=x.shape)
    return electrons / photons


def draw_shifts(rng, n: int, max_px: float) -> np.ndarray:
    """``[n, 2]`` registration shifts ``(dy, dx)`` in texels: uniform direction, length uniform in ``[0, max_px]``."""
    angle = rng.uniform(0.0, 2.0 * np.pi, size=n)
    length = rng.uniform(0.0, max_px, size=n)
    return np.stack([length * np.sin(angle), length * np.cos(angle)], axis=1)


def register(images, shifts) -> np.ndarray:
    """Translate ``images [L, H, W, C]`` by ``shifts`` (``[2]`` for all, or ``[L, 2]`` one per image; ``(dy,
    dx)`` texels) with bilinear resampling and periodic wrap: ``out[l, y, x] = images[l, y - dy, x - dx]``.

    Resampled one ``[H, W]`` plane at a time: the same values as ``scipy.ndimage.shift`` of the whole array
    with zero shifts along the image and channel axes (those axes' weights are exactly 1 and 0), about 4x
    faster (64^2 x 81 lights: 108 -> 27 ms, 2-core CPU)."""
    imgs = np.asarray(images, np.float64)
    s = np.asarray(shifts, np.float64)
    if s.shape == (2,):
        s = np.broadcast_to(s, (imgs.shape[0], 2))
    elif s.shape != (imgs.shape[0], 2):
        raise ValueError(f"shifts must be [2] or [{imgs.shape[0]}, 2], got {s.shape}")
    out = np.empty_like(imgs)
    for image, (dy, dx), result in zip(imgs, s, out):
        for c in range(imgs.shape[-1]):
            result[..., c] = ndimage.shift(image[..., c], (dy, dx), order=1, mode="grid-wrap")
    return out


def jpeg_roundtrip(codes, quality: int, subsampling: str = "4:2:0") -> np.ndarray:
    """Encode 8-bit sRGB codes ``[..., H, W, 3]`` (uint8) image by image as JPEG with Pillow and decode them.

    ``quality`` 1..100 (IJG scale); 0 returns the codes unchanged.  Returns uint8 of the same shape.
    """
    codes = np.asarray(codes)
    if codes.dtype != np.uint8:
        raise ValueError(f"jpeg_roundtrip needs uint8 codes, got {codes.dtype}")
    if quality == 0:
        return codes.copy()
    flat = codes.reshape((-1,) + codes.shape[-3:])
    out = np.empty_like(flat)
    for i, img in enumerate(flat):
        buf = io.BytesIO()
        Image.fromarray(img, mode="RGB").save(buf, format="JPEG", quality=int(quality),
                                              subsampling=_PIL_SUBSAMPLING[subsampling])
        buf.seek(0)
        with Image.open(buf) as im:
            out[i] = np.asarray(im.convert("RGB"))
    return out.reshape(codes.shape)


def measure_view(reflectance_field, view: int, settings: MeasuredSettings, seed: int = 0):
    """One measured-like reflectance field: steps 1-6 of the module docstring.

    ``reflectance_field``: clean linear RGB ``[L, H, W, 3]`` of view index ``view``.  Returns ``(rf, info)``:
    ``rf`` float32 ``[L, H, W, 3]`` linear RGB in the input's units; ``info``: ``shift_px`` (``[2]`` or
    ``[L, 2]``, ``(dy, dx)`` texels) and ``clipped`` (channel values at or above full scale before clipping).
    """
    rf = np.asarray(reflectance_field)
    if rf.ndim != 4 or rf.shape[-1] != 3:
        raise ValueError(f"reflectance_field must be [L, H, W, 3], got shape {rf.shape}")
    rng = np.random.default_rng([int(seed), STREAM, int(view)])
    n_shifts = 1 if settings.registration_per == "view" else rf.shape[0]
    shifts = draw_shifts(rng, n_shifts, settings.registration_px)
    x = sensor_noise(rf.astype(np.float64) * settings.exposure, settings.photons, settings.read_noise, rng)
    clipped = int((x >= 1.0).sum())
    x = np.clip(x, 0.0, 1.0)
    x = register(x, shifts[0] if n_shifts == 1 else shifts)
    codes = jpeg_roundtrip(quantise_srgb(x, 8), settings.jpeg_quality, settings.jpeg_subsampling)
    out = decode_lut(8)[codes]
    if settings.exposure != 1.0:
        out = (out / np.float32(settings.exposure)).astype(np.float32)
    return out, {"shift_px": shifts[0] if n_shifts == 1 else shifts, "clipped": clipped}


def apply(btf, settings: MeasuredSettings, seed: int = 0):
    """A measured-like copy of an in-memory clean ``btf`` (``[V, L, H, W, 3]``), view by view (:func:`measure_view`).

    The result keeps the samplings and the clean ``truth``, adds ``truth["registration_shift_px"]`` and records
    the settings, the seed and the clipped fraction in ``meta["measured"]``; its name gets ``-measured``.
    """
    data = np.empty(btf.data.shape, np.float32)
    shifts, clipped = [], 0
    for v in range(btf.n_views):
        data[v], info = measure_view(btf.data[v], v, settings, seed)
        shifts.append(info["shift_px"])
        clipped += info["clipped"]
    truth = dict(btf.truth or {}, registration_shift_px=np.asarray(shifts, np.float32))
    meta = dict(btf.meta, measured=measured_meta(settings, seed, clipped, data.size))
    return BTF(data=data, view_sampling=btf.view_sampling, light_sampling=btf.light_sampling,
               name=f"{btf.name}-measured", meta=meta, truth=truth)


def measured_meta(settings: MeasuredSettings, seed: int, clipped: int, values: int) -> dict:
    """The ``meta["measured"]`` record: settings, seed, clipped count and fraction of channel values."""
    return dict(settings.to_json(), seed=int(seed), clipped_values=int(clipped),
                clipped_fraction=float(clipped / values) if values else 0.0)
