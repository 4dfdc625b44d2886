"""``klobe``: the paper's non-linear reflectance-field model (Meseth, Mueller, Klein 2003, eq. 1).

Per view v (reflectance field RF_v) and texel x, luminance at light l (tangent frame, z = normal, l pointing
away from the surface)::

    RF_v(x, l) ~ sum_{i=1..k} max(a_i lx + b_i ly + c_i lz, 0) ** n_i

Pinned layout: ``params["lobes"]`` ``[V, H, W, k, 4]`` = (a, b, c, n) per lobe.  Evaluation is overflow-safe:
``exp(n log(dot))`` with the exponent clipped to :data:`MAX_LOG` and 0 where ``dot <= 0``.

Fitting (per field and texel, by Levenberg-Marquardt through :func:`btfbench.fitting.solvers.lm.solve_batched`)
uses a better conditioned internal parametrisation per lobe, ``(p, q, h, n)``:

    lobe(l) = exp(g + n log(u . l)),   u = (p, q, 1) / sqrt(1 + p^2 + q^2),   g = h + n kappa

i.e. peak value ``s = exp(g)`` along the unit axis ``u`` (smooth at the normal, any axis in the open upper
hemisphere), on the field normalised by its maximum over the fitted lights, and ``h`` the log of the lobe's
value ``s cos(d / 2)^n`` half a light spacing off its axis (``kappa = -log cos(d / 2)``, :func:`peak_kappa`;
``kappa = 0``: ``h = g``).  The pinned form is ``(a, b, c) = u * (s * scale) ** (1/n)``.  Bounds: ``|p|, |q| <=
20`` (axis up to 87 deg from the normal), ``h`` in [-30, log(peak_max)], ``n`` in [:data:`N_MIN`, exponent
bound].  The Jacobian is analytic (:func:`lobe_jacobian`).

Generalisation (the bounds a lobe may not leave, so that it cannot blow up between the fitted lights; issue 11):

* **peak**: a lobe's value half the mean light spacing ``d`` off its axis is at most ``peak_max`` (default
  :data:`PEAK_MAX` = 1.1) times the field's largest fitted sample (``peak_reference="half_spacing"``).  Lights
  lie about ``d / 2`` from a lobe's axis, so the lobe cannot rise far above what the samples around it show: a
  broad lobe 1.11x the brightest sample (n = 1, Bonn sampling), a lobe at the exponent bound 2.2x
  (``cos(d / 2)^n = 1/2`` there).  The old bound ``g <= 4`` allowed a peak of e^4 ~ 55x the field maximum: on
  sparse RTI lights LM parked such a lobe between the fitted lights (one held-out value 27.3 where the data was
  0.055).  Why 1.1 (measured; RTI: captures of ../shared/data at 16 px, 3 held-out draws of 20 %, mean
  held-out PSNR k = 1 / 2 / 3): 1.0: 31.6 / 33.6 / 33.4 dB; 1.1: 31.6 / 33.6 / 33.3 dB; 1.25: 31.6 / 33.5 /
  33.0 dB; 2.0: 31.5 / 33.1 / 32.0 dB, so tighter generalises better, but the bound must not exclude lobes
  the samples do show: on the Bonn UBO2003 sampling every lobe of the analytic ``klobe`` material (seeds 0-2,
  k = 2 and 4) lies within 1.088x and the random lobes of tests/models/test_klobe.py within 1.053x, while 1.0
  excluded 4 % of the latter (UBO2014's irregular rings: up to 1.177x, so a few lobes there are fitted
  slightly low).  A bound on the peak itself (``peak_reference="axis"``, 1x) held out at 31.5 / 34.0 /
  34.0 dB but biases every lobe whose axis falls between the lights (noise-free one-lobe fields on the Bonn
  sampling: relative RMSE 2.8e-3; the half-spacing bound: 1.3e-4 with 1.0, 9e-8 with 1.1, as unbounded).
* **exponent**: at most :func:`btfbench.models.lafortune.exponent_bound` of the fitted lights (the largest
  exponent whose full width at half maximum is at least the mean nearest-neighbour light spacing; 84 for the
  Bonn sampling, 56-94 for 38 fitted lights of an RTI dome), never above :data:`N_MAX`.  A klobe lobe is
  ``s max(u . l, 0)^n`` with unit ``u`` and ``l``, i.e. ``s cos(angle)^n``: the same lobe shape the Lafortune
  bound is derived for, so the same function applies unchanged (and gives ``kappa = ln 2 / exponent_bound``).

:data:`LEGACY_BOUNDS` (``peak_max = exp(4)`` on the axis, ``exponent_max = 256``) restores the old bounds.

Per-field choice of k (``select="cv"``, ``lobes`` = the largest k): the fitted lights are split into
``folds`` seeded random folds; per fold the staged fit (below) runs on the other folds' lights and each stage
j = 1..k is scored on the fold's lights; per field the smallest j whose validation squared error (summed over
all fitted lights) is within one standard error of the smallest is chosen (the one-standard-error rule of
cross-validation), and the stage-j fit on all fitted lights is kept, the remaining lobes stored as null lobes
(same layout, same shader).  The number of lobes used per field is
:func:`lobes_used`, counted into the fit record (``lobes_used``: histogram).

Initialisation and the "more lobes never fit worse" guarantee (:func:`fit_fields`), staged:

1. one lobe, from two candidates fitted side by side, the better kept: the broad lobe on the axis of the field's
   low-pass (linear) part, and the lobe on the strongest high-pass principal direction (see
   :mod:`btfbench.fitting.init` for the exact filter), exponent from the peak width, scale from the peak value;
2. stage j = 2..k starts from the stage j-1 solution plus a lobe on the strongest high-pass peak of the residual
   (scale = residual peak value, exponent from its width), and LM refines all lobes jointly; if the result is
   worse than stage j-1 (LM is monotone from its start, but the start can be worse), stage j-1 plus a null lobe
   (peak value ``e^-30`` of the field maximum) is kept.

So the loss of k+1 lobes is never above the loss of k lobes on the same field (up to the null lobe, < 1e-12
relative).  Stage j of a k-lobe fit is the whole j-lobe fit, so fits of several k on the same fields share their
stages through the fit driver's :class:`btfbench.fitting.memo.StageMemo` (the experiment runner's fits of
k = 1..4, the main stages and CV folds of ``select="cv"``): a fit continues from the deepest stage stored for
exactly its fields, lights and settings, with the same result bit for bit; the memo module says how its fit time
is accounted.  Dark fields (max <= :data:`btfbench.data.chunks.DARK_LUMINANCE`) get null lobes ``(0, 0, 0, 1)`` and
loss 0; fields with non-finite samples get null lobes with ``fallback = True`` and loss
:data:`btfbench.fitting.solvers.lm.LOSS_NONFINITE`; neither disturbs the others.

Compiled shapes (a compile of one LM solve costs seconds on a 2-core CPU, more than a small fit itself): each
solve is compiled per (parameter count, light count, batch), so

* the LM solves of a small fit (at most :data:`SMALL_FIELDS` fields: an RTI capture at 32 px) see the light
  axis padded to the next power of two, at least :data:`SMALL_LIGHT_BUCKET` (:func:`light_bucket`), with
  :data:`PAD_LIGHT` lights, below the horizon of every lobe axis, and data 0: every lobe is exactly 0 there, so
  the padded residual and Jacobian rows are exactly 0 and the fit equals the unpadded one up to float round-off
  (the RTI captures of ../shared/data, 38, 58 and 192 fitted lights, then need 2 light shapes instead of 3);
* a chunk of more than :data:`SMALL_FIELDS` and at most :data:`SHARED_SHAPE_FIELDS` fields fitted on some
  of the BTF's lights (held-out or sparse lights) is padded the same way to all its lights, and the CV folds of
  ``select="cv"`` of a chunk of at most :data:`SHARED_SHAPE_FIELDS` fields to the fit's light bucket, so they
  run the programs compiled for the full fit instead of their own;
* fields are solved in batches padded to a power of two (at most :data:`MAX_BATCH`; a small fit's to at least
  :data:`SMALL_BATCH`, the lane width); padded rows and dark fields start on null lobes, where they are
  stationary, so the LM is done with them after evaluating their start;
* the LM rounds of the refilled lanes are compiled per parameter count, light count and lane width, not per
  batch (:mod:`btfbench.fitting.solvers.lanes`), so small fits of any pixel count share them (they ran one LM
  while loop per batch before, compiled per batch size: :data:`SMALL_FIELDS`);
* a fit of at most :data:`ONE_WIDTH_FIELDS` fields runs its lanes at one width (its tails stay at the full
  width), one compiled round per parameter count instead of two;
* the steps between the solves (initialisation, the stage choices, the pinned form) are jitted functions, a few
  compiles instead of about a hundred small op-by-op ones per shape.

LM settings arrive resolved (:func:`btfbench.fitting.driver.resolved_fit_options` fills ``"auto"`` / ``None``
from :data:`LM_DEFAULTS`); the model never resolves them itself.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.data.chunks import DARK_LUMINANCE
from btfbench.fitting import init as pinit
from btfbench.fitting import memo
from btfbench.fitting import threads as fit_threads
from btfbench.fitting.codegen import fast_compile_jit
from btfbench.fitting.solvers.lm import LOSS_NONFINITE, LMResult, solve_batched
from btfbench.fitting.options import LMOptions
from btfbench.fitting.transfer import to_device

from btfbench.models.base import Model
from btfbench.models.klobe_spec import (CV_FOLDS, LM_DEFAULTS, N_MIN, PEAK_MAX, PEAK_REFERENCES, SELECTIONS,
                                        SPEC)
from btfbench.models.lafortune import exponent_bound
from btfbench.models.lobes import MAX_LOG
from btfbench.models.registry import register
from btfbench.models.spec import ModelSpec

__all__ = ["KLobe", "klobe_luminance", "lobe_residual", "lobe_jacobian", "fit_fields", "internal_to_pinned",
           "initial_theta", "bounds", "lobes_used", "light_bucket", "lobe_exponent_bound", "peak_kappa", "cv_folds",
           "N_MIN", "N_MAX", "MAX_LOG", "PEAK_MAX", "PEAK_REFERENCES", "LEGACY_BOUNDS", "CV_FOLDS", "SELECTIONS",
           "SMALL_LIGHT_BUCKET", "SHARED_SHAPE_FIELDS", "PAD_LIGHT", "SMALL_FIELDS", "SMALL_BATCH", "ONE_WIDTH_FIELDS",
           "MAX_BATCH"]

#: Largest lobe exponent whatever the light sampling (:func:`lobe_exponent_bound` is usually lower).
N_MAX = 256.0
#: Lower bound of the third internal parameter (``h``, or ``g``: log value on the normalised field); a null
#: lobe sits there.  The upper bound is ``log(peak_max)``.
G_MIN = -30.0
#: The wider bounds (a peak up to e^4 ~ 55x the field maximum on the axis, exponents up to 256): pass them as
#: ``KLobe(..., **LEGACY_BOUNDS)`` to measure against.
LEGACY_BOUNDS = {"peak_max": float(np.exp(4.0)), "exponent_max": 256.0, "peak_reference": "axis"}
PQ_MAX = 20.0
#: A new lobe starts at most at this fraction of ``peak_max``: a start on the bound would stay there under the
#: MINUIT reparametrisation of the jaxopt and optimistix backends (zero derivative at the bound).
START_PEAK = 0.9
#: A lobe whose peak is below this fraction of the field's largest lobe peak counts as unused
#: (:func:`lobes_used`); null lobes have e^-30.
NULL_PEAK = 1e-6
_DOT_MIN = 1e-6
_NULL_LOBE = (0.0, 0.0, G_MIN, 1.0)
#: Largest batch handed to one solve_batched call; smaller chunks are padded to a power of two, so only a few
#: shapes are ever compiled.
MAX_BATCH = 8192
#: A padded light: below the horizon of every lobe axis (which has z > 0), so every lobe is 0 there.
PAD_LIGHT = (0.0, 0.0, -1.0)
#: A :func:`fit_fields` call of at most this many fields is *small* (an RTI capture of up to 32 x 32 pixels, a
#: single-view crop): its light axis is padded to a power of two, at least :data:`SMALL_LIGHT_BUCKET`
#: (:func:`light_bucket`), and its batch to at least :data:`SMALL_BATCH`, so that small fits of other pixel and
#: light counts share their compiled programs.  They ran one LM while loop per batch (``compact_every = 0``)
#: until the lanes evaluated the starts themselves (:mod:`btfbench.fitting.solvers.lanes`): that loop was compiled
#: per batch size and light bucket, and the real-data study of experiments/table1.toml (six RTI captures at
#: 32 px, klobe k = 1, 2, 3 and cv 2, 3) spent 178 s of its 213 s of klobe fitting compiling it.  The lanes'
#: rounds are compiled per parameter count, light bucket and lane width only.
SMALL_FIELDS = 2048
#: Smallest batch of a small fit (:data:`SMALL_FIELDS`): at least the default lane width (``LMOptions.lanes``), so
#: that every small fit runs its lanes at that one width, and all small fits of up to 1024 fields share one batch
#: size (the lanes refilled on the device are compiled per batch size).  The padding fields are dark:
#: the lanes are done with them after evaluating their start.
SMALL_BATCH = 1024
#: A :func:`fit_fields` call of at most this many fields runs its LM lanes
#: at one width (``LMOptions.narrow_tail = False``: the tail stays at the full width), one compiled round per
#: parameter count instead of two.  Measured (scratch, 2-core CPU, no persistent cache, klobe k = 1..4 on 16^2
#: texels = 20,736 fields in one process, two runs each): 19.2-21.2 s of compile instead of 30.4-33.8 s, for
#: 8.8-10.8 s of warm fits instead of 8.3-9.4 s.  A default chunk (1024 texels x 81 views = 82,944 fields) keeps
#: the narrow tail: a larger fit runs many tails on the same two programs.
ONE_WIDTH_FIELDS = 65536
#: Smallest light bucket of a small fit (:func:`light_bucket`).
SMALL_LIGHT_BUCKET = 64
#: A chunk of at most this many fields (and more than SMALL_FIELDS) fitted on some of a BTF's lights
#: (``FitOptions.light_mask``: held-out lights, sparse-light studies) is solved with its light axis padded to
#: the bucket of all the BTF's lights (a CV fold of a chunk this small: to the fit's), so it runs the programs
#: compiled for the full-light fit (a 16^2 x 81 fit on 27 of the 81 Bonn lights: 81, not 27).  The padding
#: costs compute in every iteration (3x at 27 of 81), so a larger chunk (a default chunk of 1024 texels x 81
#: views has 82,944 fields) keeps its own shapes.
SHARED_SHAPE_FIELDS = 65536


def klobe_luminance(lobes, light):
    """Eq. 1 in the pinned form: ``lobes`` ``[..., k, 4]`` = (a, b, c, n), ``light`` ``[..., 3]`` -> ``[...]``.

    ``max(dot, 0) ** n`` computed as ``exp(n log dot)`` (exponent clipped to :data:`MAX_LOG`), 0 for ``dot <= 0``.
    """
    lobes = jnp.asarray(lobes, dtype=jnp.float32)
    light = jnp.asarray(light, dtype=jnp.float32)
    dot = jnp.sum(light[..., None, :] * lobes[..., :3], axis=-1)  # [..., k]
    positive = dot > 0
    logs = lobes[..., 3] * jnp.log(jnp.where(positive, dot, 1.0))
    return jnp.sum(jnp.where(positive, jnp.exp(jnp.minimum(logs, MAX_LOG)), 0.0), axis=-1)


@register
@dataclass(frozen=True)
class KLobe(Model):
    """Sum of ``lobes`` cosine-power lobes per reflectance field and texel (paper eq. 1).

    ``peak_max``: largest value of a lobe at ``peak_reference`` (``"half_spacing"``: half the mean fitted-light
    spacing off its axis; ``"axis"``: its peak), relative to the field's largest fitted sample; ``exponent_max``:
    largest exponent (``None``: :func:`lobe_exponent_bound` of the fitted lights); ``select``: ``"fixed"``
    (``lobes`` lobes, the staged fit) or ``"cv"`` (per field the k <= ``lobes`` chosen by cross-validation on
    ``folds`` folds of the fitted lights; module docstring).  ``LEGACY_BOUNDS`` gives the old bounds.
    """

    lobes: int = 2
    peak_max: float = PEAK_MAX
    peak_reference: str = "half_spacing"
    exponent_max: float | None = None
    select: str = "fixed"
    folds: int = CV_FOLDS

    spec: ClassVar[ModelSpec] = SPEC

    def __post_init__(self):
        if not 1 <= int(self.lobes) <= 4:
            raise ValueError(f"klobe needs 1..4 lobes, got {self.lobes}")
        if not float(self.peak_max) > 0:
            raise ValueError(f"klobe peak_max must be positive, got {self.peak_max}")
        if self.exponent_max is not None and not float(self.exponent_max) >= N_MIN:
            raise ValueError(f"klobe exponent_max must be at least {N_MIN} (or None), got {self.exponent_max}")
        if self.peak_reference not in PEAK_REFERENCES:
            raise ValueError(f"klobe peak_reference must be one of {PEAK_REFERENCES}, got {self.peak_reference!r}")
        if self.select not in SELECTIONS:
            raise ValueError(f"klobe select must be one of {SELECTIONS}, got {self.select!r}")
        if not 2 <= int(self.folds) <= 20:
            raise ValueError(f"klobe folds must lie in 2..20, got {self.folds}")

    @property
    def label(self) -> str:
        """``klobe(lobes=k)`` plus the options that differ from their defaults (``options()`` keeps them all),
        so a default fit keeps the label it had before the bound options existed."""
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        opts = {k: v for k, v in self.options().items() if k == "lobes" or v != defaults[k]}
        return "klobe(" + ",".join(f"{k}={v}" for k, v in opts.items()) + ")"

    def param_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        return {"lobes": (int(self.lobes), 4)}

    def evaluate(self, params: dict, light, view=None):
        """Luminance ``[...]`` at ``light`` ``[..., 3]`` from ``params["lobes"]`` ``[k, 4]`` (``view`` unused)."""
        return klobe_luminance(params["lobes"], light)

    def gpu_defines(self, n_lights: int) -> dict:
        """Hook ``models/klobe.glsl``: ``LOBES``; texels = the lobes' (a, b, c, n), one RGBA group per lobe."""
        return {"LOBES": int(self.lobes)}

    def random_params(self, rng, views, lights, height, width, smooth_base=None, colour=None):
        """Lobes near the normal (``c`` ~ 0.8, exponents 1..20); smooth: lobe ``i`` on the mirror-ish axis of
        each view, scaled ``0.9 - 0.3 i``, exponent ``(4 + 8 i) (1 + base)``."""
        k = int(self.lobes)
        views = np.asarray(views, np.float64)
        v_n, h, w = len(views), height, width
        p = np.zeros((v_n, h, w, k, 4), np.float32)
        if smooth_base is not None:
            base = smooth_base
            for i in range(k):
                axis = np.array([-views[:, 0], -views[:, 1], views[:, 2] + 1.0]).T * (0.9 - 0.3 * i)
                p[:, :, :, i, :3] = axis[:, None, None, :] + 0.1 * (views[:, None, None, :] * 0.0
                                                                    + base[None, :, :, None])
                p[:, :, :, i, 3] = (4.0 + 8.0 * i) * (1 + base[None])
        else:
            p[..., :3] = rng.normal(0.0, 0.3, (v_n, h, w, k, 3))
            p[..., 2] += 0.8
            p[..., 3] = rng.uniform(1.0, 20.0, (v_n, h, w, k))
        return {"lobes": p}

    def fit_chunk(self, lum, views, lights, options):
        """Fit every field of ``N`` texels: ``lum`` ``[V, L, N]`` -> ``lobes`` ``[V, N, k, 4]``, stats ``[V, N]``
        (``lights`` ``[L, 3]``: the fitted lights; ``options.seed`` seeds the CV folds)."""
        lum = np.asarray(lum, dtype=np.float32)
        n_views, n_lights, n = lum.shape
        fields = lum.transpose(0, 2, 1).reshape(n_views * n, n_lights)
        lobes, stats = fit_fields(fields, lights, int(self.lobes), options.lm, peak_max=self.peak_max,
                                  exponent_max=self.exponent_max, select=self.select, folds=self.folds,
                                  seed=options.seed, peak_reference=self.peak_reference,
                                  all_lights=None if options.light_mask is None else len(options.light_mask))
        params = {"lobes": lobes.reshape(n_views, n, int(self.lobes), 4)}
        return params, {k: v.reshape(n_views, n) for k, v in stats.items()}

    def record_entries(self, params: dict) -> dict:
        """``lobes_used``: how many fields (views x texels) use 0..k lobes (:func:`lobes_used`), keys ``"0"``..
        ``"k"``; ``select="cv"`` chooses them, a fixed-k fit has fewer only where a stage did not improve."""
        used = lobes_used(np.asarray(params["lobes"]))
        counts = np.bincount(used.reshape(-1), minlength=int(self.lobes) + 1)
        return {"lobes_used": {str(i): int(c) for i, c in enumerate(counts)}}


