"""Evaluate fitted models in image space: every model renders the protocol's frames, each is scored against its truth.

``evaluate(btf, fits, frames=12, size=256)`` returns an :class:`EvaluationResult`: the frames, the truth, every
model's renders and FLIP maps, a per-frame table and a summary (mean and worst frame per model).  Renders go
through the shared shader (:class:`btfbench.gpu.renderer.GLRenderer`) where an OpenGL context exists and
through the CPU reference (:func:`btfbench.gpu.reference.shade`) otherwise; the truth uses the same G-buffer,
so coverage and uv agree pixel for pixel.  See :mod:`btfbench.experiments.imageeval.protocol` for the frames,
:mod:`~btfbench.experiments.imageeval.truth` for the truth and :mod:`~btfbench.experiments.imageeval.metrics`
for the metrics.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from btfbench.data.container import BTF
from btfbench.experiments.imageeval.metrics import METRICS, FrameScorer
from btfbench.experiments.imageeval.protocol import (DEFAULT_FRAMES, DEFAULT_SIZE, PROTOCOL, SCENES, Frame,
                                                     exposure_of, frame_set, heldout_split, measured_frame_set)
from btfbench.experiments.imageeval.results import result_record, save_evaluation
from btfbench.experiments.imageeval.truth import (PATHTRACED_SCENES, RENDERED_KINDS, PathTracedTruth, SyntheticTruth,
                                                  measured_truth, truth_kind)
from btfbench.fitting.driver import fit_btf
from btfbench.fitting.options import FitOptions
from btfbench.gpu.context import gl_available
from btfbench.gpu.reference import raycast_gbuffer, shade
from btfbench.gpu.renderer import GLRenderer
from btfbench.models.registry import model_of

# pandas (inside evaluate(), the one function that tabulates) and btfbench.fitting.view_holdout (jax, through
# btfbench.fitting.evaluation; inside training_data()) are imported inside the functions that need them.

__all__ = ["EvaluationResult", "evaluate", "check_fit", "training_data", "fit_for_protocol", "split_record",
           "model_label", "frames_of", "FIT_COMMAND"]

#: Truth frames scored side by side, one thread each (scipy's filters and numpy's array work release the GIL, so
#: two threads use two cores); the values do not depend on it.
METRIC_THREADS = 2

#: The command line that fits a model the way the protocol needs (named in refusals).
FIT_COMMAND = "btfbench fit DATA --model ID --holdout eval"


def training_data(btf):
    """``(train_btf, light_mask)``: what a model may be fitted on for measured-data frames (the fitted views of
    :func:`~btfbench.experiments.imageeval.protocol.heldout_split`, with the held-out lights masked out).
    Synthetic and path-traced data have no held-out samples: ``(btf, None)``."""
    if truth_kind(btf) in RENDERED_KINDS:
        return btf, None
    from btfbench.fitting.view_holdout import view_split

    fv, _, fl, _ = heldout_split(btf.view_sampling, btf.light_sampling)
    mask = np.zeros(btf.n_lights, bool)
    mask[fl] = True
    if len(fv) == btf.n_views:
        return btf, tuple(bool(x) for x in mask)
    sampling = view_split(btf.view_sampling)[2]
    sub = btf.subset(views=fv)
    train = BTF(data=sub.data, view_sampling=sampling, light_sampling=btf.light_sampling, name=btf.name,
                meta=dict(btf.meta or {}, imageeval_training=True))
    return train, tuple(bool(x) for x in mask)


def split_record(btf) -> dict:
    """What a fit made for the protocol records as ``record["eval_split"]``: the protocol, the full data's content
    hash, its truth kind and the held-out views and lights (index lists into ``btf``'s samplings; empty for
    synthetic and path-traced data, whose truth needs no held-out samples)."""
    kind = truth_kind(btf)
    hv, hl = [], []
    if kind not in RENDERED_KINDS:
        fv, hv, _, hl = heldout_split(btf.view_sampling, btf.light_sampling)
        hv = [] if len(fv) == btf.n_views else hv.tolist()
        hl = hl.tolist()
    return {"protocol": PROTOCOL, "data_hash": btf.content_hash, "truth": kind, "heldout_views": hv,
            "heldout_lights": hl}


def fit_for_protocol(btf, model, options=None):
    """Fit ``model`` (a :class:`btfbench.models.base.Model`) as the protocol allows on ``btf``: on all of it
    (synthetic, path-traced) or on :func:`training_data` (measured).  ``options``: :class:`btfbench.fitting.options.FitOptions`
    (on measured data its ``light_mask`` is the protocol's).  The fit's record gets ``eval_split``
    (:func:`split_record`); ``btfbench fit DATA --holdout eval`` makes the same fit."""
    train, mask = training_data(btf)
    options = options or FitOptions()
    if mask is not None:
        options = replace(options, light_mask=mask)
    fit = fit_btf(model, train, options)
    fit.record["eval_split"] = split_record(btf)
    return fit


def check_fit(btf, fit, name: str = "fit") -> None:
    """Refuse a fit that cannot be evaluated on ``btf``'s frames: another texel size, another data source, or
    (measured data) one fitted on the protocol's held-out samples.  Raises ``ValueError`` naming ``name``."""
    if tuple(fit.texel_shape) != (btf.height, btf.width):
        raise ValueError(f"{name}: a fit of {fit.texel_shape[0]}x{fit.texel_shape[1]} texels, the data "
                         f"{btf.name!r} has {btf.height}x{btf.width}")
    fit_hash = (fit.record or {}).get("data_hash")
    if truth_kind(btf) in RENDERED_KINDS:
        if fit_hash is not None and fit_hash != btf.content_hash:
            raise ValueError(f"{name}: fitted to another BTF (data hash {str(fit_hash)[:12]}..., "
                             f"{btf.name!r} is {btf.content_hash[:12]}...)")
        return
    split = (fit.record or {}).get("eval_split")
    if isinstance(split, dict):
        if split.get("protocol") != PROTOCOL:
            raise ValueError(f"{name}: fitted on the training split of protocol {split.get('protocol')!r}; this "
                             f"btfbench evaluates {PROTOCOL} (fit it again: {FIT_COMMAND})")
        if split.get("data_hash") != btf.content_hash:
            raise ValueError(f"{name}: fitted on the training split of another BTF (data hash "
                             f"{str(split.get('data_hash'))[:12]}..., {btf.name!r} is {btf.content_hash[:12]}...)")
    train, mask = training_data(btf)
    if fit_hash is not None and fit_hash == btf.content_hash and len(train.view_sampling) < btf.n_views:
        raise ValueError(f"{name}: fitted on every view of {btf.name!r}, the protocol's held-out views included; "
                         f"fit it on the training split ({FIT_COMMAND})")
    if fit_hash is not None and fit_hash not in (train.content_hash, btf.content_hash):
        raise ValueError(f"{name}: fitted to another BTF (data hash {str(fit_hash)[:12]}...), not to {btf.name!r} "
                         f"or its training views")
    heldout = set(np.flatnonzero(~np.asarray(mask)).tolist())
    if "heldout_lights" in (fit.record or {}) and not heldout <= set(fit.record["heldout_lights"]):
        raise ValueError(f"{name}: fitted on the protocol's held-out lights of {btf.name!r}; fit it with those "
                         f"lights held out ({FIT_COMMAND})")


def model_label(fit) -> str:
    """The model with its options, e.g. ``klobe(k=2)`` (the fit's recorded label, else its id and options)."""
    label = (fit.record or {}).get("label")
    if label:
        return str(label)
    opts = ", ".join(f"{k}={v}" for k, v in sorted((fit.options or {}).items()))
    return f"{fit.model_id}({opts})" if opts else fit.model_id


def frames_of(btf, n: int = DEFAULT_FRAMES, size: int = DEFAULT_SIZE, scenes=SCENES) -> list[Frame]:
    """The protocol's frames of ``btf``: :func:`frame_set` (synthetic: ``scenes`` cycled; path-traced: on
    :data:`~btfbench.experiments.imageeval.truth.PATHTRACED_SCENES` whatever ``scenes`` says) or
    :func:`measured_frame_set`."""
    kind = truth_kind(btf)
    if kind == "pathtraced":
        return frame_set(btf.content_hash, n, size, PATHTRACED_SCENES, texels=(btf.height, btf.width))
    if kind == "synthetic":
        return frame_set(btf.content_hash, n, size, scenes, texels=(btf.height, btf.width))
    return measured_frame_set(btf.content_hash, btf.view_sampling, btf.light_sampling, n, size)


@dataclass
class EvaluationResult:
    """What :func:`evaluate` measured.

    ``frames``: the :class:`Frame` list; ``truth``, ``masks``: ``[S, S, 3]`` float32 linear and ``[S, S]`` bool
    per frame (the mask is the truth's coverage; metrics count covered pixels only); ``renders[label]`` and
    ``flip_maps[label]``: per frame ``[S, S, 3]`` float32 linear and ``[S, S]`` float32 LDR-FLIP map;
    ``per_frame``: pandas DataFrame, one row per (model, frame) with the frame's scene and directions and every
    metric of :data:`METRICS`; ``summary``: one row per model, ``<metric>_mean`` and ``<metric>_worst`` (the
    worst frame's value) plus ``worst_frame`` (by FLIP), ``bytes_per_texel``, ``fit_time_s``, ``frame_time_s`` (GL:
    seconds per frame drawn up to glFinish, :meth:`_Renderers.frame_time`; CPU: wall seconds per rendered frame);
    ``info``: protocol, data (name, hash, shape, truth kind, HDR; on path-traced data ``truth_renderer``, what
    rendered the truth: :attr:`~btfbench.experiments.imageeval.truth.PathTracedTruth.info`), exposure, device,
    stage timings.
    """

    frames: list[Frame]
    truth: list[np.ndarray]
    masks: list[np.ndarray]
    renders: dict[str, list[np.ndarray]]
    flip_maps: dict[str, list[np.ndarray]]
    per_frame: object
    summary: object
    info: dict
    models: dict[str, dict] = field(default_factory=dict)

    @property
    def labels(self) -> list[str]:
        return list(self.renders)

    def records(self) -> list[dict]:
        """One result record per model (:func:`btfbench.experiments.imageeval.results.result_record`)."""
        return [result_record(self, label) for label in self.labels]

    def save(self, out, overwrite: bool = False):
        """Write everything into folder ``out`` atomically
        (:func:`btfbench.experiments.imageeval.results.save_evaluation`)."""
        return save_evaluation(self, out, overwrite=overwrite)


class _Renderers:
    """One renderer per fit on the chosen device, and the G-buffer every frame's truth shares with them."""

    def __init__(self, fits, device: str):
        self.fits, self.device = fits, device
        self.gl = []
        if device == "gl":
            self.gl = [GLRenderer(f, dtype="f32") for f in fits]

    def gbuffer(self, frame: Frame) -> dict:
        if self.gl:
            return self.gl[0].gbuffer(frame.scene, frame.camera, frame.size)
        return raycast_gbuffer(frame.scene, frame.camera, frame.size)

    def render(self, i: int, frame: Frame, gbuffer: dict) -> np.ndarray:
        if self.gl:
            rgb, _ = self.gl[i].render(frame.scene, frame.camera, frame.lights, frame.size, frame.tiling,
                                       filter=frame.filter)
            return rgb
        return shade(self.fits[i], gbuffer, frame.camera, frame.lights, frame.tiling, filter=frame.filter)

    def frame_time(self, i: int, frames: list[Frame]) -> float | None:
        """GL: seconds per frame of fit ``i`` drawn to its framebuffer up to glFinish (no read-back), the mean over
        the first frame of each scene (:meth:`btfbench.gpu.renderer.GLRenderer.time_frames`, 2 warm-up draws, 5
        timed).  None on the CPU (the caller uses the wall time of its renders)."""
        if not self.gl:
            return None
        r = self.gl[i]
        firsts = {f.scene: f for f in reversed(frames)}.values()
        return float(np.mean([r.time_frames(f.scene, f.camera, f.lights, f.size, frames=5, warmup=2, tiling=f.tiling,
                                            filter=f.filter) for f in firsts]))

    def release(self):
        for r in self.gl:
            r.release()


def _device(device: str) -> str:
    if device not in ("auto", "gl", "cpu"):
        raise ValueError(f"unknown device {device!r}; use auto, gl or cpu")
    if device != "auto":
        return device
    return "gl" if gl_available() else "cpu"


def _unique_labels(fits, labels) -> list[str]:
    out, seen = [], {}
    for i, fit in enumerate(fits):
        label = labels[i] if labels is not None else model_label(fit)
        seen[label] = seen.get(label, 0) + 1
        out.append(label if seen[label] == 1 else f"{label}#{seen[label]}")
    return out


def _score_frame(truth, mask, tests, exposure: float, hdr: bool) -> list[tuple[dict, np.ndarray]]:
    """:meth:`FrameScorer.score` of every test frame against one truth frame (the truth's side computed once)."""
    scorer = FrameScorer(truth, mask, exposure, hdr=hdr)
    return [scorer.score(test) for test in tests]


def _bytes_per_texel(fit) -> float:
    n_lights = len(fit.record.get("fitted_lights", range(len(fit.light_sampling))))
    memory = model_of(fit).memory_bytes(fit.height, fit.width, len(fit.view_sampling), n_lights)
    return float(memory) / (fit.height * fit.width)


def evaluate(btf, fits, frames: int = DEFAULT_FRAMES, size: int = DEFAULT_SIZE, *, labels=None, device: str = "auto",
             scenes=SCENES, names=None, progress=None) -> EvaluationResult:
    """Render and score ``fits`` (:class:`btfbench.data.fit.Fit` list) on the protocol's frames of ``btf``.

    ``frames``, ``size``: frame count and pixels per side; ``labels``: one name per fit (default
    :func:`model_label`, made unique); ``device``: ``auto`` (GL where a context exists, else CPU), ``gl`` or
    ``cpu``; ``scenes``: the scenes cycled by synthetic frames; ``names``: the fits' names in error messages;
    ``progress``: a callable taking one status line, or None.  Every fit is checked first (:func:`check_fit`).
    """
    import pandas as pd

    fits = list(fits)
    if not fits:
        raise ValueError("nothing to evaluate: give at least one fit")
    for i, fit in enumerate(fits):
        check_fit(btf, fit, (names or [f"fit {i + 1}"] * len(fits))[i])
    frame_list = frames_of(btf, frames, size, scenes)
    kind = truth_kind(btf)
    device = _device(device)
    labels = _unique_labels(fits, labels)
    say = progress or (lambda line: None)
    timings = {}
    t0 = time.perf_counter()
    maker = {"synthetic": SyntheticTruth, "pathtraced": PathTracedTruth}.get(kind)
    maker = maker(btf) if maker is not None else None        # before any rendering: refuses bad provenance
    renderers = _Renderers(fits, device)
    try:
        gbuffers = [renderers.gbuffer(f) for f in frame_list]
        truths, masks = [], []
        for f, gb in zip(frame_list, gbuffers):
            truths.append(maker.render(f, gb) if maker is not None else measured_truth(btf, f, gb))
            masks.append(np.asarray(gb["mask"], bool))
            say(f"truth frame {f.index} ({f.scene})")
        timings["truth_s"] = time.perf_counter() - t0
        exposure = exposure_of(truths, masks)
        hdr = kind in RENDERED_KINDS or bool(max(float(t.max()) for t in truths) > 1.0)
        renders, frame_times = {}, {}
        for i, label in enumerate(labels):
            t1 = time.perf_counter()
            renders[label] = [renderers.render(i, f, gb) for f, gb in zip(frame_list, gbuffers)]
            wall = (time.perf_counter() - t1) / len(frame_list)
            timings["render_s"] = timings.get("render_s", 0.0) + wall * len(frame_list)
            drawn = renderers.frame_time(i, frame_list)
            frame_times[label] = wall if drawn is None else drawn
            say(f"rendered {label}")
    finally:
        renderers.release()
    t2 = time.perf_counter()
    scored = {label: [] for label in labels}
    jobs = [(truth, mask, [renders[label][j] for label in labels]) for j, (truth, mask) in enumerate(zip(truths, masks))]
    with ThreadPoolExecutor(max_workers=max(1, min(METRIC_THREADS, len(jobs))),
                            thread_name_prefix="btfbench-metrics") as pool:
        done = pool.map(lambda job: _score_frame(*job, exposure=exposure, hdr=hdr), jobs)
        for f, per_model in zip(frame_list, done):
            for label, value in zip(labels, per_model):
                scored[label].append(value)
            say(f"scored frame {f.index} ({f.scene})")
    rows, flip_maps = [], {}
    for label in labels:
        flip_maps[label] = [fmap for _, fmap in scored[label]]
        for f, mask, (values, _) in zip(frame_list, masks, scored[label]):
            rows.append({"model": label, "frame": f.index, "scene": f.scene, "view_theta": f.view[0],
                         "view_phi": f.view[1], "light_theta": f.light[0], "light_phi": f.light[1],
                         "covered": int(mask.sum()), **values})
    timings["metrics_s"] = time.perf_counter() - t2
    per_frame = pd.DataFrame(rows)
    models = {}
    summary_rows = []
    for fit, label in zip(fits, labels):
        sub = per_frame[per_frame.model == label]
        row = {"model": label}
        for m in METRICS:
            col = sub[m].astype(float)
            row[f"{m}_mean"] = float(col.mean()) if col.notna().any() else float("nan")
            worst = col.max() if m not in ("ssim", "psnr") else col.min()
            row[f"{m}_worst"] = float(worst) if col.notna().any() else float("nan")
        row["worst_frame"] = int(sub.loc[sub.flip.astype(float).idxmax(), "frame"]) if sub.flip.notna().any() else -1
        info = {"model": fit.model_id, "label": label, "options": dict(fit.options or {}),
                "bytes_per_texel": _bytes_per_texel(fit),
                "fit_time_s": (fit.record or {}).get("fit_wall_s"), "frame_time_s": frame_times[label],
                "fit_data_hash": (fit.record or {}).get("data_hash")}
        models[label] = info
        row.update(bytes_per_texel=info["bytes_per_texel"], fit_time_s=info["fit_time_s"],
                   frame_time_s=info["frame_time_s"])
        summary_rows.append(row)
    summary = pd.DataFrame(summary_rows)
    info = {"protocol": PROTOCOL, "data": {"name": btf.name, "hash": btf.content_hash,
                                           "shape": [btf.n_views, btf.n_lights, btf.height, btf.width],
                                           "truth": kind, "hdr": hdr,
                                           **({"truth_renderer": maker.info} if kind == "pathtraced" else {})},
            "exposure": exposure, "device": device, "frames": len(frame_list), "size": int(size),
            "timings": timings}
    return EvaluationResult(frame_list, truths, masks, renders, flip_maps, per_frame, summary, info, models)

