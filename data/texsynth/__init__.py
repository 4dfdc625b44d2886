"""Memory reduction by BTF texture synthesis (Tong et al. 2002, as used in Meseth, Mueller, Klein 2003 sec. 6).

Tong, Zhang, Liu, Wang, Guo, Shum: "Synthesis of bidirectional texture functions on arbitrary surfaces",
SIGGRAPH 2002.  Analysis (:mod:`.analysis`): per-texel appearance vectors of a sample crop -> PCA -> k-means
textons -> texton distances.  Synthesis on the plane (:mod:`.synthesis`): scanline growth with causal
L-shaped texton neighbourhoods and k-coherence candidates; the output is an **index texture** of sample
coordinates, looked up at render time (one dependent texture lookup), so only the sample's model textures
are stored.

Index texture (the contract with the GPU renderer, ``gpu/``)
------------------------------------------------------------
In memory: ``index`` = integer array ``[H', W', 2]`` of ``(y, x)`` texel coordinates **into the sample**,
``0 <= index < S``; output texel ``(i, j)`` (row ``i`` from the top, column ``j`` from the left, the same
orientation as ``BTF.data[..., y, x, :]``) shows sample texel ``index[i, j]``, i.e. source texel
``(y0 + index[i, j, 0], x0 + index[i, j, 1])`` of the BTF the sample was cut from.  A renderer given
the sample's fit (``S x S`` texels, or a full fit with the crop at ``sample_origin``) looks up
``index[i, j]`` and then the model parameters there.  :class:`TextureIndex` bundles the array with
``sample_origin`` and ``sample_size``.

On disk (``btfbench synthesize DATA --sample S --size N -o INDEX.npz``; :func:`save_index` /
:func:`load_index`), an uncompressed ``.npz`` written atomically:

* ``index``: int16 ``[H', W', 2]`` ``(y, x)`` into the sample;
* ``sample_origin``: int64 ``[2]`` ``(y0, x0)`` of the crop in the source BTF;
* ``sample_size``: int64 scalar ``S`` (the crop is ``S x S``);
* ``meta``: a JSON string: ``format = "btfbench-index"``, ``version = 1``, ``source`` (path),
  ``source_name``, ``source_hash`` (the BTF's ``content_hash``), ``seed``, ``params`` (dims, textons,
  half_width, k, n_random, features, wrap, histogram_weight, reuse_weight, dilations),
  ``explained_variance``, ``n_textons``, ``time_s``.

:func:`load_index` raises :class:`btfbench.data.errors.BTFFormatError` naming the file for a missing file, a non-npz,
missing keys, a wrong shape or dtype, or coordinates outside ``[0, S)``.
"""

from __future__ import annotations

import time

import numpy as np

from btfbench.data.colour import luminance
from btfbench.data.texsynth.analysis import TextonAnalysis, analyse_sample, kmeans, streamed_pca
from btfbench.data.texsynth.indexfile import INDEX_FORMAT, TextureIndex, load_index, lookup, save_index
from btfbench.data.texsynth.memory import INDEX_BYTES_PER_TEXEL, memory_report
from btfbench.data.texsynth.quality import histogram_distance, orientation_coherence, seam_statistics
from btfbench.data.texsynth.synthesis import causal_offsets, coherence_sets, synthesize_index

__all__ = [
    "INDEX_FORMAT", "INDEX_BYTES_PER_TEXEL", "TextureIndex", "TextonAnalysis",
    "analyse_sample", "streamed_pca", "kmeans", "causal_offsets", "coherence_sets", "synthesize_index",
    "synthesize", "save_index", "load_index", "lookup", "memory_report",
    "seam_statistics", "histogram_distance", "orientation_coherence", "quality_report", "default_pairs",
]