# --- internal parametrisation: residual and analytic Jacobian ----------------------------------------------------


def _unpack(shared):
    """``shared`` is ``lights [L, 3]`` (``kappa = 0``: the third parameter is ``g``) or ``(lights, kappa)``."""
    if isinstance(shared, (tuple, list)):
        return shared[0], shared[1]
    return shared, 0.0


def _lobe_values(theta, shared):
    """Per-lobe values ``[L, k, *batch]`` and the pieces of their derivatives, ``theta`` ``[4k, *batch]`` =
    (p, q, h, n) x k with ``g = h + n kappa`` (``shared`` = ``lights`` or ``(lights, kappa)``, see
    :func:`lobe_residual`); trailing batch dimensions broadcast (the batched LM passes ``[4k, B]``).  The
    returned ``log_dot`` is ``log(dot) + kappa``."""
    lights, kappa = _unpack(shared)
    t = theta.reshape((-1, 4) + theta.shape[1:])
    p, q, h, n = t[:, 0], t[:, 1], t[:, 2], t[:, 3]  # [k, *batch]
    expand = (slice(None), None) + (None,) * (theta.ndim - 1)
    lx, ly, lz = lights[:, 0][expand], lights[:, 1][expand], lights[:, 2][expand]  # [L, 1, 1...]
    inv_r = jax.lax.rsqrt(1.0 + p * p + q * q)
    dot = (lx * p + ly * q + lz) * inv_r  # [L, k, *batch]
    positive = dot > 0
    dot_c = jnp.maximum(dot, _DOT_MIN)
    log_dot = jnp.log(dot_c) + kappa
    value = jnp.where(positive, jnp.exp(jnp.clip(h + n * log_dot, -87.0, MAX_LOG)), 0.0)
    return value, dot, dot_c, log_dot, p, q, n, inv_r, lx, ly


