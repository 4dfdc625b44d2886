"""Quality measures of a synthesised index texture against its sample.

All work on luminance images at a few measured ``(view, light)`` pairs: the sample crop ``[S, S]`` and the
synthesis looked up through the index ``[H', W']`` (:func:`btfbench.data.texsynth.indexfile.lookup`).

* Seams (:func:`seam_statistics`): a *seam pair* is two output texels adjacent horizontally or vertically whose
  source coordinates are not adjacent in the same direction inside the sample (a jump across the crop border
  by toroidal wrap-around counts as a seam: the crop is not periodic).  Reported: the fraction of seam
  pairs; the mean absolute luminance step across seam pairs vs across adjacent pairs inside the sample
  (``step_ratio`` ~ 1: seams look like ordinary neighbours); and the *continuation error*
  ``|Y(src(q)) - Y(src(p) + d)|`` (what the neighbour shows vs what the sample would have shown there),
  relative to the sample's mean step, over the seam pairs whose continuation lies inside the sample; it is 0
  for a seamless tiling of a periodic texture.
* Histograms (:func:`histogram_distance`): chi-square distance ``0.5 sum (h1 - h2)^2 / (h1 + h2)`` of
  luminance histograms on common bins (0..1) and the earth mover's (1D Wasserstein) distance of the values,
  relative to the sample's standard deviation.
* Orientation (:func:`orientation_coherence`): structure tensor ``J = G_sigma * (grad Y grad Y^T)`` (Gaussian
  derivatives); the
  global coherence ``|sum (J_xx - J_yy, 2 J_xy)| / sum (J_xx + J_yy)`` is 1 for a single orientation
  everywhere and ~0 for isotropic or randomly oriented structure; the dominant angle is
  ``0.5 atan2(sum 2 J_xy, sum (J_xx - J_yy))`` (degrees, gradient direction, image x to the right, y down).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage, stats

__all__ = ["seam_statistics", "histogram_distance", "orientation_coherence"]


def _pairs(a: np.ndarray, axis: int):
    """Adjacent pairs along ``axis`` (0: vertical, 1: horizontal) of ``a [H, W, ...]``."""
    if axis == 0:
        return a[:-1], a[1:]
    return a[:, :-1], a[:, 1:]


def seam_statistics(sample_images, index) -> dict:
    """Seam measures (module docstring) for ``sample_images [K, S, S]`` luminance and ``index [H', W', 2]``."""
    imgs = np.asarray(sample_images, dtype=np.float64)
    idx = np.asarray(index, dtype=np.int64)
    s = imgs.shape[1]
    k_range = np.arange(imgs.shape[0])[:, None, None]
    out_img = imgs[k_range, idx[None, ..., 0], idx[None, ..., 1]]  # [K, H', W']
    sample_steps, seam_steps, continuation = [], [], []
    n_pairs = n_seams = 0
    for axis in (0, 1):
        step = np.array([1, 0]) if axis == 0 else np.array([0, 1])
        sa, sb = _pairs(imgs.transpose(1, 2, 0), axis)
        sample_steps.append(np.abs(sa - sb).reshape(-1))
        pa, pb = _pairs(idx, axis)
        cont = pa + step
        inside = np.all(cont < s, axis=-1)
        seam = np.any(cont != pb, axis=-1)  # sources not adjacent in the sample (a toroidal wrap is a seam)
        n_pairs += seam.size
        n_seams += int(seam.sum())
        ya, yb = _pairs(out_img.transpose(1, 2, 0), axis)
        seam_steps.append(np.abs(ya - yb)[seam].reshape(-1))
        cont = np.minimum(cont, s - 1)
        y_cont = imgs[:, cont[..., 0], cont[..., 1]].transpose(1, 2, 0)
        continuation.append(np.abs(yb - y_cont)[seam & inside].reshape(-1))
    sample_step = float(np.mean(np.concatenate(sample_steps)))
    seam_step = np.concatenate(seam_steps)
    cont_err = np.concatenate(continuation)
    denom = sample_step if sample_step > 0 else np.nan
    return {
        "pairs": int(n_pairs),
        "seam_fraction": n_seams / n_pairs if n_pairs else 0.0,
        "sample_step_mean": sample_step,
        "seam_step_mean": float(seam_step.mean()) if seam_step.size else 0.0,
        "step_ratio": float(seam_step.mean() / denom) if seam_step.size else 0.0,
        "continuation_error": float(cont_err.mean() / denom) if cont_err.size else 0.0,
    }


def histogram_distance(sample_image, synth_image, bins: int = 32) -> dict:
    """Chi-square and relative earth mover's distance between the luminance values of two images."""
    a = np.asarray(sample_image, dtype=np.float64).reshape(-1)
    b = np.asarray(synth_image, dtype=np.float64).reshape(-1)
    lo, hi = float(min(a.min(), b.min())), float(max(a.max(), b.max()))
    edges = np.linspace(lo, hi if hi > lo else lo + 1.0, bins + 1)
    ha = np.histogram(a, edges)[0] / a.size
    hb = np.histogram(b, edges)[0] / b.size
    both = ha + hb
    nz = both > 0
    chi2 = 0.5 * float(np.sum((ha[nz] - hb[nz]) ** 2 / both[nz]))
    sd = float(a.std())
    emd = float(stats.wasserstein_distance(a, b))
    return {"chi2": chi2, "emd": emd, "emd_rel": emd / sd if sd > 0 else 0.0}


def orientation_coherence(image, sigma: float = 3.0, derivative_sigma: float = 1.0) -> dict:
    """Global structure-tensor coherence and dominant orientation of a 2D luminance image ``[H, W]``.

    Gradients are Gaussian derivatives at ``derivative_sigma`` texels (so single-texel noise does not dominate),
    the tensor is smoothed over ``sigma`` texels; ``local_coherence`` is the mean of the pointwise coherence.
    """
    img = np.asarray(image, dtype=np.float64)
    gy = ndimage.gaussian_filter(img, derivative_sigma, order=(1, 0), mode="nearest")
    gx = ndimage.gaussian_filter(img, derivative_sigma, order=(0, 1), mode="nearest")
    jxx = ndimage.gaussian_filter(gx * gx, sigma)
    jyy = ndimage.gaussian_filter(gy * gy, sigma)
    jxy = ndimage.gaussian_filter(gx * gy, sigma)
    b = int(np.ceil(2 * derivative_sigma)) + 1
    inner = (slice(b, -b), slice(b, -b))  # drop the border, where 'nearest' padding invents gradients
    sxx, syy, sxy = jxx[inner].sum(), jyy[inner].sum(), jxy[inner].sum()
    trace = sxx + syy
    coherence = float(np.hypot(sxx - syy, 2 * sxy) / trace) if trace > 0 else 0.0
    local = np.hypot(jxx - jyy, 2 * jxy)[inner] / np.maximum((jxx + jyy)[inner], 1e-300)
    return {"coherence": coherence, "angle_deg": float(0.5 * np.degrees(np.arctan2(2 * sxy, sxx - syy))),
            "local_coherence": float(np.mean(local))}