def synthesize(btf, sample: int = 64, size=256, seed: int = 0, origin=(0, 0), dims: int = 16,
               textons: int = 128, half_width: int = 2, k: int = 4, n_random: int = 2,
               features: str = "rgb", wrap: bool = False, histogram_weight: float = 1.0,
               reuse_weight: float = 1.0, dilations=(1,)) -> TextureIndex:
    """Analyse the ``sample x sample`` crop of ``btf`` at ``origin`` and synthesise a ``size`` index texture.

    ``size``: ``N`` (square) or ``(H', W')``; ``wrap``: the sample is a tileable tile (see
    :func:`.synthesis.synthesize_index`).  Deterministic for ``seed``.  ``meta["time_s"]`` holds the
    analysis and synthesis wall times.
    """
    h, w = (size, size) if np.isscalar(size) else (int(size[0]), int(size[1]))
    t0 = time.perf_counter()
    analysis = analyse_sample(btf, origin=origin, size=sample, dims=dims, textons=textons, seed=seed,
                              features=features)
    t1 = time.perf_counter()
    index = synthesize_index(analysis, h, w, seed=seed, half_width=half_width, k=k, n_random=n_random,
                             wrap=wrap, histogram_weight=histogram_weight, reuse_weight=reuse_weight,
                             dilations=dilations)
    t2 = time.perf_counter()
    meta = {
        "source": str(btf.meta.get("path", "")),
        "source_name": btf.name,
        "source_hash": btf.content_hash,
        "seed": int(seed),
        "params": {"dims": int(dims), "textons": int(textons), "half_width": int(half_width), "k": int(k),
                   "n_random": int(n_random), "features": features, "wrap": bool(wrap),
                   "histogram_weight": float(histogram_weight), "reuse_weight": float(reuse_weight),
                   "dilations": [int(d) for d in dilations]},
        "explained_variance": analysis.explained,
        "n_textons": analysis.n_textons,
        "time_s": {"analysis": t1 - t0, "synthesis": t2 - t1},
    }
    return TextureIndex(index=index, sample_origin=analysis.origin, sample_size=analysis.size, meta=meta)


def default_pairs(btf) -> list[tuple[int, int]]:
    """A few measured ``(view, light)`` pairs spread over the data: head-on, oblique light, oblique view."""
    v, l = btf.n_views, btf.n_lights
    pairs = [(0, 0), (0, l // 2), (v // 2, l // 4), (v - 1, (3 * l) // 4)]
    return list(dict.fromkeys(pairs))


def quality_report(btf, tindex: TextureIndex, pairs=None) -> dict:
    """Seam, histogram and orientation measures (see :mod:`.quality`) averaged over ``(view, light)`` pairs.

    Orientation numbers are given for the sample and the synthesis side by side (``*_sample``, ``*_synth``),
    ``angle_change_deg`` is the mean size of the dominant-orientation change, ``orientation`` lists each pair.
    """
    pairs = default_pairs(btf) if pairs is None else list(pairs)
    y0, x0 = tindex.sample_origin
    s = tindex.sample_size
    crops = np.stack([luminance(np.asarray(btf.data[v, l, y0:y0 + s, x0:x0 + s], dtype=np.float32))
                      for v, l in pairs])
    synth = crops[:, tindex.index[..., 0], tindex.index[..., 1]]
    seams = seam_statistics(crops, tindex.index)
    hist = [histogram_distance(a, b) for a, b in zip(crops, synth)]
    o_sample = [orientation_coherence(a) for a in crops]
    o_synth = [orientation_coherence(b) for b in synth]
    report = dict(seams)
    report["chi2"] = float(np.mean([h["chi2"] for h in hist]))
    report["emd_rel"] = float(np.mean([h["emd_rel"] for h in hist]))
    for name, o in (("sample", o_sample), ("synth", o_synth)):
        report[f"coherence_{name}"] = float(np.mean([x["coherence"] for x in o]))
        report[f"local_coherence_{name}"] = float(np.mean([x["local_coherence"] for x in o]))
    # Orientation is axial (mod 180 deg): wrap the change to [-90, 90) before taking its size.
    turn = [abs((b["angle_deg"] - a["angle_deg"] + 90.0) % 180.0 - 90.0) for a, b in zip(o_sample, o_synth)]
    report["angle_change_deg"] = float(np.mean(turn))
    report["orientation"] = [{"pair": list(p), "angle_deg_sample": a["angle_deg"], "angle_deg_synth": b["angle_deg"],
                              "coherence_sample": a["coherence"], "coherence_synth": b["coherence"]}
                             for p, a, b in zip(pairs, o_sample, o_synth)]
    report["pairs_used"] = [list(p) for p in pairs]
    return report
