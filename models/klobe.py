"""``klobe``: the paper's non-linear reflectance-field model (Meseth, Mueller, Klein 2003, eq. 1).

Per view v (reflectance field RF_v) and texel x, luminance at light l (tangent frame, z = normal, l pointing
away from the surface)::

    RF_v(x, l) ~ sum_{i=1..k} max(a_i lx + b_i ly + c_i lz, 0) ** n_i

Pinned layout: ``params["lobes"]`` ``[V, H, W, k, 4]`` = (a, b, c, n) per lobe.  This module holds the model;
its parts by job:

* :mod:`btfbench.models.klobe_spec`: the spec (options, ranges, LM preferences), read without jax;
* :mod:`btfbench.models.klobe_params`: the evaluation (:func:`klobe_luminance`, overflow-safe), the internal
  parametrisation the fit works in, its residual, analytic Jacobian and bounds (which keep a lobe from
  blowing up between the fitted lights), the pinned form;
* :mod:`btfbench.models.klobe_fit`: the starts, the staged fit (more lobes never fit worse), the per-field
  choice of k by cross-validation (``select="cv"``) and the compiled-shape buckets;
* :mod:`btfbench.models.buckets`: the shape buckets shared with ``lafortune``.

The names of those modules that other code uses are importable from here too.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from btfbench.models.base import Model
from btfbench.models.buckets import SMALL_LIGHT_BUCKET, light_bucket
from btfbench.models.klobe_fit import (MAX_BATCH, ONE_WIDTH_FIELDS, PAD_LIGHT, SHARED_SHAPE_FIELDS, SMALL_BATCH,
                                       SMALL_FIELDS, cv_folds, fit_fields, initial_theta)
from btfbench.models.klobe_params import (LEGACY_BOUNDS, MAX_LOG, N_MAX, bounds, internal_to_pinned,
                                          klobe_luminance, lobe_exponent_bound, lobe_jacobian, lobe_residual,
                                          lobes_used, peak_kappa)
from btfbench.models.klobe_spec import (CV_FOLDS, LM_DEFAULTS, N_MIN, PEAK_MAX, PEAK_REFERENCES, SELECTIONS,
                                        SPEC)
from btfbench.models.registry import register
from btfbench.models.spec import ModelSpec

__all__ = ["KLobe", "klobe_luminance", "lobe_residual", "lobe_jacobian", "fit_fields", "internal_to_pinned",
           "initial_theta", "bounds", "lobes_used", "light_bucket", "lobe_exponent_bound", "peak_kappa", "cv_folds",
           "N_MIN", "N_MAX", "MAX_LOG", "PEAK_MAX", "PEAK_REFERENCES", "LEGACY_BOUNDS", "CV_FOLDS", "SELECTIONS",
           "SMALL_LIGHT_BUCKET", "SHARED_SHAPE_FIELDS", "PAD_LIGHT", "SMALL_FIELDS", "SMALL_BATCH", "ONE_WIDTH_FIELDS",
           "MAX_BATCH", "LM_DEFAULTS"]


@register
@dataclass(frozen=True)
class KLobe(Model):
    """Sum of ``lobes`` cosine-power lobes per reflectance field and texel (paper eq. 1).

    ``peak_max``: largest value of a lobe at ``peak_reference`` (``"half_spacing"``: half the mean fitted-light
    spacing off its axis; ``"axis"``: its peak), relative to the field's largest fitted sample; ``exponent_max``:
    largest exponent (``None``: :func:`lobe_exponent_bound` of the fitted lights); ``select``: ``"cv"`` (the
    default: per field the k <= ``lobes`` chosen by cross-validation on ``folds`` folds of the fitted lights;
    :mod:`btfbench.models.klobe_fit`) or ``"fixed"`` (``lobes`` lobes everywhere, the staged fit: the paper's
    model, which its configs state).  With fixed k, more lobes can lose held-out accuracy against k = 1 on real
    captures; the per-field choice does not (``docs/reference/models.md``).  ``LEGACY_BOUNDS`` gives wider bounds.
    """

    lobes: int = 2
    peak_max: float = PEAK_MAX
    peak_reference: str = "half_spacing"
    exponent_max: float | None = None
    select: str = "cv"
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

    @classmethod
    def legacy_options(cls, options: dict) -> dict:
        """A fit stored before ``select`` existed used fixed k."""
        return {"select": "fixed", **options}

    @property
    def label(self) -> str:
        """``klobe(lobes=k)`` plus the options that differ from their defaults (``options()`` keeps them all),
        ``select`` shown when it is ``cv`` (:meth:`~btfbench.models.spec.ModelSpec.label_options`): the paper's
        fixed k is ``klobe(lobes=k)``, the default per-field choice ``klobe(lobes=k,select=cv)``."""
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        given = {k: v for k, v in self.options().items() if k in ("lobes", "select") or v != defaults[k]}
        return "klobe(" + ",".join(f"{k}={v}" for k, v in self.spec.label_options(given).items()) + ")"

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
