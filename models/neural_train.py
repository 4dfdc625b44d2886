"""The ``neural`` model's decoder and its training steps (:mod:`btfbench.models.neural` holds the model and
its streaming fit).

The decoder maps a texel's latent code and the light and view directions (``[..., 3]`` unit vectors, tangent
frame, z = normal) to luminance: ReLU layers, then a linear output (:func:`decode`).  optax and tqdm are imported
inside the functions that use them, so that evaluating or rendering a fitted ``neural`` model imports neither.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.fitting.transfer import to_device

# optax (the optimiser) and tqdm (the progress bar) are imported inside the functions that use them: evaluating a
# trained decoder loads neither.

__all__ = ["decode", "decoder_names", "ADAM", "END_LR_FRACTION", "BLOCK_STEPS", "EVAL_SAMPLES"]

#: Adam's moment decay rates and epsilon (optax.scale_by_adam).
ADAM = {"b1": 0.9, "b2": 0.999, "eps": 1e-8}
#: Final learning rate of the cosine decay, relative to the peak.
END_LR_FRACTION = 1e-2


def decoder_names(layers: int) -> tuple[str, ...]:
    """Names of the decoder arrays, in evaluation order: ``w0, b0, ..., w_out, b_out``."""
    names = []
    for k in range(int(layers)):
        names += [f"w{k}", f"b{k}"]
    return tuple(names) + ("w_out", "b_out")


def decode(weights: dict, latent, light, view, layers: int):
    """The decoder: luminance ``[...]`` from ``latent [..., c]``, ``light [..., 3]``, ``view [..., 3]`` (jax).

    Leading dimensions broadcast against each other; ``weights`` holds the arrays of :func:`decoder_names`.
    """
    latent, light, view = (jnp.asarray(a, jnp.float32) for a in (latent, light, view))
    lead = jnp.broadcast_shapes(latent.shape[:-1], light.shape[:-1], view.shape[:-1])
    c = latent.shape[-1]
    w0 = weights["w0"]
    if latent.shape[:-1] == lead:
        # one latent per sample (training, the per-texel loss): one product of the concatenated (z, l, v) row
        x = jnp.concatenate([latent, jnp.broadcast_to(light, lead + (3,)), jnp.broadcast_to(view, lead + (3,))],
                            axis=-1) @ w0 + weights["b0"]
    else:
        # a latent shared by many samples (a texel at all its lights: evaluation): the first layer by its parts,
        # as the GLSL hook evaluates it -- the latent's term does not depend on the directions, so it is
        # computed once and broadcast instead of multiplied again in every sample's row
        x = (latent @ w0[:c] + weights["b0"]) + light @ w0[c:c + 3] + view @ w0[c + 3:c + 6]
    x = jax.nn.relu(x)
    for k in range(1, int(layers)):
        x = jax.nn.relu(x @ weights[f"w{k}"] + weights[f"b{k}"])
    return x @ weights["w_out"] + weights["b_out"][0]


# --- training internals ---------------------------------------------------------------------------------
# Every jitted function below has shapes that depend only on the decoder size, the minibatch size, BLOCK_STEPS /
# EVAL_SAMPLES and the chunk's texel count rounded up to a power of two, never on the number of views, lights or
# steps: one compilation serves every material, light mask and training length (minibatches are drawn on the
# host, learning rates are inputs).

#: Optimiser steps per jitted call (a lax.scan); a shorter last block is padded with learning rate 0 steps
#: that change nothing.
BLOCK_STEPS = 64
#: Samples per jitted call when the per-texel training loss is evaluated.
EVAL_SAMPLES = 1 << 16


def _bucket(n: int) -> int:
    """Latent rows of a chunk as compiled: ``n`` rounded up to a power of two, at least 256 (so that every texture of
    up to 16 x 16 texels, crops and RTI captures included, shares one compilation)."""
    return max(256, 1 << (int(n) - 1).bit_length())


def _pad_rows(a: np.ndarray, rows: int):
    out = np.zeros((rows,) + a.shape[1:], np.float32)
    out[:len(a)] = a
    return to_device(out)


def _warmup(total_steps: int) -> int:
    return int(min(100, max(1, total_steps // 20)))


def _schedule(peak: float, total_steps: int):
    import optax

    return optax.warmup_cosine_decay_schedule(init_value=0.0, peak_value=float(peak),
                                              warmup_steps=_warmup(total_steps),
                                              decay_steps=max(int(total_steps), _warmup(total_steps) + 1),
                                              end_value=float(peak) * END_LR_FRACTION)


def _block_rates(schedule, first: int, active: int) -> np.ndarray:
    """Learning rates ``[BLOCK_STEPS]`` float32 of steps ``first .. first + active - 1``, then zeros (the padded
    steps of a short last block).  The schedule is evaluated on all BLOCK_STEPS steps of the block and cut, so its
    jnp operations run at one shape: a short last block of another length would compile each of them again in a
    process's first neural fit.  Elementwise, so the kept values are the same."""
    lr = np.array(schedule(np.arange(first, first + BLOCK_STEPS)), np.float32)
    lr[active:] = 0.0
    return lr


