"""``neural``: a per-texel latent code decoded by one small MLP shared by the material (neural BTF baseline).

The family of Rainer, Jakob, Ghosh, Weyrich, 'Neural BTF Compression and Interpolation' (Eurographics 2019):
each texel stores a short latent vector ``z(x)`` (``latent`` = c floats, 8 by default), and one decoder
network, shared by every texel of the material, maps (latent, light, view) to the texel's reflectance:

    Y(x, l, v) = w_out . h_L + b_out,     h_k = relu(W_k h_{k-1} + b_k),     h_0 = (z(x), l, v)

with ``layers`` hidden layers of ``hidden`` units (2 x 32 by default).  ``l`` and ``v`` are unit vectors in
the tangent frame (z = normal, pointing away from the surface), fed raw (6 floats): the decoder is a
continuous function of both directions, so it evaluates at any light and view -- the Bonn 81 x 81 set, the
UBO2014 Dome 1, an RTI light list (one view) -- and needs no view interpolation.  Unlike Rainer et al. the
latents are not produced by an encoder network: they are free parameters optimised jointly with the decoder
(an auto-decoder); the comparison here is about the representation (memory, error, frame time), which is the
same.

Decisions (and why):

* **Luminance x per-texel colour, not RGB.**  The decoder predicts luminance Y and colour is the texel's
  average colour (``colour [H, W, 3]``, :mod:`btfbench.models.base`), exactly like ``lafortune``, ``ptm``,
  ``klobe`` and ``pca``: Table 1's metric is a luminance error, and with the same colour reconstruction
  every difference between the models in the tables comes from how they represent the reflectance function,
  not from how they store chroma.  An RGB head would only change the last layer (3 outputs), but it would
  also make the neural column the only one whose colour varies with direction.
* **Decoder size.**  Two hidden layers of 32 ReLU units (``layers = 2``, ``hidden = 32``, ``latent = 8``): 1,569
  floats (6.3 KB) of which the latent rows of ``w0`` are folded by the GLSL hook into a constant per texel tap in
  ``model_load``, leaving 6 + 32 + 1 rows per light; the hook runs the decoder as straight-line code with the
  weights as literals (:mod:`btfbench.models.neural_glsl`) up to a size, from a texture beyond it.  A wider or deeper decoder fits the synthetic fabrics only
  slightly better and is slower to train and to render; softplus and SiLU fitted worse than ReLU, which is also
  exact to evaluate in GLSL and numpy alike.
* **Optimiser.**  optax Adam (``optax.scale_by_adam``: b1 0.9, b2 0.999, eps 1e-8; the step is
  ``-lr * update``) with ``lr`` from ``optax.warmup_cosine_decay_schedule`` at the global step: linear warm-up
  over the first 5 % of the steps (at most 100) to ``learning_rate``, cosine decay to 1 % of it at the last
  step.  Mean squared luminance error on minibatches of ``batch`` samples (texel, view, light) drawn uniformly
  with replacement (numpy, seeded) from the current chunk's fitted-light samples.  Defaults: 2000 steps of 4096
  samples, peak 0.01 (``experiments/quick.toml`` trains 300 steps of 2048 at 0.03).
* **Streaming.**  The texture is read in texel-row chunks (:func:`btfbench.data.chunks.iter_chunks`,
  ``FitOptions.chunk_texels``); a texture of one chunk is read once and trained for ``steps`` steps, larger
  ones in ``epochs`` passes over the chunks with ``ceil(steps / (chunks * epochs))`` steps per visit.  Only
  the latents (and their Adam moments) of the visited chunk are updated; the decoder is updated every step.
  With several chunks the decoder keeps moving after a chunk's last visit, so a last pass refits each chunk's
  latents to the final decoder (``ceil(steps / chunks)`` steps, decoder frozen) before the per-texel loss is
  measured.  Only the fitted lights (``FitOptions.light_mask``) are ever read, so held-out scores mean what
  they say.  Every jitted function has shapes that depend on the decoder, the minibatch and the chunk size
  rounded up to a power of two (at least 256) only, so one compilation serves every material and light set.
* **Seed.**  ``FitOptions.seed`` seeds the initialisation (He-normal weights, zero biases, output bias = the
  mean luminance of the first chunk, latents ~ N(0, 0.1^2)) and the minibatch draws: the same seed, data and
  options give the same fit.
* **Bad data.**  A non-finite input sample is left out of the loss (never fitted as the 0
  :func:`~btfbench.data.chunks.iter_chunks` puts in its place) and its texel is flagged in
  ``stats["fallback"]``; a step whose loss or gradient is non-finite is skipped (counted in the record's
  ``training.skipped_steps``), so one bad texel cannot spoil a batch.

Layout (pinned): ``params["latent"]`` ``[H, W, c]``; shared (one field, so no leading view axis):
``params["w0"]`` ``[c + 6, hidden]`` (rows: latent, then l xyz, then v xyz), ``params["b0"]`` ``[hidden]``,
``params["w{k}"]`` ``[hidden, hidden]`` / ``params["b{k}"]`` ``[hidden]`` for k = 1 .. layers - 1,
``params["w_out"]`` ``[hidden]``, ``params["b_out"]`` ``[1]``.

Memory: ``c + 3`` floats per texel (latent, average colour) plus the decoder once, amortised over the texture
(:meth:`Model.memory_bytes`).

Fit record (``record["training"]``): optimiser, schedule, steps, batch, seed, chunks and epochs, the loss curve
(minibatch MSE, averaged over windows of ``loss_curve_every`` steps), the final training MSE over every
fitted sample, the training time and its throughput in samples per second (first-call compilation included).
Per-texel stats: ``loss`` = mean squared luminance residual over the texel's fitted samples; ``iterations`` =
optimiser steps taken while its chunk was visited; ``converged`` = finite loss and no fallback (gradient
descent has no convergence test here: it runs its fixed number of steps).

This module holds the model and its streaming fit; the decoder and the training steps are
:mod:`btfbench.models.neural_train`'s (importable from here too).  optax is imported inside :meth:`Neural.fit_stream`,
so that evaluating or rendering a fitted model does not import it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.data.chunks import field_colour, iter_chunks, light_indices, rows_per_chunk, tile_bounds
from btfbench.fitting.transfer import to_device
from btfbench.models.base import Model, StreamFit, smooth_map
from btfbench.models.neural_glsl import decoder_defines
from btfbench.models.neural_spec import SPEC
from btfbench.models.neural_train import (ADAM, BLOCK_STEPS, END_LR_FRACTION, _bar, _block_rates, _bucket, _draw,
                                          _pad_rows, _refit_block, _schedule, _texel_mse, _train_block, _warmup,
                                          decode, decoder_names)
from btfbench.models.registry import register
from btfbench.models.spec import ModelSpec

# optax (the optimiser, a jax library) is imported inside the training functions that use it: a fitted neural model
# renders and scores without loading it.

__all__ = ["Neural", "decode", "decoder_names", "LOSS_CURVE_POINTS"]

#: At most this many points of the loss curve are stored in the fit record.
LOSS_CURVE_POINTS = 200
#: Standard deviation of the initial latents.
LATENT_INIT = 0.1


@register
@dataclass(frozen=True)
class Neural(Model):
    """Per-texel latent codes (``latent`` floats) and one shared ReLU decoder (``layers`` x ``hidden``) over
    (latent, light, view); trained with optax Adam for ``steps`` minibatches of ``batch`` samples."""

    latent: int = 8
    hidden: int = 32
    layers: int = 2
    steps: int = 2000
    batch: int = 4096
    learning_rate: float = 1e-2
    epochs: int = 4

    spec: ClassVar[ModelSpec] = SPEC
    gpu_params: ClassVar[tuple[str, ...]] = ("latent",)

    def __post_init__(self):
        for name, lo in (("latent", 1), ("hidden", 1), ("layers", 1), ("steps", 1), ("batch", 1), ("epochs", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < lo:
                raise ValueError(f"neural needs an integer {name} >= {lo}, got {value!r}")
        lr = self.learning_rate
        if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"neural needs a learning_rate > 0, got {lr!r}")

    # --- layout ---------------------------------------------------------------------------------------
    def param_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        return {"latent": (self.latent,)}

    @property
    def eval_floats(self) -> int:
        """The decoder's hidden layers: ``hidden`` floats per sample."""
        return int(self.hidden)

    def shared_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        shapes = {}
        fan_in = self.latent + 6
        for k in range(self.layers):
            shapes[f"w{k}"] = (fan_in, self.hidden)
            shapes[f"b{k}"] = (self.hidden,)
            fan_in = self.hidden
        shapes["w_out"] = (self.hidden,)
        shapes["b_out"] = (1,)
        return shapes

    @property
    def hidden_groups(self) -> int:
        """RGBA groups of a hidden layer (``ceil(hidden / 4)``): the width of the decoder texture."""
        return -(-self.hidden // 4)

    def gpu_defines(self, n_lights: int) -> dict:
        return {"LATENT": self.latent, "HIDDEN": self.hidden, "HIDDEN_LAYERS": self.layers,
                "HIDDEN_GROUPS": self.hidden_groups}

    def decoder_rows(self, params: dict) -> np.ndarray:
        """The decoder as the hook's texture ``u_shared`` ``[rows, HIDDEN_GROUPS, 4]`` float32.

        Row ``i`` of a weight matrix ``W [in, hidden]`` is one texture row, column ``g`` holding
        ``W[i, 4g:4g + 4]`` (zero padded); its bias is the next row.  Rows ``0 .. c + 5``: ``w0`` (latent, l,
        v), row ``c + 6``: ``b0``; then per hidden layer k >= 1 ``hidden`` rows of ``w{k}`` and one of
        ``b{k}``; then ``w_out`` (one row) and ``(b_out, 0, 0, 0)`` in column 0 of the last row.
        """
        g = self.hidden_groups
        width = 4 * g

        def rows(a):
            a = np.asarray(a, np.float32).reshape(-1, self.hidden)
            out = np.zeros((a.shape[0], width), np.float32)
            out[:, :self.hidden] = a
            return out

        parts = []
        for k in range(self.layers):
            parts += [rows(params[f"w{k}"]), rows(params[f"b{k}"])]
        parts.append(rows(params["w_out"]))
        last = np.zeros((1, width), np.float32)
        last[0, 0] = np.asarray(params["b_out"], np.float32).reshape(-1)[0]
        parts.append(last)
        return np.concatenate(parts).reshape(-1, g, 4)

    def gpu_layout(self, params: dict, n_lights: int):
        """Hook ``models/neural.glsl``: texels = ``latent`` (``ceil(c / 4)`` RGBA groups, one field); shared =
        :meth:`decoder_rows`; defines: the decoder written out with its weights as literals
        (:func:`btfbench.models.neural_glsl.decoder_defines`, ``NN_FIRST`` / ``NN_DECODE``) where it is small
        enough, which the hook runs instead of its loops over ``u_shared``."""
        texels, _, defines = super().gpu_layout(params, n_lights)
        return texels, self.decoder_rows(params), {**defines, **decoder_defines(self, params)}

    # --- evaluation -----------------------------------------------------------------------------------
    def evaluate(self, params: dict, light, view):
        """Luminance ``[...]`` of one texel (``params["latent"] [c]`` + the decoder) at ``light [..., 3]``,
        ``view [..., 3]`` (:func:`decode`)."""
        weights = {k: jnp.asarray(params[k], jnp.float32) for k in decoder_names(self.layers)}
        return decode(weights, params["latent"], light, view, self.layers)

    def init_decoder(self, rng: np.random.Generator, mean_luminance: float) -> dict[str, np.ndarray]:
        """He-normal weights, zero hidden biases, output weights scaled by 0.1 and output bias
        ``mean_luminance``: the start predicts about the mean everywhere."""
        out = {}
        for name, shape in self.shared_shapes(1).items():
            if name.startswith("w"):
                fan_in = shape[0]
                scale = np.sqrt(2.0 / fan_in) * (0.1 if name == "w_out" else 1.0)
                out[name] = (scale * rng.standard_normal(shape)).astype(np.float32)
            else:
                out[name] = np.zeros(shape, np.float32)
        out["b_out"][0] = np.float32(mean_luminance)
        return out

    def random_params(self, rng, views, lights, height, width, smooth_base=None, colour=None):
        """Latents ~ N(0, 0.5^2) (smooth: a smooth map per latent dimension), the decoder of
        :meth:`init_decoder` with output weights ~ N(0, 0.06^2) and the output bias set so that the mean
        luminance over the texels, the lights and the first view is 0.4 (a few tenths, varying with light,
        view and texel)."""
        c, h, w = self.latent, int(height), int(width)
        if smooth_base is not None:
            latent = np.stack([smooth_map(rng, (h, w), 2.5) for _ in range(c)], axis=-1)
        else:
            latent = rng.normal(0.0, 0.5, (h, w, c))
        out = {"latent": latent.astype(np.float32)}
        out.update(self.init_decoder(rng, 0.0))
        out["w_out"] = rng.normal(0.0, 0.06, (self.hidden,)).astype(np.float32)
        x = np.concatenate([np.broadcast_to(out["latent"].reshape(-1, 1, c), (h * w, len(lights), c)),
                            np.broadcast_to(np.asarray(lights, np.float32), (h * w, len(lights), 3)),
                            np.broadcast_to(np.asarray(views, np.float32)[0], (h * w, len(lights), 3))], axis=-1)
        for k in range(self.layers):
            x = np.maximum(x @ out[f"w{k}"] + out[f"b{k}"], 0.0)
        out["b_out"][0] = np.float32(0.4 - float(np.mean(x @ out["w_out"])))
        return out

    def fit_chunk(self, lum, views, lights, options):
        raise NotImplementedError("neural couples texels through its shared decoder: it fits by fit_stream")

    # --- training -------------------------------------------------------------------------------------
    def fit_stream(self, btf, options) -> StreamFit:
        """Train latents and decoder on the fitted lights, streaming texel-row chunks (module docstring)."""
        import optax

        lights_idx = light_indices(btf.n_lights, options.light_mask)
        views = np.asarray(btf.views, np.float32)
        lights = np.asarray(btf.lights[lights_idx], np.float32)
        h, w, c = btf.height, btf.width, self.latent
        n_total = h * w
        n_chunks = len(tile_bounds(h, w, options.chunk_texels))
        n_pad = _bucket(min(rows_per_chunk(w, options.chunk_texels), h) * w)
        epochs = 1 if n_chunks == 1 else self.epochs
        per_visit = -(-self.steps // (n_chunks * epochs))
        total_steps = per_visit * n_chunks * epochs
        schedule = _schedule(self.learning_rate, total_steps)
        rng = np.random.default_rng(options.seed)

        colour = np.ones((h, w, 3), np.float32)
        bad_input = np.zeros(n_total, bool)
        nonfinite = 0
        kept = None          # the one chunk of a single-chunk texture, read once
        decoder = None
        latent = lat_mu = lat_nu = None
        dec_mu = dec_nu = None
        count = 0
        losses, skipped, step = [], 0, 0
        train_s = 0.0
        bar = _bar(options, n_chunks * epochs, self.label)
        try:
            for epoch in range(epochs):
                for chunk in [kept] if kept is not None else iter_chunks(btf, lights_idx, options.chunk_texels):
                    t0, n = chunk.y0 * w, chunk.lum.shape[-1]
                    if epoch == 0:
                        nonfinite += chunk.nonfinite
                        colour[chunk.y0:chunk.y1] = field_colour(chunk.rgb, chunk.lum, (0, 1)).reshape(-1, w, 3)
                        if chunk.finite is not None:
                            bad_input[t0:t0 + n] = ~chunk.finite.all(axis=(0, 1))
                    if decoder is None:
                        ok = chunk.lum if chunk.finite is None else chunk.lum[chunk.finite]
                        decoder = {k: to_device(v) for k, v in self.init_decoder(rng, float(ok.mean()) if ok.size
                                                                                      else 0.0).items()}
                        dec_mu = jax.tree.map(jnp.zeros_like, decoder)
                        dec_nu = jax.tree.map(jnp.zeros_like, decoder)
                        latent = rng.normal(0.0, LATENT_INIT, (n_total, c)).astype(np.float32)
                        lat_mu, lat_nu = np.zeros_like(latent), np.zeros_like(latent)
                    rows = slice(t0, t0 + n)
                    params = {"decoder": decoder, "latent": _pad_rows(latent[rows], n_pad)}
                    opt = optax.ScaleByAdamState(
                        count=to_device(count, jnp.int32),
                        mu={"decoder": dec_mu, "latent": _pad_rows(lat_mu[rows], n_pad)},
                        nu={"decoder": dec_nu, "latent": _pad_rows(lat_nu[rows], n_pad)})
                    ts = time.perf_counter()
                    for first in range(0, per_visit, BLOCK_STEPS):
                        active = min(BLOCK_STEPS, per_visit - first)
                        batch = _draw(rng, chunk, views, lights, self.batch)
                        lr = _block_rates(schedule, step, active)
                        params, opt, block_loss, block_ok = _train_block(self.layers)(params, opt, *batch,
                                                                                      to_device(lr))
                        block_ok = np.asarray(block_ok)[:active]
                        losses.append(np.asarray(block_loss)[:active])
                        skipped += int(np.sum(~block_ok))
                        step += active
                    decoder, dec_mu, dec_nu = params["decoder"], opt.mu["decoder"], opt.nu["decoder"]
                    count = int(opt.count)
                    latent[rows] = np.asarray(params["latent"])[:n]
                    lat_mu[rows] = np.asarray(opt.mu["latent"])[:n]
                    lat_nu[rows] = np.asarray(opt.nu["latent"])[:n]
                    train_s += time.perf_counter() - ts
                    if n_chunks == 1:
                        kept = chunk
                    if bar is not None:
                        bar.update(1)
        finally:
            if bar is not None:
                bar.close()

        decoder = {k: np.array(v, np.float32) for k, v in decoder.items()}
        loss, refit_steps, refit_s = self._final_pass(btf, options, kept, decoder, latent, views, lights,
                                                      lights_idx, n_chunks, n_pad, rng)
        train_s += refit_s
        bad_latent = ~np.isfinite(latent).all(axis=-1)
        latent[bad_latent] = 0.0
        fallback = bad_input | bad_latent
        loss = np.where(np.isfinite(loss) & ~bad_latent, loss, np.inf).astype(np.float32)
        record = self._training_record(losses, loss, total_steps, refit_steps, n_chunks, epochs, per_visit,
                                       options.seed, skipped, train_s)
        stats = {"converged": (np.isfinite(loss) & ~fallback).reshape(h, w),
                 "iterations": np.full((h, w), per_visit * epochs, np.int32),
                 "loss": loss.reshape(h, w), "fallback": fallback.reshape(h, w)}
        params = {"latent": latent.reshape(h, w, c), **decoder}
        return StreamFit(params, stats, colour, nonfinite, record)

    def _final_pass(self, btf, options, kept, decoder, latent, views, lights, lights_idx, n_chunks, n_pad, rng):
        """The per-texel training loss over every fitted sample, ``(loss [H * W], refit steps per chunk, seconds
        of refitting)``.  With several chunks the decoder kept changing after a chunk's last visit, so that
        chunk's latents (``latent``, updated in place) are first refitted to the final ``decoder`` (latents only,
        decoder frozen: no chunk can pull the decoder away from another)."""
        import optax

        w = btf.width
        dec_j = {k: to_device(v) for k, v in decoder.items()}
        loss = np.zeros(btf.height * w, np.float32)
        refit_steps = 0 if n_chunks == 1 else -(-self.steps // n_chunks)
        refit_schedule = _schedule(self.learning_rate, refit_steps) if refit_steps else None
        ts = time.perf_counter()
        for chunk in [kept] if kept is not None else iter_chunks(btf, lights_idx, options.chunk_texels):
            t0, n = chunk.y0 * w, chunk.lum.shape[-1]
            rows = slice(t0, t0 + n)
            if refit_steps:
                lat = _pad_rows(latent[rows], n_pad)
                opt = optax.ScaleByAdamState(count=jnp.zeros((), jnp.int32), mu=jnp.zeros_like(lat),
                                             nu=jnp.zeros_like(lat))
                for first in range(0, refit_steps, BLOCK_STEPS):
                    active = min(BLOCK_STEPS, refit_steps - first)
                    batch = _draw(rng, chunk, views, lights, self.batch)
                    lr = _block_rates(refit_schedule, first, active)
                    lat, opt = _refit_block(self.layers)(dec_j, lat, opt, *batch, to_device(lr))
                latent[rows] = np.asarray(lat)[:n]
            loss[rows] = _texel_mse(dec_j, latent[rows], chunk, views, lights, self.layers)
        return loss, refit_steps, (time.perf_counter() - ts) if refit_steps else 0.0

    def _training_record(self, losses, loss, total_steps, refit_steps, n_chunks, epochs, per_visit, seed, skipped,
                         train_s) -> dict:
        """The fit record's ``training`` entry: optimiser, schedule, steps, the loss curve (at most
        :data:`LOSS_CURVE_POINTS` window means of the per-step ``losses``), timing."""
        curve = np.concatenate(losses)
        every = max(1, -(-len(curve) // LOSS_CURVE_POINTS))
        windows = [curve[i:i + every] for i in range(0, len(curve), every)]
        samples = (total_steps + refit_steps * n_chunks) * self.batch
        return {"training": {
            "optimizer": "optax.scale_by_adam, step -lr * update", **ADAM,
            "schedule": "optax.warmup_cosine_decay_schedule over the steps",
            "peak_learning_rate": float(self.learning_rate),
            "warmup_steps": _warmup(total_steps), "end_learning_rate": float(self.learning_rate * END_LR_FRACTION),
            "steps": int(total_steps), "batch": int(self.batch), "seed": int(seed),
            "chunks": int(n_chunks), "epochs": int(epochs), "steps_per_visit": int(per_visit),
            "latent_refit_steps_per_chunk": int(refit_steps),
            "loss": "mean squared luminance error over the fitted samples (non-finite samples left out)",
            "loss_curve_every": int(every),
            "loss_curve": [float(np.mean(x)) for x in windows],
            "final_train_mse": float(np.mean(loss[np.isfinite(loss)])) if np.isfinite(loss).any() else None,
            "skipped_steps": int(skipped), "train_seconds": float(train_s),
            "samples": int(samples), "samples_per_s": float(samples / train_s) if train_s > 0 else None,
        }}
