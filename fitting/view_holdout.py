"""Held-out views: fit on a subset of the measured views, score the views the renderer interpolates.

A rendered frame rarely looks from a measured view: the shared shader blends the model's fields of the 4
nearest measured views (Meseth et al. 2003, section 5.4, eq. 3) with the weights of
:func:`btfbench.data.directions.nearest4` on the fit's view sampling (the cube maps of :mod:`btfbench.gpu.cubemap`
hold exactly those weights).  :func:`view_holdout` measures that error: it fits a model on every ``every``-th
azimuth of each view ring (:func:`view_split`; the pole and rings whose azimuth count ``every`` does not
divide are kept whole, so the fitted views are again a ring sampling), and scores the held-out views with
:func:`btfbench.fitting.evaluation.score`, which reconstructs a view that is not one of the fit's by that same
4-nearest interpolation of the fitted views (per-texel models, ``lafortune``, are evaluated at the view itself).

The floor is the ``raw`` model (:func:`raw_baseline`): the measured data of the fitted views, interpolated the
same way.  A model cannot beat it by much at the held-out views (only through its own smoothing), so
``model - raw`` is the part of a rendered frame's error the model adds.

Frames: directions in the tangent frame (z = normal), pointing away from the surface.
"""

from __future__ import annotations

import time

import numpy as np

from btfbench.data.container import BTF
from btfbench.data.directions import Sampling
from btfbench.fitting.driver import fit_btf
from btfbench.fitting.evaluation import score
from btfbench.fitting.options import FitOptions
from btfbench.models import get_model

__all__ = ["view_split", "view_holdout", "raw_baseline"]


def view_split(sampling: Sampling, every: int = 2) -> tuple[np.ndarray, np.ndarray, Sampling]:
    """Split the views ``sampling`` ``[V]`` into fitted and held-out ones.

    Ring samplings (UBO2003, UBO2014): in each ring of ``n`` azimuths with ``n % every == 0`` (and ``n > 1``)
    the azimuths ``0, every, 2 every, ...`` (from the ring's offset) are fitted and the others held out; the
    fitted ones form the ring ``n / every`` at the same offset.  Other rings (the pole) are fitted whole.
    Arbitrary sets: every ``every``-th view in index order is fitted (the 4-nearest rule on them is then the
    inverse-angle one, as the renderer uses for such a set).

    Returns ``(fitted [V'] int64, heldout [V - V'] int64, fitted_sampling)``; ``fitted_sampling`` is the
    :class:`Sampling` of the fitted views (ring structure kept), in the order of ``fitted``.  Raises
    ``ValueError`` when nothing would be held out (one view, or ``every < 2``).
    """
    every = int(every)
    if every < 2:
        raise ValueError(f"every must be >= 2 (every-th azimuth fitted), got {every}")
    n = len(sampling)
    if not sampling.is_ring:
        fitted = np.arange(0, n, every)
        heldout = np.setdiff1d(np.arange(n), fitted)
        if heldout.size == 0:
            raise ValueError(f"view sampling {sampling.name!r} has {n} view(s): none can be held out")
        sub = Sampling(name=f"{sampling.name}[every {every}]", theta=sampling.theta[fitted],
                       phi=sampling.phi[fitted])
        return fitted, heldout, sub
    fitted, counts = [], []
    for start, count in zip(sampling.ring_starts.tolist(), np.asarray(sampling.ring_counts).tolist()):
        ring = np.arange(start, start + count)
        if count > 1 and count % every == 0:
            fitted.append(ring[::every])
            counts.append(count // every)
        else:
            fitted.append(ring)
            counts.append(count)
    fitted = np.concatenate(fitted).astype(np.int64)
    heldout = np.setdiff1d(np.arange(n), fitted).astype(np.int64)
    if heldout.size == 0:
        raise ValueError(f"no ring of view sampling {sampling.name!r} has an azimuth count divisible by {every}")
    sub = Sampling(name=f"{sampling.name}[every {every}]", theta=sampling.theta[fitted], phi=sampling.phi[fitted],
                   ring_theta=np.asarray(sampling.ring_theta, float), ring_counts=np.asarray(counts, np.int64),
                   ring_offsets=np.asarray(sampling.ring_offsets, float))
    # The ring rule regenerates the azimuths from (offset, count): they must be the kept ones.
    if not np.allclose(sub.vectors, sampling.vectors[fitted], atol=1e-9):
        raise ValueError(f"view sampling {sampling.name!r}: kept azimuths do not form rings")
    return fitted, heldout, sub


def _views(btf, idx: np.ndarray, sampling: Sampling | None) -> BTF:
    sub = btf.subset(views=idx)
    return BTF(data=sub.data, view_sampling=sampling or sub.view_sampling, light_sampling=btf.light_sampling,
               name=btf.name, meta=dict(btf.meta, view_holdout=True))


def view_holdout(btf, model, options: FitOptions | None = None, every: int = 2, lights=None) -> dict:
    """Fit ``model`` on the fitted views of :func:`view_split` and score it on the held-out views.

    ``btf``: a :class:`btfbench.data.container.BTF` ``[V, L, H, W, 3]`` with at least two views; ``options``:
    fit options (``light_mask`` allowed: then ``lights="heldout"`` scores held-out views at held-out lights);
    ``lights``: the scored lights, as in :func:`btfbench.fitting.evaluation.score` (default all).

    Returns the :func:`btfbench.fitting.evaluation.score` dict over the held-out views (``mean_abs_luminance_error``,
    ``rmse``, ``psnr``, the tails, ``delta_e2000``, per-ring errors; luminance units, 1.0 = white) plus
    ``fitted_views`` / ``heldout_views`` (index lists into ``btf``'s views), ``every`` and ``fit_wall_s``.
    Held-out views are reconstructed from the fitted ones by the shader's 4-nearest weights.
    """
    fitted, heldout, sampling = view_split(btf.view_sampling, every)
    train = _views(btf, fitted, sampling)
    t0 = time.perf_counter()
    fit = fit_btf(model, train, options)
    seconds = time.perf_counter() - t0
    result = dict(score(_views(btf, heldout, None), fit, lights=lights))
    result.update(fitted_views=fitted.tolist(), heldout_views=heldout.tolist(), every=int(every), fit_wall_s=seconds)
    return result


def raw_baseline(btf, every: int = 2, options: FitOptions | None = None, lights=None) -> dict:
    """:func:`view_holdout` of the ``raw`` model: the measured data of the fitted views interpolated to the
    held-out views by the same 4-nearest weights (the floor of the view-interpolation error)."""
    return view_holdout(btf, get_model("raw"), options=options, every=every, lights=lights)