def lobe_residual(theta, y, shared):
    """Residual ``[L, *batch]`` = model - data of normalised fields ``y`` ``[L, *batch]``, ``theta``
    ``[4k, *batch]`` (one field: no batch dimensions).

    ``shared``: the lights ``[L, 3]`` (theta = (p, q, g, n) per lobe), or ``(lights, kappa)``: theta = (p, q, h, n)
    with ``h = g - n kappa`` the log of the lobe's value at the angle ``acos(exp(-kappa))`` off its axis (the
    parametrisation of the half-spacing peak bound, module docstring)."""
    value = _lobe_values(theta, shared)[0]
    return jnp.sum(value, axis=1) - y


def lobe_jacobian(theta, y, shared):
    """Analytic ``d residual / d theta`` ``[L, 4k, *batch]`` of :func:`lobe_residual`.

    ``d/dh = f``, ``d/dn = f (log(dot) + kappa)``, ``d/dp = f n / dot * (lx - dot p / r) / r`` (same for q with
    ly), with ``r = sqrt(1 + p^2 + q^2)`` (``kappa = 0``: h = g).
    """
    value, dot, dot_c, log_dot, p, q, n, inv_r, lx, ly = _lobe_values(theta, shared)
    d_dot = value * n / dot_c
    d_p = d_dot * (lx - dot * p * inv_r) * inv_r
    d_q = d_dot * (ly - dot * q * inv_r) * inv_r
    g_col = value
    n_col = value * log_dot
    # Columns in parameter order (p, q, h, n) per lobe, stacked once (no reshape: XLA can slice it back).
    cols = [c[:, i] for i in range(value.shape[1]) for c in (d_p, d_q, g_col, n_col)]
    return jnp.stack(cols, axis=1)


