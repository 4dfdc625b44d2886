"""Rate-distortion arithmetic: honest storage bytes, RD hulls and Bjontegaard delta rates.

A model's size is what a renderer must hold for it, split into what grows with the texture and what does not:

* per-texel parameters (per texel and field for per-view models, the average colour included), stored at a
  precision: ``float32`` (4 bytes), ``float16`` (2 bytes) or ``uint8`` (1 byte: 8-bit textures with a scale and
  an offset per parameter channel, the paper's 8-bit storage);
* everything shared by the texels: bases, decoders, per-view tables (stored at the same precision, float16 for
  ``uint8``: :mod:`btfbench.gpu.storage` keeps them half), and for ``uint8`` the quantisation tables (a float32
  scale and offset per parameter channel and field).

The shared part is amortised over the texels of the texture it serves, so the same fit costs fewer bytes per
texel on a larger texture; :func:`storage_bytes` gives the figure at the material's own size and at 256 x 256
and 1024 x 1024.

The delta rate follows Bjontegaard (VCEG-M33, 2001) with the piecewise cubic (PCHIP) interpolation later
recommended for it (JCTVC-L0242 and the JVET common test conditions): log10(bytes) is interpolated as a
function of quality on each curve, the two are integrated over the quality range both cover, and the mean
log difference is turned back into a ratio.  ``bd_rate(ref, test) = +100 %`` means the tested family needs twice
the bytes of the reference for the same quality; ``-50 %``, half.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from btfbench.experiments.analysis import pareto_front
from btfbench.models.registry import spec_of  # the specs import no model

# scipy.interpolate is imported inside the functions that interpolate curves of three or more points:
# `import btfbench.experiments.ratedistortion` loads no scipy.

__all__ = ["PRECISIONS", "STORAGE_OF", "StorageBytes", "storage_bytes", "pareto_mask", "rd_hull", "bd_rate",
           "pareto_range", "knob_values", "sweep_options", "check_knobs", "COMBINES"]

#: Bytes per stored value of each storage precision.
PRECISIONS = {"float32": 4, "float16": 2, "uint8": 1}

#: Bytes of one quantisation table entry (a float32 scale and a float32 offset).
_QUANT_ENTRY = 8

#: Texture sizes (texels per side) at which :func:`storage_bytes` also reports the amortised figure.
REFERENCE_SIZES = (256, 1024)


@dataclass(frozen=True)
class StorageBytes:
    """A model's storage at one precision.

    Attributes:
        per_texel: bytes of per-texel parameters per texel (all fields of a per-view model together).
        shared: bytes shared by all texels (bases, decoders, per-view tables, quantisation tables).
        texels: the texel count the first amortised figure is for (the material's own size).
        per_texel_amortised: ``{texels: per_texel + shared / texels}`` at the material's size and at
            256 x 256 and 1024 x 1024.
    """

    precision: str
    per_texel: float
    shared: float
    texels: int
    per_texel_amortised: dict

    @property
    def bytes_per_texel(self) -> float:
        """Bytes per texel at the material's own size, the shared part amortised."""
        return self.per_texel_amortised[self.texels]


def storage_bytes(model, height: int, width: int, n_views: int, n_lights: int,
                  precision: str = "float32") -> StorageBytes:
    """Storage of ``model`` (a :class:`btfbench.models.base.Model`) for an ``height x width`` BTF.

    Arguments:
        model: the model with its options (its declared ``param_count``, ``shared_shapes`` and ``per_view``).
        height, width: texels of the material.
        n_views, n_lights: the sampling's view and light counts.
        precision: one of :data:`PRECISIONS`.

    Returns:
        A :class:`StorageBytes`.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"unknown storage precision {precision!r}; one of {', '.join(PRECISIONS)}")
    if height < 1 or width < 1:
        raise ValueError(f"texture size {height} x {width}: both must be at least 1")
    item = PRECISIONS[precision]
    fields = n_views if model.per_view else 1
    channels = int(model.param_count(n_lights))
    per_texel = float(channels * fields * item)
    shared_values = sum(int(np.prod(s)) for s in model.shared_shapes(n_lights).values()) * fields
    shared = float(shared_values * (PRECISIONS["float16"] if precision == "uint8" else item))
    if precision == "uint8":
        shared += float(channels * fields * _QUANT_ENTRY)
    texels = int(height) * int(width)
    sizes = [texels] + [n * n for n in REFERENCE_SIZES]
    return StorageBytes(precision, per_texel, shared, texels, {n: per_texel + shared / n for n in sizes})


def pareto_mask(rate, quality) -> np.ndarray:
    """Boolean mask of the points no other point beats: fewer or equal bytes and higher or equal quality,
    one of them strictly.  Non-finite points are never kept."""
    rate = np.asarray(rate, float)
    quality = np.asarray(quality, float)
    ok = np.isfinite(rate) & np.isfinite(quality)
    keep = np.zeros(len(rate), bool)
    keep[ok] = pareto_front(rate[ok], -quality[ok])
    return keep


def rd_hull(rate, quality) -> np.ndarray:
    """Boolean mask of the points on the upper convex hull of (log10 bytes, quality) among the Pareto points.

    These are the operating points worth choosing: any point below the hull is beaten by mixing its two hull
    neighbours.  ``rate`` must be positive where finite.
    """
    rate = np.asarray(rate, float)
    quality = np.asarray(quality, float)
    front = np.flatnonzero(pareto_mask(rate, quality))
    if np.any(rate[front] <= 0):
        raise ValueError("rates must be positive (bytes)")
    order = front[np.argsort(rate[front], kind="stable")]
    hull: list[int] = []
    x = np.log10(rate)
    for i in order:
        while len(hull) >= 2:
            a, b = hull[-2], hull[-1]
            # drop b when it lies on or below the segment from a to i
            cross = (x[b] - x[a]) * (quality[i] - quality[a]) - (quality[b] - quality[a]) * (x[i] - x[a])
            if cross >= 0:
                hull.pop()
            else:
                break
        hull.append(int(i))
    mask = np.zeros(len(rate), bool)
    mask[hull] = True
    return mask


def _monotone_curve(rate, quality):
    """Pareto points of one curve sorted by quality (so log-rate is increasing in quality)."""
    rate = np.asarray(rate, float)
    quality = np.asarray(quality, float)
    keep = pareto_mask(rate, quality)
    r, q = rate[keep], quality[keep]
    order = np.argsort(q, kind="stable")
    r, q = r[order], q[order]
    if np.any(r <= 0):
        raise ValueError("rates must be positive (bytes)")
    return np.log10(r), q


def _integral(logr, q, lo, hi) -> float:
    """Integral over quality [lo, hi] of log-rate, interpolated by PCHIP (linear for two points)."""
    if len(q) == 2:
        ends = np.interp([lo, hi], q, logr)  # a straight segment: its integral is exact
        return float((hi - lo) * (ends[0] + ends[1]) / 2)
    from scipy.interpolate import PchipInterpolator

    return float(PchipInterpolator(q, logr).integrate(lo, hi))


def _at(logr, q, x) -> float:
    if len(q) == 1:
        return float(logr[0])
    if len(q) == 2:
        return float(np.interp(x, q, logr))
    from scipy.interpolate import PchipInterpolator

    return float(PchipInterpolator(q, logr)(x))


def pareto_range(rate, quality) -> tuple[float, float]:
    """``(lowest, highest)`` quality of the curve's Pareto points (:func:`pareto_mask`): the range :func:`bd_rate`
    compares over.  A point that costs more bytes than another and scores worse is not on it; ``(nan, nan)``
    where no point is finite."""
    keep = pareto_mask(rate, quality)
    if not keep.any():
        return float("nan"), float("nan")
    q = np.asarray(quality, float)[keep]
    return float(q.min()), float(q.max())


def bd_rate(ref_rate, ref_quality, test_rate, test_quality) -> float:
    """Bjontegaard delta rate of the test curve against the reference, in percent.

    Arguments:
        ref_rate, ref_quality: the reference curve's bytes (per texel) and quality (e.g. PSNR in dB, higher is
            better), one value per operating point.
        test_rate, test_quality: the tested curve's.

    Returns:
        The mean bytes difference at equal quality over the quality range both curves cover, as
        ``100 * (10 ** mean(log10 test - log10 ref) - 1)``.  Each curve is first reduced to its Pareto points.
        Where one curve has a single point, the other is evaluated at that quality (it must lie inside the
        other's range).  ``nan`` where the quality ranges do not overlap.
    """
    lr, qr = _monotone_curve(ref_rate, ref_quality)
    lt, qt = _monotone_curve(test_rate, test_quality)
    if len(qr) == 0 or len(qt) == 0:
        return float("nan")
    lo, hi = max(qr[0], qt[0]), min(qr[-1], qt[-1])
    if hi < lo:
        return float("nan")
    if hi == lo:
        diff = _at(lt, qt, lo) - _at(lr, qr, lo)
    else:
        diff = (_integral(lt, qt, lo, hi) - _integral(lr, qr, lo, hi)) / (hi - lo)
    return float(100.0 * (10.0 ** diff - 1.0))


#: The renderers' texture precisions (:data:`btfbench.models.spec.PRECISIONS`) -> the storage precision of
#: :func:`storage_bytes`.
STORAGE_OF = {"f32": "float32", "f16": "float16", "u8": "uint8"}

#: How a family's knobs are combined into operating points (:func:`sweep_options`).
COMBINES = ("axes", "grid")

#: An integer sweep of at most this many values is taken whole; a longer one by doubling (:func:`knob_values`).
_WHOLE_SWEEP = 4


def knob_values(option) -> list:
    """The values a rate-distortion study tries for a size knob (:class:`btfbench.models.spec.Option`) by default.

    A sweep of choices (``("fixed", "cv")``) is tried whole; an integer range ``(lo, hi)`` whole when it holds at
    most 4 values (klobe's lobes 1..4), else by doubling from ``lo`` with ``hi`` last (pca's components 1..32:
    1, 2, 4, 8, 16, 32; the neural decoder's width 4..128: 4, 8, ..., 128).  A knob without a sweep: its default.
    """
    sweep = option.sweep
    if sweep is None:
        return [option.default]
    if option.kind != "int" or option.choices is not None or len(sweep) != 2 or isinstance(sweep[0], str):
        return list(sweep)
    lo, hi = int(sweep[0]), int(sweep[1])
    if hi - lo + 1 <= _WHOLE_SWEEP:
        return list(range(lo, hi + 1))
    values, v = [], max(lo, 1)
    while v < hi:
        values.append(v)
        v *= 2
    return values + [hi]


def check_knobs(model_id: str, knobs: dict) -> dict:
    """``knobs`` (knob name -> list of values) checked against the spec of ``model_id``: every name a size knob
    of the model and every value one the knob allows.  One ``ValueError`` naming the model, the knob and the
    allowed range, e.g. ``klobe lobes: 9 is not allowed (an integer in 1..4)``."""
    spec = spec_of(model_id)
    known = ", ".join(f"{o.name} ({o.allowed()})" for o in spec.knobs) or "none"
    if not isinstance(knobs, dict):
        raise ValueError(f"{model_id}: expected a table of knob = [values], got {knobs!r}")
    for name, values in knobs.items():
        option = spec.option(name)
        if option is None or not option.knob:
            raise ValueError(f"{model_id} has no size knob {name!r} (its knobs: {known})")
        if not isinstance(values, list) or not values:
            raise ValueError(f"{model_id} {name}: expected a non-empty list of values, got {values!r}")
        for value in values:
            problem = option.problem(value)
            if problem:
                raise ValueError(f"{model_id} {name}: {value!r} is not allowed ({problem})")
    return knobs


def sweep_options(spec, base: dict | None = None, knobs: dict | None = None, combine: str = "axes") -> list[dict]:
    """The option sets of one family's operating points.

    Arguments:
        spec: the family's :class:`btfbench.models.spec.ModelSpec`.
        base: options every point shares (its non-knob options, e.g. a neural training schedule); a knob given
            here is its value on the axes of the other knobs.
        knobs: knob name -> values, replacing :func:`knob_values` for those knobs.
        combine: ``"axes"``: each knob swept alone, the others at their base value (or default); ``"grid"``:
            every combination.

    Returns:
        Option dicts (``base`` plus the knobs that differ from the model's defaults), in sweep order, each once.
        A family without knobs (PTM) has one point, ``base``.
    """
    if combine not in COMBINES:
        raise ValueError(f"combine must be one of {COMBINES}, got {combine!r}")
    base = dict(base or {})
    names = [o.name for o in spec.knobs]
    values = {o.name: list((knobs or {}).get(o.name, knob_values(o))) for o in spec.knobs}
    centre = {o.name: base.get(o.name, o.default) for o in spec.knobs}
    if combine == "grid":
        combos = [dict(zip(names, vs)) for vs in itertools.product(*(values[n] for n in names))]
    else:
        combos = [dict(centre, **{n: v}) for n in names for v in values[n]] or [centre]
    defaults = {o.name: o.default for o in spec.knobs}
    out, seen = [], set()
    for combo in combos:
        options = {k: v for k, v in base.items() if k not in defaults}
        options.update({k: v for k, v in combo.items() if v != defaults[k] or k in base})
        ident = tuple(sorted(options.items()))
        if ident not in seen:
            seen.add(ident)
            out.append(options)
    return out