def _bar(options, total: int, label: str):
    if not options.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="chunk", desc=f"fit {label}", leave=False, disable=None)


def _draw(rng: np.random.Generator, chunk, views, lights, batch: int):
    """``BLOCK_STEPS`` minibatches of ``batch`` samples (texel, view, light) drawn uniformly with replacement from
    a chunk: ``(texel [K, B] int32, light [K, B, 3], view [K, B, 3], target [K, B], weight [K, B])``."""
    v_count, l_count, n = chunk.lum.shape
    idx = rng.integers(0, v_count * l_count * n, size=(BLOCK_STEPS, batch))
    texel, rest = idx % n, idx // n
    l_idx, v_idx = rest % l_count, rest // l_count
    target = chunk.lum[v_idx, l_idx, texel]
    weight = (np.ones(target.shape, np.float32) if chunk.finite is None
              else chunk.finite[v_idx, l_idx, texel].astype(np.float32))
    return (to_device(texel.astype(np.int32)), to_device(lights[l_idx]), to_device(views[v_idx]),
            to_device(target), to_device(weight))


def _batch_loss(decoder, latent, texel, light, view, target, weight, layers):
    pred = decode(decoder, latent[texel], light, view, layers)
    return jnp.sum(weight * (pred - target) ** 2) / jnp.maximum(jnp.sum(weight), 1.0)


def _all_finite(tree):
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


@functools.lru_cache(maxsize=8)
def _train_block(layers: int):
    """jit: ``BLOCK_STEPS`` Adam steps of decoder and chunk latents.  Args ``(params, adam state, texel, light,
    view, target, weight, lr [K])``; returns ``(params, adam state, loss [K], ok [K])``.  A step whose loss or
    gradient is not finite is skipped (``ok`` False), and so is a padding step (``lr = 0``): both keep the
    previous parameters and Adam moments."""
    import optax

    adam = optax.scale_by_adam(**ADAM)

    def block(params, opt, texel, light, view, target, weight, lr):
        def step(carry, xs):
            params, opt = carry
            tx, lx, vx, yx, wx, rate = xs
            loss, grads = jax.value_and_grad(
                lambda p: _batch_loss(p["decoder"], p["latent"], tx, lx, vx, yx, wx, layers))(params)
            updates, new_opt = adam.update(grads, opt)
            ok = jnp.isfinite(loss) & _all_finite(grads)
            keep = ok & (rate > 0)
            new_params = jax.tree.map(lambda p, u: p - rate * u, params, updates)
            params = jax.tree.map(lambda a, b: jnp.where(keep, a, b), new_params, params)
            opt = jax.tree.map(lambda a, b: jnp.where(keep, a, b), new_opt, opt)
            return (params, opt), (loss, ok)

        (params, opt), (losses, ok) = jax.lax.scan(step, (params, opt), (texel, light, view, target, weight, lr))
        return params, opt, losses, ok

    return jax.jit(block)