def _axis_to_pq(direction):
    """``(p, q)`` ``[B, 2]`` of unit axes ``[B, 3]`` (z pushed to >= 1/PQ_MAX so the axis is representable)."""
    z = jnp.maximum(direction[:, 2], 1.0 / PQ_MAX)
    return jnp.clip(direction[:, :2] / z[:, None], -PQ_MAX, PQ_MAX)


def _new_lobe(field, lights, score):
    """Initial ``(p, q, g, n)`` ``[B, 4]`` of a lobe on the strongest peak of ``score`` ``[B, L]``, sized on
    ``field`` ``[B, L]`` (the normalised data or the current residual)."""
    direction, index, _ = pinit.principal_directions(score, lights, 1)
    direction = direction[:, 0]
    peak = jnp.take_along_axis(field, index, axis=-1)[:, 0]
    peak = jnp.maximum(peak, 1e-3)
    n = pinit.peak_exponent(field, lights, direction, peak)
    return jnp.concatenate([_axis_to_pq(direction), jnp.log(peak)[:, None], n[:, None]], axis=-1)


def _broad_lobe(field, lights):
    """Initial broad lobe ``[B, 4]``: axis of the linear (low-pass) fit, exponent 1, peak = field maximum."""
    direction = pinit.cosine_direction(field, lights)
    peak = jnp.maximum(jnp.max(field, axis=-1), 1e-3)
    return jnp.concatenate([_axis_to_pq(direction), jnp.log(peak)[:, None], jnp.ones_like(peak)[:, None]],
                           axis=-1)


