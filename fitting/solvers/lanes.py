"""The refilled-lanes scheduler of the ``"batched"`` LM backend (concrete inputs only, outside ``jit``).

Called outside ``jit`` with ``LMOptions.compact_every > 0``, the seam runs the batched LM
(:mod:`btfbench.fitting.solvers.batched_lm`) in a fixed number of *lanes* (``LMOptions.lanes``) that are refilled
every ``LMOptions.compact_every`` iterations: finished problems leave, waiting ones enter
(:func:`_solve_lm_compacted`), so the iterations computed are close to the iterations the problems need,
whatever their spread (vmapped jaxopt's while loop runs every problem until the slowest one stops).  The LM state
of all problems is stored batch first between rounds (rows contiguous, gathered into batch-last lanes per round).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.fitting.solvers.batched_lm import _lm_init, _lm_iterate, _to_batch_last
from btfbench.fitting.solvers.bounds import _to_x, _to_z
from btfbench.fitting.solvers.lm import LMResult, _finalise

__all__: list[str] = []


_finalise_jit = jax.jit(_finalise, static_argnums=(0,))


def _lm_round(residual_fn, jacobian_fn, broadcasting, options, transform, full, index, data, shared, lower, upper):
    """One round of :func:`_solve_lm_compacted`: gather problems ``index`` ``[W]`` of ``full`` (a
    :class:`btfbench.fitting.solvers.batched_lm._LMState` stored batch first, rows contiguous) into batch-last
    lanes, run ``options.compact_every`` iterations, scatter the lanes back.  Returns ``(full, done [W])``.
    ``transform``: bounds by reparametrisation (``full.x`` holds ``z``), as in ``_lm_iterate``."""
    def lanes(a):
        return jnp.moveaxis(a[index], 0, -1)

    state = _lm_iterate(residual_fn, jacobian_fn, broadcasting, options, jax.tree.map(lanes, full),
                        options.compact_every, jax.tree.map(lanes, data), shared, lanes(lower), lanes(upper),
                        transform)
    full = jax.tree.map(lambda f, part: f.at[index].set(jnp.moveaxis(part, -1, 0)), full, state)
    return full, state.done


_lm_round_jit = jax.jit(_lm_round, static_argnums=(0, 1, 2, 3, 4), donate_argnums=(5,))


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4))
def _lm_init_batch_first(residual_fn, jacobian_fn, broadcasting, options, transform, x0, data, shared, lower, upper):
    """The LM state of all problems, batch first; with ``transform`` its ``x`` holds the MINUIT ``z`` of ``x0``."""
    lower_t, upper_t = lower.T, upper.T
    box = (lower_t, upper_t) if transform else None
    z0 = _to_z(x0.T, lower_t, upper_t) if transform else x0.T
    state = _lm_init(residual_fn, jacobian_fn, broadcasting, options, z0, _to_batch_last(data), shared, box)
    return jax.tree.map(lambda a: jnp.moveaxis(a, -1, 0), state)


def _bucket(count, full):
    """Lane count for ``count`` remaining problems: ``full / 4^j`` (>= 16), so that few shapes are compiled."""
    size = full
    while size // 4 >= max(count, 16):
        size //= 4
    return size


def _solve_lm_compacted(residual_fn, jacobian_fn, broadcasting, options, x0, data, shared, lower,
                        upper, transform=False) -> LMResult:
    """The batched LM over a fixed number of lanes, refilled as problems finish (concrete inputs only).

    All ``B`` problems are initialised at once; then ``min(B, options.lanes)`` of them run in the lanes for
    ``options.compact_every`` iterations at a time, after which every finished lane is written back and refilled
    with the next waiting problem.  So the iterations computed are the iterations the problems need (plus at most
    ``compact_every - 1`` idle ones per problem), whatever their spread, with one compiled lane shape; once no
    problem waits, the lanes shrink by factors of 4 as the last ones finish.  Each problem carries its own LM
    state and iteration count across rounds, so the result is the one of a single while loop over the batch.
    ``transform``: bounds by reparametrisation instead of projection (``batched_lm._lm_iterate``).
    """
    x0 = jnp.clip(x0, lower, upper)
    full = _lm_init_batch_first(residual_fn, jacobian_fn, broadcasting, options, transform, x0, data, shared,
                                lower, upper)
    n_res = jax.eval_shape(lambda: residual_fn(x0[0], jax.tree.map(lambda a: a[0], data), shared)).shape[0]
    cost0 = jnp.array(full.cost, copy=True)  # the rounds donate (overwrite) the state buffers
    done0 = np.asarray(full.done)
    waiting = np.flatnonzero(~done0)
    # Spare lanes hold a finished problem (frozen: rewriting it changes nothing); until one exists, a copy of a
    # running one (the same computation, written back twice).
    finished = int(np.flatnonzero(done0)[0]) if done0.any() else None
    width = min(x0.shape[0], max(int(options.lanes), 16))
    running = np.empty(0, np.int64)
    pos = 0
    while True:
        new = waiting[pos:pos + width - running.size]
        pos += new.size
        current = np.concatenate([running, new])
        if current.size == 0:
            break
        if pos >= waiting.size:
            width = _bucket(current.size, width)
        spare = current[-1] if finished is None else finished
        index = np.concatenate([current, np.full(width - current.size, spare)])
        full, done = _lm_round_jit(residual_fn, jacobian_fn, broadcasting, options, transform, full,
                                   jnp.asarray(index), data, shared, lower, upper)
        done = np.asarray(done)[:current.size]
        if finished is None and done.any():
            finished = int(current[np.argmax(done)])
        running = current[~done]
    scale = 2.0 / n_res  # cost = 0.5 sum r^2 -> mean r^2
    x = _to_x_jit(full.x, lower, upper) if transform else full.x
    return _finalise_jit(residual_fn, x0, x, full.iters, full.converged, data, shared, lower, upper,
                         full.cost * scale, cost0 * scale)


@jax.jit
def _to_x_jit(z, lower, upper):
    return _to_x(z, lower, upper)[0]