@functools.lru_cache(maxsize=8)
def _refit_block(layers: int):
    """jit: ``BLOCK_STEPS`` Adam steps of the chunk latents alone, the decoder frozen.  Args ``(decoder, latent,
    adam state, texel, light, view, target, weight, lr [K])``; returns ``(latent, adam state)``."""
    import optax

    adam = optax.scale_by_adam(**ADAM)

    def block(decoder, latent, opt, texel, light, view, target, weight, lr):
        def step(carry, xs):
            latent, opt = carry
            tx, lx, vx, yx, wx, rate = xs
            loss, grad = jax.value_and_grad(
                lambda z: _batch_loss(decoder, z, tx, lx, vx, yx, wx, layers))(latent)
            update, new_opt = adam.update(grad, opt)
            keep = jnp.isfinite(loss) & jnp.all(jnp.isfinite(grad)) & (rate > 0)
            latent = jnp.where(keep, latent - rate * update, latent)
            opt = jax.tree.map(lambda a, b: jnp.where(keep, a, b), new_opt, opt)
            return (latent, opt), None

        (latent, opt), _ = jax.lax.scan(step, (latent, opt), (texel, light, view, target, weight, lr))
        return latent, opt

    return jax.jit(block)


@functools.lru_cache(maxsize=8)
def _squared_errors(layers: int):
    """jit: per-texel sums of squared residual and of weight over ``EVAL_SAMPLES`` consecutive samples
    ``start ..`` of a chunk flattened view-major (index = (v * L + l) * n + texel), added to ``(sq, cnt)``
    ``[n_pad]``.  Args ``(decoder, latent [n_pad, c], views [D, 3], lights [D, 3], lum [S], weight [S], start,
    n, L, sq, cnt)``; the direction tables are zero padded to ``D`` rows, padded samples have weight 0."""

    def block(decoder, latent, views, lights, lum, weight, start, n, l_count, sq, cnt):
        idx = start + jnp.arange(lum.shape[0])
        texel, rest = idx % n, idx // n
        l_idx, v_idx = rest % l_count, jnp.minimum(rest // l_count, views.shape[0] - 1)
        pred = decode(decoder, latent[texel], lights[l_idx], views[v_idx], layers)
        rows = latent.shape[0]
        sq = sq + jax.ops.segment_sum(weight * (pred - lum) ** 2, texel, num_segments=rows)
        cnt = cnt + jax.ops.segment_sum(weight, texel, num_segments=rows)
        return sq, cnt

    return jax.jit(block)


def _texel_mse(decoder, latent: np.ndarray, chunk, views, lights, layers: int) -> np.ndarray:
    """Mean squared residual ``[N]`` of each texel of ``chunk`` over its finite fitted samples (``latent [N, c]``),
    in fixed blocks of :data:`EVAL_SAMPLES` samples."""
    v_count, l_count, n = chunk.lum.shape
    n_pad, d_pad = _bucket(n), _bucket(max(v_count, l_count))
    total = v_count * l_count * n
    lum = chunk.lum.reshape(-1)
    weight = np.ones(total, np.float32) if chunk.finite is None else chunk.finite.reshape(-1).astype(np.float32)
    lat, vp, lp = _pad_rows(latent, n_pad), _pad_rows(views, d_pad), _pad_rows(lights, d_pad)
    sq = cnt = jnp.zeros(n_pad, jnp.float32)
    fn = _squared_errors(layers)
    for start in range(0, total, EVAL_SAMPLES):
        stop = min(total, start + EVAL_SAMPLES)
        y = np.zeros(EVAL_SAMPLES, np.float32)
        wt = np.zeros(EVAL_SAMPLES, np.float32)
        y[:stop - start], wt[:stop - start] = lum[start:stop], weight[start:stop]
        sq, cnt = fn(decoder, lat, vp, lp, to_device(y), to_device(wt), jnp.int32(start), jnp.int32(n),
                     jnp.int32(l_count), sq, cnt)
    return (np.asarray(sq, np.float64) / np.maximum(np.asarray(cnt, np.float64), 1.0))[:n].astype(np.float32)