def initial_theta(normalised, lights, k: int):
    """Joint (unstaged) principal-direction start ``[B, 4k]`` for normalised fields ``[B, L]``: the broad
    low-pass lobe plus lobes on the ``k - 1`` separated high-pass peaks (exponent from the peak width, scale
    from the high-pass peak value).  :func:`fit_fields` stages instead; this is the start of a single k-lobe LM
    solve (benchmarks compare solvers on it)."""
    normalised = jnp.asarray(normalised, jnp.float32)
    lights = jnp.asarray(lights, jnp.float32)
    high = pinit.highpass(normalised, pinit.lowpass_matrix(np.asarray(lights)))
    parts = [_broad_lobe(normalised, lights)]
    if k > 1:
        direction, index, _ = pinit.principal_directions(high, lights, k - 1)
        for i in range(k - 1):
            peak = jnp.maximum(jnp.take_along_axis(high, index[:, i:i + 1], axis=-1)[:, 0], 1e-3)
            n = pinit.peak_exponent(high, lights, direction[:, i], peak)
            parts.append(jnp.concatenate([_axis_to_pq(direction[:, i]), jnp.log(peak)[:, None], n[:, None]],
                                         axis=-1))
    return jnp.concatenate(parts, axis=-1)


def lobe_exponent_bound(lights) -> float:
    """Largest klobe exponent the light sampling ``lights [L, 3]`` (the fitted lights) resolves:
    :func:`btfbench.models.lafortune.exponent_bound` (FWHM of ``cos(angle)^n`` >= the mean nearest-neighbour
    light spacing; a klobe lobe has exactly that shape), within ``[N_MIN, N_MAX]``."""
    return float(min(N_MAX, max(N_MIN, exponent_bound(lights))))


class _Limits(NamedTuple):
    """What bounds a fit: ``peak_max`` and ``n_max`` of :func:`bounds`, ``kappa`` of :func:`lobe_residual`."""

    peak_max: float
    n_max: float
    kappa: float


def peak_kappa(lights, peak_reference: str = "half_spacing") -> float:
    """``kappa = -log cos(d / 2)`` of the mean nearest-neighbour spacing ``d`` of ``lights [L, 3]``
    (``"half_spacing"``; from :func:`btfbench.models.lafortune.exponent_bound`, whose ``n`` has
    ``cos(d / 2)^n = 1/2``: ``kappa = ln 2 / n``), or 0 (``"axis"``: the bound is on the peak itself)."""
    if peak_reference not in PEAK_REFERENCES:
        raise ValueError(f"peak_reference must be one of {PEAK_REFERENCES}, got {peak_reference!r}")
    return float(np.log(2.0) / exponent_bound(lights)) if peak_reference == "half_spacing" else 0.0


def bounds(k: int, peak_max: float = PEAK_MAX, n_max: float = N_MAX):
    """Box bounds ``(lower [4k], upper [4k])`` of the internal parameters ``(p, q, h, n)`` per lobe:
    ``|p|, |q| <= PQ_MAX``, ``G_MIN <= h <= log(peak_max)``, ``N_MIN <= n <= n_max`` (module docstring; ``h``
    is ``g`` when ``kappa = 0``)."""
    g_max = float(np.log(peak_max))
    lower = np.tile(np.array([-PQ_MAX, -PQ_MAX, G_MIN, N_MIN], np.float32), k)
    upper = np.tile(np.array([PQ_MAX, PQ_MAX, g_max, n_max], np.float32), k)
    return to_device(lower), to_device(upper)


def light_bucket(n_lights: int, small: bool = False) -> int:
    """Light count the LM solves are compiled for: for a ``small`` fit (at most :data:`SMALL_FIELDS`
    fields) the next power of two, at least :data:`SMALL_LIGHT_BUCKET`; else ``n_lights`` (a large fit
    amortises its compiles, and padding would cost it compute in every iteration; module docstring, "Compiled
    shapes")."""
    if small:
        return max(SMALL_LIGHT_BUCKET, 1 << (int(n_lights) - 1).bit_length())
    return int(n_lights)


def _pad_lights(lights, n_padded: int) -> np.ndarray:
    """``lights [L, 3]`` followed by copies of :data:`PAD_LIGHT` -> ``[n_padded, 3]`` float32."""
    lights = np.asarray(lights, np.float32)
    extra = np.tile(np.asarray(PAD_LIGHT, np.float32), (n_padded - lights.shape[0], 1))
    return np.concatenate([lights, extra], axis=0)


def _pad_axis(fields, n_padded: int):
    """``fields [B, L]`` with zeros appended on the light axis -> ``[B, n_padded]``."""
    return jnp.pad(fields, ((0, 0), (0, n_padded - fields.shape[1])))


def _solve(theta0, target, lights_padded, options, limits: _Limits):
    """One LM solve of internal ``theta0 [B, 4k]`` (``(p, q, h, n)``) on normalised fields ``target [B, Lp]`` at
    ``lights_padded [Lp, 3]``, padded on the light axis to :func:`light_bucket` (module docstring: the padded
    residual and Jacobian rows are exactly 0; the returned loss is the mean over all ``Lp`` rows, which only the
    comparisons between solves of the same fields read)."""
    lower, upper = bounds(theta0.shape[1] // 4, limits.peak_max, limits.n_max)
    shared = (lights_padded, jnp.asarray(limits.kappa, jnp.float32))
    return solve_batched(lobe_residual, theta0, target, options, jacobian_fn=lobe_jacobian, lower=lower,
                         upper=upper, shared=shared, broadcasting=True)


def _model(theta, lights, kappa=0.0):
    """Normalised model ``[B, L]`` of internal ``theta [B, 4k]`` at ``lights [L, 3]``."""
    shared = (lights, jnp.asarray(kappa, jnp.float32))
    return jax.vmap(lambda t: jnp.sum(_lobe_values(t, shared)[0], axis=-1))(theta)


def _pad_null(theta, k: int):
    """``theta [B, 4j]`` with ``k - j`` null lobes appended -> ``[B, 4k]``."""
    missing = k - theta.shape[1] // 4
    if missing <= 0:
        return theta
    null = jnp.broadcast_to(jnp.tile(jnp.asarray(_NULL_LOBE, theta.dtype), missing), (theta.shape[0], 4 * missing))
    return jnp.concatenate([theta, null], axis=-1)


def _null_where(theta, null):
    """``theta [B, 4j]`` with the rows ``null [B]`` (dark fields, padded rows) replaced by null lobes: on an
    all-zero field that start is stationary, so the LM is done with it before its first step."""
    nulls = jnp.tile(jnp.asarray(_NULL_LOBE, theta.dtype), theta.shape[1] // 4)
    return jnp.where(null[:, None], nulls, theta)


def _inside(lobe, kappa, h_cap):
    """New-lobe starts ``[B, 4j]`` given as ``(p, q, g, n)`` -> internal ``(p, q, h, n)``, ``h = g - n kappa``
    at most ``h_cap`` = ``log(START_PEAK * peak_max)`` (see :data:`START_PEAK`)."""
    t = lobe.reshape(lobe.shape[0], -1, 4)
    h = jnp.minimum(t[..., 2] - t[..., 3] * kappa, h_cap)
    return t.at[..., 2].set(h).reshape(lobe.shape)


# The steps between the LM solves, each one jitted function (compiled once per shape; run op by op they cost
# about a hundred small compilations per light count).  The solves themselves stay outside jit, so that the
# batched backend can compact its active set between rounds.


@fast_compile_jit(static_argnames=("n_padded",))
def _first_starts(normalised, dark, lights, lowpass, kappa, h_cap, n_padded: int):
    """Stage 1: the two candidate starts ``[2B, 4]`` (the broad low-pass lobe, then the lobe on the strongest
    high-pass peak) and the target ``[2B, n_padded]`` they are solved on, for normalised fields ``[B, L]``."""
    high = pinit.highpass(normalised, lowpass)
    starts = jnp.concatenate([_broad_lobe(normalised, lights), _new_lobe(normalised, lights, high)], axis=0)
    target = _pad_axis(normalised, n_padded)
    return (_null_where(_inside(starts, kappa, h_cap), jnp.concatenate([dark, dark])),
            jnp.concatenate([target, target], axis=0))


@fast_compile_jit
def _better_candidate(result: LMResult):
    """Per field the better of the two stage-1 solves ``result`` (``[2B]`` problems): ``(theta [B, 4], loss,
    converged, iterations, fallback)`` ``[B]`` (iterations: the larger, fallback: both)."""
    b = result.params.shape[0] // 2
    first_better = result.loss[:b] <= result.loss[b:]
    theta = jnp.where(first_better[:, None], result.params[:b], result.params[b:])
    loss = jnp.where(first_better, result.loss[:b], result.loss[b:])
    converged = jnp.where(first_better, result.converged[:b], result.converged[b:])
    iterations = jnp.maximum(result.iterations[:b], result.iterations[b:])
    return theta, loss, converged, iterations, result.fallback[:b] & result.fallback[b:]


@fast_compile_jit
def _next_start(theta, normalised, dark, lights, lowpass, kappa, h_cap):
    """Stage j: ``theta [B, 4(j-1)]`` plus a lobe on the strongest high-pass peak of the residual -> ``[B, 4j]``."""
    unexplained = normalised - _model(theta, lights, kappa)
    lobe = _inside(_new_lobe(unexplained, lights, pinit.highpass(unexplained, lowpass)), kappa, h_cap)
    return _null_where(jnp.concatenate([theta, lobe], axis=-1), dark)


@fast_compile_jit
def _keep_better(stage: LMResult, theta, loss, converged, iterations, fallback):
    """Stage j's solve where it fits better than stage j-1 (``theta [B, 4(j-1)]``), else stage j-1 plus a null
    lobe: ``(theta [B, 4j], loss, converged, iterations, fallback)`` ``[B]``."""
    keep_new = stage.loss <= loss
    theta = jnp.where(keep_new[:, None], stage.params, _pad_null(theta, theta.shape[1] // 4 + 1))
    converged = jnp.where(keep_new, stage.converged, converged)
    return (theta, jnp.minimum(stage.loss, loss), converged, iterations + stage.iterations,
            fallback | stage.fallback)


def _fit_normalised(fields, dark, lights, k, options, lowpass, init, limits, n_padded):
    """Staged (or, ``init="fixed"``, single) fit of normalised fields ``[B, L]`` (``dark [B]``: all-zero or dark
    fields, started on null lobes) at ``lights [L, 3]``, the light axis of the solves padded to ``n_padded >= L``
    (:func:`light_bucket`).

    Returns ``(stages, iterations [B], fallback [B])``: ``stages`` lists ``(theta [B, 4j], converged [B])`` for
    j = 1..k (the stage-j solution; ``init="fixed"``: one entry, j = k); ``iterations`` is the sum over stages.
    """
    b = fields.shape[0]
    lights_host = np.asarray(lights, np.float32)
    lights_padded = to_device(_pad_lights(lights_host, n_padded))
    lights = to_device(lights_host)
    lowpass = to_device(lowpass)
    kappa = to_device(limits.kappa, jnp.float32)
    h_cap = to_device(np.log(START_PEAK * limits.peak_max), jnp.float32)
    if init == "fixed":
        # A data-independent guess: all lobes at the normal, exponents 1, 10, 20, 30, equal peaks.
        guess = np.concatenate([[0.0, 0.0, np.log(0.5 / k), 1.0 + 10.0 * i] for i in range(k)]).astype(np.float32)
        start = _null_where(_inside(jnp.broadcast_to(jnp.asarray(guess), (b, 4 * k)), kappa, h_cap), dark)
        result = _solve(start, _pad_axis(fields, n_padded), lights_padded, options, limits)
        return [(result.params, result.converged)], result.iterations, result.fallback
    session = memo.active()
    key = None
    if session is not None:
        key = memo.content_key("klobe-stages", np.asarray(fields), np.asarray(dark), lights_host, np.asarray(lowpass),
                               n_padded, options, limits)
    stored = [] if key is None else session.stages(key, k)
    if stored:  # stages 1..J of an earlier fit on exactly these fields and settings (fitting/memo.py)
        theta, loss, converged, iterations, fallback = (to_device(x) for x in stored[-1])
        stages = [(to_device(s[0]), to_device(s[2])) for s in stored]
        target = _pad_axis(fields, n_padded)  # the values of the first stage's target2[:b]
    else:
        starts, target2 = _first_starts(fields, dark, lights, lowpass, kappa, h_cap, n_padded)
        theta, loss, converged, iterations, fallback = _better_candidate(
            _solve(starts, target2, lights_padded, options, limits))
        target = target2[:b]
        stages = [(theta, converged)]
        if key is not None:
            session.put(key, 1, (theta, loss, converged, iterations, fallback))
    for j in range(len(stages) + 1, k + 1):
        start = _next_start(theta, fields, dark, lights, lowpass, kappa, h_cap)
        stage = _solve(start, target, lights_padded, options, limits)
        theta, loss, converged, iterations, fallback = _keep_better(stage, theta, loss, converged, iterations,
                                                                    fallback)
        stages.append((theta, converged))
        if key is not None:
            session.put(key, j, (theta, loss, converged, iterations, fallback))
    return stages, iterations, fallback


def internal_to_pinned(theta, scale, kappa: float = 0.0):
    """Pinned ``(a, b, c, n)`` ``[B, k, 4]`` from internal ``theta`` ``[B, 4k]`` = ``(p, q, h, n)`` per lobe of
    fields normalised by ``scale`` ``[B]``: ``(a, b, c) = u * exp((g + log scale) / n)`` with ``g = h + n kappa``
    (exponent clipped to :data:`MAX_LOG`; ``kappa = 0``: the third parameter is ``g``)."""
    t = theta.reshape(theta.shape[0], -1, 4)
    p, q, n = t[..., 0], t[..., 1], t[..., 3]
    g = t[..., 2] + n * kappa
    axis = jnp.stack([p, q, jnp.ones_like(p)], axis=-1) * jax.lax.rsqrt(1.0 + p * p + q * q)[..., None]
    length = jnp.exp(jnp.minimum((g + jnp.log(scale)[:, None]) / n, MAX_LOG))
    return jnp.concatenate([axis * length[..., None], n[..., None]], axis=-1)


def lobes_used(lobes) -> np.ndarray:
    """Lobes in use per field: pinned ``lobes [..., k, 4]`` -> ``[...]`` int, counting the lobes whose peak
    ``|(a, b, c)|^n`` is at least :data:`NULL_PEAK` x the field's largest lobe peak (0 for a dark field's
    all-zero lobes).  Null lobes (a stage that did not improve, a k not chosen by ``select="cv"``) have e^-30."""
    lobes = np.asarray(lobes, np.float64)
    length = np.linalg.norm(lobes[..., :3], axis=-1)
    with np.errstate(divide="ignore"):
        log_peak = lobes[..., 3] * np.log(length)  # -inf for a zero lobe
    top = np.max(log_peak, axis=-1, keepdims=True)
    used = np.isfinite(log_peak) & (log_peak >= top + np.log(NULL_PEAK))
    return used.sum(axis=-1).astype(np.int64)


def cv_folds(n_lights: int, folds: int, seed: int = 0) -> np.ndarray:
    """Fold of each fitted light ``[L]`` (int, ``0..folds-1``): a seeded random permutation dealt round-robin,
    so fold sizes differ by at most one."""
    if not 2 <= folds <= n_lights:
        raise ValueError(f"select='cv' needs 2 <= folds <= fitted lights, got {folds} folds for {n_lights} lights")
    order = np.random.default_rng(seed).permutation(n_lights)
    fold_of = np.empty(n_lights, np.int64)
    fold_of[order] = np.arange(n_lights) % folds
    return fold_of


def fit_fields(fields, lights, k: int, options: LMOptions, init: str = "principal", peak_max: float = PEAK_MAX,
               exponent_max: float | None = None, select: str = "fixed", folds: int = CV_FOLDS, seed: int = 0,
               peak_reference: str = "half_spacing", all_lights: int | None = None):
    """Fit k lobes to reflectance fields ``fields`` ``[B, L]`` (luminance) at ``lights`` ``[L, 3]`` (unit, tangent
    frame, z = normal; the fitted lights).

    ``init``: ``"principal"`` (the staged principal-direction initialisation of the module docstring) or
    ``"fixed"`` (a data-independent guess, for comparison).  ``peak_max``: largest value of a lobe at
    ``peak_reference`` (``"half_spacing"``: half the mean light spacing off its axis; ``"axis"``: its peak)
    relative to the field's maximum (module docstring); ``exponent_max``: largest exponent (``None``:
    :func:`lobe_exponent_bound` of ``lights``; capped at :data:`N_MAX`); ``select``: ``"fixed"`` (k lobes) or
    ``"cv"`` (per field the k' <= k chosen by cross-validation on ``folds`` folds of ``lights``, seeded by
    ``seed``; needs ``init="principal"``; module docstring).  ``all_lights``: the light count of the BTF that
    ``lights`` were taken from (``None``: these are all): a fit of more than :data:`SMALL_FIELDS` and at most
    :data:`SHARED_SHAPE_FIELDS` fields runs the solves compiled for that count (the padding changes the fit by
    float round-off only).

    Returns ``(lobes [B, k, 4] float32 pinned (a, b, c, n), stats)`` with stats ``converged``, ``iterations``
    (every LM iteration spent on the field, CV folds included), ``loss`` (mean squared luminance residual of the
    pinned parameters), ``fallback`` and ``lobes_used`` (:func:`lobes_used`) -> ``[B]`` numpy arrays.

    ``options`` must be resolved LM settings (no ``"auto"`` / ``None``; the seam raises ``ValueError``
    otherwise): ``btfbench.fitting.driver.resolved_fit_options(KLobe(k), FitOptions(lm=...)).lm``, or
    ``LMOptions.resolved(**LM_DEFAULTS)`` for klobe's preferences.  Fields whose maximum is at most
    :data:`btfbench.data.chunks.DARK_LUMINANCE` are dark (null lobes, not fitted).
    """
    if select not in SELECTIONS:
        raise ValueError(f"select must be one of {SELECTIONS}, got {select!r}")
    if select == "cv" and init != "principal":
        raise ValueError("select='cv' scores the stages of the staged fit: it needs init='principal'")
    fields = np.asarray(fields, dtype=np.float32)
    lights = np.asarray(lights, dtype=np.float32)
    n_fields = fields.shape[0]
    n_max = lobe_exponent_bound(lights) if exponent_max is None else float(min(N_MAX, exponent_max))
    limits = _Limits(float(peak_max), n_max, peak_kappa(lights, peak_reference))
    lowpass = pinit.lowpass_matrix(lights)
    cv = None
    if select == "cv" and k > 1:
        fold_of = cv_folds(len(lights), int(folds), seed)
        cv = [(fold_of != f, to_device(pinit.lowpass_matrix(lights[fold_of != f]))) for f in range(int(folds))]
    small = n_fields <= SMALL_FIELDS
    batch = min(MAX_BATCH, max(SMALL_BATCH if small else 64, 1 << int(np.ceil(np.log2(max(n_fields, 1))))))
    # The light count whose shapes the solves of a chunk of at most SHARED_SHAPE_FIELDS fields share (module
    # docstring, "Compiled shapes"): the fit's for its CV folds, and the BTF's unless the fit is small (a small
    # fit's power-of-two buckets are shared across light counts anyway; an RTI capture is fitted on some of its
    # lights only).  0: every solve keeps its own light count.
    full_count = len(lights) if small or all_lights is None else max(len(lights), int(all_lights))
    shared_count = full_count if n_fields <= SHARED_SHAPE_FIELDS else 0

    def n_padded(count: int) -> int:
        return light_bucket(max(int(count), shared_count), small)

    if n_fields <= ONE_WIDTH_FIELDS and options.narrow_tail:
        options = dataclasses.replace(options, narrow_tail=False)
    out_lobes = np.empty((n_fields, k, 4), np.float32)
    out = {"converged": np.empty(n_fields, bool), "iterations": np.empty(n_fields, np.int32),
           "loss": np.empty(n_fields, np.float32), "fallback": np.empty(n_fields, bool)}
    def one(start):
        part = fields[start:start + batch]
        m = part.shape[0]
        if m < batch:
            part = np.concatenate([part, np.zeros((batch - m, part.shape[1]), np.float32)], axis=0)
        lobes, stats = _fit_batch(to_device(part), lights, k, options, to_device(lowpass), init, limits, cv,
                                  n_padded)
        out_lobes[start:start + m] = np.asarray(lobes)[:m]
        for name, value in stats.items():
            out[name][start:start + m] = np.asarray(value)[:m]

    # The batches are independent: solved side by side on the threads the fit driver lends a one-tile fit
    # (btfbench.fitting.threads), each by the same programs on the same inputs whichever thread takes it.
    fit_threads.map_ordered(one, range(0, n_fields, batch), fit_threads.lent())
    out["lobes_used"] = lobes_used(out_lobes)
    return out_lobes, out


@fast_compile_jit
def _normalise(fields):
    """``(clean [B, L], normalised [B, L], scale [B], dark [B], bad [B])``: non-finite fields zeroed, each
    divided by its maximum (1 for dark fields)."""
    bad = ~jnp.all(jnp.isfinite(fields), axis=-1)
    clean = jnp.where(bad[:, None], 0.0, fields)
    scale = jnp.max(clean, axis=-1)
    dark = scale <= DARK_LUMINANCE
    scale = jnp.where(dark, 1.0, scale)
    return clean, clean / scale[:, None], scale, dark, bad


def _cv_choice(clean, dark, lights, k, options, limits, cv, n_padded):
    """Per field the index ``j - 1`` ``[B]`` of the chosen stage j in 1..k, by the one-standard-error rule on
    the folds ``cv`` (``[(train mask [L], lowpass of the training lights)]``): the smallest j whose validation
    squared error, summed over all fitted lights, is at most the smallest one plus its standard error
    (``sqrt(L var)`` of the per-light squared errors); also the LM iterations spent ``[B]``."""
    sse = jnp.zeros((k, clean.shape[0]), jnp.float32)
    sq_sq = jnp.zeros((k, clean.shape[0]), jnp.float32)
    iterations = jnp.zeros(clean.shape[0], jnp.int32)
    # Each fold is normalised by the maximum over *all* fitted lights, as the final fit is: the peak bound is
    # then the same for the fold fits as for the fit they choose for (with the training maximum instead, a held-
    # out brightest sample tightened the bound and k = 1 lost to stacked lobes on one-lobe fields).
    _, _, scale, _, _ = _normalise(clean)
    kappa = to_device(limits.kappa, jnp.float32)
    for train, lowpass in cv:
        train_idx, test_idx = to_device(np.flatnonzero(train)), to_device(np.flatnonzero(~train))
        normalised, truth = _fold_split(clean, scale, train_idx, test_idx)
        stages, its, _ = _fit_normalised(normalised, dark, to_device(lights[train]), k, options, lowpass,
                                         "principal", limits, n_padded(int(train.sum())))
        iterations = iterations + its
        fold_sse, fold_sq_sq = _fold_errors(tuple(theta for theta, _ in stages), scale, to_device(lights[~train]),
                                            truth, kappa)
        sse, sq_sq = sse + fold_sse, sq_sq + fold_sq_sq
    return _one_se_choice(sse, sq_sq, to_device(float(len(lights)), jnp.float32)), iterations


# The CV steps around the fold fits are jitted (compiled per fold shape) rather than run op by op (about a
# hundred small compiles per capture, 4-6 s on a 2-core CPU).


@fast_compile_jit
def _fold_split(clean, scale, train_idx, test_idx):
    """``(training fields normalised by scale [B, L_train], held-out fields [B, L_test])`` of ``clean [B, L]``."""
    return clean[:, train_idx] / scale[:, None], clean[:, test_idx]


@fast_compile_jit
def _fold_errors(thetas, scale, test_lights, truth, kappa):
    """Per stage j the held-out squared error summed over the fold's lights, and the sum of its squares:
    ``(sse [k, B], sq_sq [k, B])`` for the stage solutions ``thetas`` (``[B, 4j]`` each)."""
    sse, sq_sq = [], []
    for theta in thetas:
        squared = jnp.square(scale[:, None] * _model(theta, test_lights, kappa) - truth)
        sse.append(jnp.sum(squared, axis=-1))
        sq_sq.append(jnp.sum(squared * squared, axis=-1))
    return jnp.stack(sse), jnp.stack(sq_sq)


@fast_compile_jit
def _one_se_choice(sse, sq_sq, n):
    """Index ``[B]`` of the smallest stage whose ``sse [k, B]`` is within one standard error of the smallest."""
    se = jnp.sqrt(jnp.maximum(sq_sq / n - jnp.square(sse / n), 0.0) * n)
    best = jnp.argmin(sse, axis=0)
    limit = jnp.take_along_axis(sse + se, best[None], axis=0)
    return jnp.argmax(sse <= limit, axis=0)


@fast_compile_jit
def _finish(theta, converged, iterations, fallback, clean, scale, dark, bad, lights, kappa):
    """Pinned lobes ``[B, k, 4]`` of the internal ``theta [B, 4k]`` and the per-field stats (``loss``: mean
    squared luminance residual of the pinned lobes at the unpadded ``lights [L, 3]``); dark and non-finite
    fields get the lobes ``(0, 0, 0, 1)``."""
    lobes = internal_to_pinned(theta, scale, kappa)
    null = dark | bad
    lobes = jnp.where(null[:, None, None], jnp.asarray([0.0, 0.0, 0.0, 1.0], lobes.dtype), lobes)
    lobes = jnp.where(jnp.isfinite(lobes), lobes, 0.0)
    residual = klobe_luminance(lobes[:, None], lights[None]) - clean
    loss = jnp.where(bad, LOSS_NONFINITE, jnp.mean(residual * residual, axis=-1))
    stats = {"converged": (converged | dark) & ~bad, "iterations": jnp.where(null, 0, iterations),
             "loss": loss, "fallback": (fallback & ~dark) | bad}
    return lobes, stats


def _fit_batch(fields, lights, k, options, lowpass, init, limits, cv, n_padded):
    """``n_padded(L) ->`` the light bucket of the solves of a fit on ``L`` of the lights (:func:`fit_fields`)."""
    # Not jitted as a whole: each LM solve is, and staying outside jit lets the batched backend compact its
    # active set between rounds (it needs concrete convergence flags).
    clean, normalised, scale, dark, bad = _normalise(fields)
    stages, iterations, fallback = _fit_normalised(normalised, dark, lights, k, options, lowpass, init, limits,
                                                   n_padded(len(lights)))
    if cv is None:
        theta, converged = stages[-1]
    else:
        chosen, cv_iterations = _cv_choice(clean, dark, lights, k, options, limits, cv, n_padded)
        iterations = iterations + cv_iterations
        every = jnp.stack([_pad_null(t, k) for t, _ in stages])  # [k, B, 4k]
        theta = jnp.take_along_axis(every, chosen[None, :, None], axis=0)[0]
        converged = jnp.take_along_axis(jnp.stack([c for _, c in stages]), chosen[None], axis=0)[0]
    return _finish(theta, converged, iterations, fallback, clean, scale, dark, bad, to_device(lights),
                   to_device(limits.kappa, jnp.float32))
