"""The ``"batched"`` LM backend: a hand-written Levenberg-Marquardt over the whole batch at once.

A ``lax.while_loop`` (:func:`_lm_iterate`) whose state holds all problems *batch last* (parameters ``[P, B]``,
Jacobian ``[M, P, B]``, normal matrices ``[P, P, B]``), so every operation is elementwise across problems and
XLA vectorises it; the ``P (P + 1) / 2`` distinct entries of ``J^T J`` are separate reductions over the
residuals, and the damped ``P x P`` systems are solved by a Cholesky factorisation unrolled over ``P``
(:func:`_cholesky_solve`).  Per-problem damping (Nielsen's update, as jaxopt), per-problem convergence masks and
per-problem iteration caps.  Bounds are projected (clipped), coordinates whose bound is active are fixed (or,
with ``BatchedLM(bounds="transform")``, LM runs in the MINUIT coordinates of
:mod:`btfbench.fitting.solvers.bounds`).  With ``LeastSquares.broadcasting`` the model's residual and Jacobian are
called once on the whole batch; otherwise they are vmapped.  The functions here take the
:class:`btfbench.fitting.solvers.problem.BatchedLM` solver (its LM settings) as a static argument.  Its entry,
:func:`btfbench.fitting.solvers.lanes.solve`, runs this LM in refilled lanes (:mod:`btfbench.fitting.solvers.lanes`)
when called outside ``jit``, and inside a caller's ``jit`` (or with ``compact_every=0``) as one while loop over the
batch (:func:`solve_loop`).  ``benchmarks/bench_fit.py`` measures its rate against vmapped jaxopt and a scipy
loop.

Everything here is "batch last" (structure of arrays): parameters ``[P, B]``, residuals ``[M, B]``, Jacobians
``[M, P, B]``, normal matrices ``[P, P, B]``, per-problem scalars ``[B]``.  On CPU, XLA then vectorises every
elementwise operation and every reduction over the residuals across problems, which is faster than the
batched-matrix layout ``[B, P, P]`` with batched einsums and LAPACK Cholesky calls.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.fitting.solvers.bounds import _step_converged, _to_x, _to_z
from btfbench.fitting.solvers.lm import make_jacobian

__all__ = ["solve_loop", "UNROLLED_MAX_PARAMS"]


def _batch_fns(residual_fn, jacobian_fn, broadcasting):
    """Batch-last ``(r(x [P, B], data, shared) -> [M, B], J(...) -> [M, P, B])``; ``vmap`` over the last axis
    unless the functions broadcast over a trailing batch dimension themselves."""
    def over_last(fn):
        return jax.vmap(fn, in_axes=(-1, -1, None), out_axes=-1)

    res_b = residual_fn if broadcasting else over_last(residual_fn)
    if broadcasting and jacobian_fn is not None:
        return res_b, jacobian_fn
    # Forward mode differentiates the one-problem signature, so it is vmapped even for broadcasting functions.
    return res_b, over_last(jacobian_fn if jacobian_fn is not None else make_jacobian(residual_fn))


def _normal_equations(residual_fn, jacobian_fn, layout, x, data, shared, box=None, row_chunks=None):
    """``(cost [B] = 0.5 sum r^2, J^T J [P, P, B], J^T r [P, B])`` at ``x`` ``[P, B]``.

    ``box = (lower, upper)`` (``[P, B]`` each): ``x`` holds the unbounded coordinates ``z`` of the MINUIT
    reparametrisation (:func:`btfbench.fitting.solvers.bounds._to_x`), the functions are called at ``x(z)`` and
    the sums are those of ``J_z = J diag(dx/dz)`` (``D J^T J D``, ``D J^T r``: scaled once, not per residual).

    Residual and Jacobian are traced into one computation (XLA shares their common subexpressions, e.g. the
    lobe values); the ``P (P + 1) / 2`` distinct entries of ``J^T J`` are separate reductions over the
    residual axis, each vectorised across the batch (faster on CPU than any batched contraction tried).
    ``layout`` (:class:`btfbench.fitting.solvers.lm.Prepared`): 0 vmapped, 1 broadcasting, ``c >= 2``
    broadcasting with the sums accumulated over chunks of ``c`` residuals (data leaves ``[M, ..., B]``, shared
    leaves ``[M, ...]``): a loop over the full chunks plus one pass over the remainder.  ``row_chunks`` (int32
    scalar, traced; chunked layouts only): the loop runs over the first ``row_chunks`` chunks only, the rows after
    them being padding whose residual and Jacobian are 0 (``LeastSquares.residual_rows``), so one compiled program
    serves every row count up to ``M``.
    """
    if box is not None:
        x, dxdz = _to_x(x, box[0], box[1])
        cost, jtj, grad = _normal_equations(residual_fn, jacobian_fn, layout, x, data, shared, row_chunks=row_chunks)
        return cost, jtj * dxdz[:, None] * dxdz[None, :], grad * dxdz
    chunk = int(layout) if int(layout) >= 2 else 0
    n_res = jax.tree.leaves(data)[0].shape[0]
    if not chunk or chunk >= n_res:
        return _normal_terms(residual_fn, jacobian_fn, layout, x, data, shared)
    n_chunks, rest = divmod(n_res, chunk)
    head = n_chunks * chunk

    def rows(tree, start, stop):
        return jax.tree.map(lambda a: a[start:stop], tree)

    def split(tree):
        return jax.tree.map(lambda a: a[:head].reshape((n_chunks, chunk) + a.shape[1:]), tree)

    parts = (split(data), split(shared))

    def body(i, acc):
        part = jax.tree.map(lambda a: a[i], parts)
        terms = _normal_terms(residual_fn, jacobian_fn, layout, x, part[0], part[1])
        return jax.tree.map(jnp.add, acc, terms)

    n_params, n_batch = x.shape
    zeros = (jnp.zeros((n_batch,), x.dtype), jnp.zeros((n_params, n_params, n_batch), x.dtype),
             jnp.zeros((n_params, n_batch), x.dtype))
    count = n_chunks if row_chunks is None else jnp.minimum(row_chunks, n_chunks)
    total = jax.lax.fori_loop(0, count, body, zeros)
    if rest:
        tail = _normal_terms(residual_fn, jacobian_fn, layout, x, rows(data, head, n_res),
                             rows(shared, head, n_res))
        total = jax.tree.map(jnp.add, total, tail)
    return total


def _normal_terms(residual_fn, jacobian_fn, layout, x, data, shared):
    """The sums of :func:`_normal_equations` over all residuals of ``data`` / ``shared`` in one pass."""
    res_b, jac_b = _batch_fns(residual_fn, jacobian_fn, layout)
    r = res_b(x, data, shared)  # [M, B]
    j = jac_b(x, data, shared)  # [M, P, B]
    n_params = x.shape[0]
    cols = [j[:, a] for a in range(n_params)]
    entry = {}
    for a in range(n_params):
        for b in range(a + 1):
            entry[a, b] = jnp.sum(cols[a] * cols[b], axis=0)
    jtj = jnp.stack([jnp.stack([entry[max(a, b), min(a, b)] for b in range(n_params)]) for a in range(n_params)])
    grad = jnp.stack([jnp.sum(c * r, axis=0) for c in cols])
    return 0.5 * jnp.sum(r * r, axis=0), jtj, grad


#: Largest parameter count solved by the unrolled Cholesky (its code grows as P^3; LAPACK beyond): klobe up to
#: k = 4 (P = 16) stays unrolled.  Batched LAPACK at P = 16 is no faster beyond this machine's run-to-run spread
#: (``benchmarks/bench_cli_fit.py`` prints the problem-iterations per second of each stage), and LAPACK solves
#: running in two fit threads at once have stopped a fit (every thread waiting), so klobe's threaded batches keep
#: to the unrolled code.
UNROLLED_MAX_PARAMS = 16
#: Above this many residuals per problem the damped systems go to LAPACK even for small ``P``: forming the normal
#: equations then dominates an iteration (lafortune, M = 6561, P = 11), while the unrolled Cholesky's P^3 code
#: costs seconds of compile time.
UNROLLED_MAX_RESIDUALS = 1024


def _cholesky_solve(a, b):
    """Solve ``a [P, P, B] x = b [P, B]`` for symmetric positive definite ``a`` by a Cholesky factorisation
    unrolled over ``P`` (elementwise across the batch).  Not positive definite -> NaN (sqrt of a negative)."""
    n = a.shape[0]
    low = {}
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s = s - low[j, k] * low[j, k]
        d = jnp.sqrt(s)
        low[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s = s - low[i, k] * low[j, k]
            low[i, j] = s * inv
    z = []
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = s - low[i, k] * z[k]
        z.append(s / low[i, i])
    x = [None] * n
    for i in reversed(range(n)):
        s = z[i]
        for k in range(i + 1, n):
            s = s - low[k, i] * x[k]
        x[i] = s / low[i, i]
    return jnp.stack(x)


def _linear_solve(a, b, method, n_res: int = 0):
    """Solve the damped normal equations ``a [P, P, B] x = b [P, B]`` (batch last): the unrolled Cholesky for
    ``"cholesky"``, ``P <= UNROLLED_MAX_PARAMS`` and ``n_res <= UNROLLED_MAX_RESIDUALS`` residuals per problem,
    batched LAPACK (Cholesky or LU) otherwise.  A failed factorisation gives NaN, which the caller rejects as a
    step."""
    if method == "cholesky" and a.shape[0] <= UNROLLED_MAX_PARAMS and n_res <= UNROLLED_MAX_RESIDUALS:
        return _cholesky_solve(a, b)
    a_t = jnp.moveaxis(a, -1, 0)
    b_t = jnp.moveaxis(b, -1, 0)[..., None]
    if method == "cholesky":
        x = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a_t), b_t)
    else:
        x = jnp.linalg.solve(a_t, b_t)
    return jnp.moveaxis(x[..., 0], 0, -1)


class _LMState(NamedTuple):
    """State of the batched LM for ``B`` problems (batch last)."""

    x: jax.Array          # [P, B]
    cost: jax.Array       # [B]  0.5 * sum r^2
    jtj: jax.Array        # [P, P, B]
    grad: jax.Array       # [P, B]  J^T r
    mu: jax.Array         # [B]  damping
    nu: jax.Array         # [B]  damping increase factor
    done: jax.Array       # [B]  bool: frozen (converged, stalled or non-finite)
    converged: jax.Array  # [B]  bool
    iters: jax.Array      # [B]  int32: iterations run
    fresh: jax.Array      # [B]  bool: not evaluated yet (the refilled lanes evaluate x0 in a problem's first
    #                              iteration, :func:`fresh_state_host`); the other fields but ``x`` are unset
    cost0: jax.Array      # [B]  the cost at x0


def _damping_scale(jtj, scaling):
    """Per-coordinate factors ``[P, B]`` of the damping term ``mu D``: ones (``"identity"``: ``mu I``, as jaxopt) or
    ``diag(J^T J) / max diag(J^T J)`` floored at 1e-9 (``"marquardt"``: ``mu diag(J^T J)``, as MINPACK, with ``mu``
    kept on the scale of the largest diagonal entry).  Marquardt's scaling makes the step invariant to the units of
    the parameters; on Lafortune (rho_s ~ 0.05, C ~ 1, n ~ 20, and rho_s |C|^n degenerate) it halved the
    iterations from the same starts and reached a lower loss."""
    if scaling == "identity":
        return jnp.ones(jtj.shape[1:], jtj.dtype)
    diag = jnp.diagonal(jtj, axis1=0, axis2=1).T  # [P, B]
    top = jnp.maximum(_diag_max(jtj), jnp.finfo(jtj.dtype).tiny)[None, :]
    return jnp.maximum(diag / top, 1e-9)


def _diag_max(jtj):
    return jnp.max(jnp.diagonal(jtj, axis1=0, axis2=1), axis=-1)


def _lm_init(residual_fn, jacobian_fn, broadcasting, solver, x0, data, shared, box=None, row_chunks=None,
             tol=None) -> _LMState:
    """The LM state at ``x0 [P, B]`` (with ``box``, ``x0`` holds ``z``; ``row_chunks``: see
    :func:`_normal_equations`; ``tol``: a traced tolerance in place of ``solver.tol``)."""
    n_batch = x0.shape[-1]
    cost, jtj, grad = _normal_equations(residual_fn, jacobian_fn, broadcasting, x0, data, shared, box, row_chunks)
    mu, done, stationary = _start(solver, cost, jtj, grad, solver.tol if tol is None else tol)
    return _LMState(x=x0, cost=cost, jtj=jtj, grad=grad, mu=mu, nu=jnp.full((n_batch,), 2.0, x0.dtype),
                    done=done, converged=stationary, iters=jnp.zeros((n_batch,), jnp.int32),
                    fresh=jnp.zeros((n_batch,), bool), cost0=cost)


def _start(solver, cost, jtj, grad, tol):
    """``(mu, done, converged)`` of problems evaluated at their start (``cost [B]``, ``J^T J [P, P, B]``,
    ``J^T r [P, B]``): the initial damping, and done when not finite or already stationary (a dark texel, a padded
    row: converged before the first step).  Shared by :func:`_lm_init` and a fresh problem's first iteration."""
    mu = solver.damping * jnp.maximum(_diag_max(jtj), jnp.finfo(jtj.dtype).tiny)
    finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(grad), axis=0)
    stationary = finite & (jnp.max(jnp.abs(grad), axis=0) <= tol)
    return mu, ~finite | stationary, stationary


def fresh_state_host(x0, xp=np) -> _LMState:
    """The state of problems not evaluated yet, *batch first* arrays (``x0 [B, P]``, already inside the
    bounds; its MINUIT ``z`` is taken in the problem's first iteration): :func:`_lm_iterate` evaluates the normal
    equations at ``x0`` then, which sets what :func:`_lm_init` would.  Built on the host (``xp = numpy``), so that
    nothing is compiled per batch size; ``xp = jax.numpy`` builds it inside a jit (the lanes refilled on the
    device)."""
    n_batch, n_params = x0.shape
    dtype = x0.dtype

    def zeros(*shape, kind=None):
        return xp.zeros((n_batch,) + shape, kind or dtype)

    return _LMState(x=xp.array(x0, dtype, copy=True), cost=zeros(), jtj=zeros(n_params, n_params),
                    grad=zeros(n_params), mu=zeros(), nu=xp.full((n_batch,), 2.0, dtype), done=zeros(kind=bool),
                    converged=zeros(kind=bool), iters=zeros(kind=xp.int32), fresh=xp.ones((n_batch,), bool),
                    cost0=zeros())


def _lm_iterate(residual_fn, jacobian_fn, broadcasting, solver, state: _LMState, n_iter, data, shared, lower,
                upper, transform=False, row_chunks=None, tol=None, max_iter=None):
    """Up to ``n_iter`` LM iterations on every problem not yet done (Madsen & Nielsen 2004, alg. 3.16, as
    jaxopt): solve ``(J^T J + mu D) h = -J^T r`` on the free coordinates (``D`` = I or Marquardt's diagonal,
    ``solver.scaling``, :func:`_damping_scale`), ``x_new = clip(x + h)``, gain ratio
    ``rho = (F(x) - F(x_new)) / (L(0) - L(h))``; accept when ``rho > 0`` and ``F(x_new)`` finite, then
    ``mu *= max(1/3, 1 - (2 rho - 1)^3), nu = 2``, else ``mu *= nu, nu *= 2``.  A problem is done when a
    step passes the Madsen-Nielsen test, an accepted step passes MINPACK's ftol test (relative cost decrease
    <= tol), or when ``mu`` exceeds ``1e16 (1 + max diag J^T J)`` (no descent left at this precision:
    converged).  All arrays batch last (:class:`_LMState`).

    ``transform``: the state holds the MINUIT coordinates ``z`` (``x = x(z)`` inside ``[lower, upper]``), every
    coordinate is free and nothing is clipped, so a parameter can approach its bound and leave it again.  With
    projection a step that overshoots a bound lands on it, and a coordinate pinned there with its gradient
    pointing outward stays pinned (a Lafortune lobe switched off for good by ``rho_s = 0``).  ``row_chunks``: the
    residual chunks to sum (:func:`_normal_equations`).  ``tol``, ``max_iter``: traced values in place of
    ``solver.tol`` and ``solver.max_iter`` (the lanes pass them so that one compiled round serves fits that
    differ only in them).

    A ``fresh`` problem (:func:`fresh_state_host`) spends its first iteration on the evaluation at its start: its
    ``x`` (the start itself; with ``transform`` mapped to its ``z`` here first), a step of 0, and cost, ``J^T J``,
    ``J^T r``, ``mu``, ``done`` and ``converged`` set as :func:`_lm_init` sets them; its iteration count stays 0."""
    if transform:  # a fresh problem holds its start x0; the iterations run in its z
        state = state._replace(x=jnp.where(state.fresh, _to_z(state.x, lower, upper), state.x))

    def cond(carry):
        it, st = carry
        return (it < n_iter) & ~jnp.all(st.done)

    def body(carry):
        it, st = carry
        return it + 1, _lm_step(residual_fn, jacobian_fn, broadcasting, solver, st, data, shared, lower, upper,
                                transform, row_chunks, tol, max_iter)

    return jax.lax.while_loop(cond, body, (jnp.asarray(0), state))[1]


def _lm_step(residual_fn, jacobian_fn, broadcasting, solver, st: _LMState, data, shared, lower, upper,
             transform=False, row_chunks=None, tol=None, max_iter=None) -> _LMState:
    """One LM iteration of :func:`_lm_iterate` on every problem of ``st`` not yet done (all arrays batch last;
    with ``transform`` a fresh problem's ``x`` must already hold its ``z``)."""
    n_params = st.x.shape[0]
    n_res = jax.tree.leaves(data)[0].shape[0]  # batch-last data: the residual axis first
    eye = jnp.eye(n_params, dtype=st.x.dtype)[:, :, None]
    tol = solver.tol if tol is None else tol
    max_iter = solver.max_iter if max_iter is None else max_iter

    x, cost, jtj, grad, mu, nu, done = st.x, st.cost, st.jtj, st.grad, st.mu, st.nu, st.done
    scale = _damping_scale(jtj, solver.scaling)  # [P, B]
    if transform:
        free = jnp.ones_like(x)
        a = jtj + mu * eye * scale[None, :, :]
    else:
        # Coordinates at a bound whose descent direction points outward are held fixed this step.
        active = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = (~active).astype(x.dtype)  # [P, B]
        a = jtj * free[:, None] * free[None, :] + eye * (1.0 - free)[None, :] + mu * eye * scale[None, :, :]
    step = _linear_solve(a, -grad * free, solver.linear_solver, n_res)
    x_new = x + step if transform else jnp.clip(x + step, lower, upper)
    fresh = st.fresh
    x_new = jnp.where(fresh, x, x_new)  # a fresh problem is evaluated at its start
    h = x_new - x
    cost_new, jtj_new, grad_new = _normal_equations(residual_fn, jacobian_fn, broadcasting, x_new, data,
                                                    shared, (lower, upper) if transform else None, row_chunks)
    jtj_h = jnp.sum(jtj * h[None, :], axis=1)  # [P, B]
    predicted = -jnp.sum(h * grad, axis=0) - 0.5 * jnp.sum(h * jtj_h, axis=0)
    rho = (cost - cost_new) / jnp.where(predicted > 0, predicted, jnp.inf)
    ok = jnp.isfinite(cost_new) & jnp.all(jnp.isfinite(grad_new), axis=0) & jnp.isfinite(rho)
    accept = ok & (rho > 0) & ~done
    mu_accept = mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
    mu = jnp.where(accept, mu_accept, jnp.where(done, mu, mu * nu))
    nu = jnp.where(accept, 2.0, jnp.where(done, nu, 2.0 * nu))
    x = jnp.where(accept, x_new, x)
    small_cost = (cost - cost_new) <= tol * cost
    cost = jnp.where(accept, cost_new, cost)
    jtj = jnp.where(accept, jtj_new, jtj)
    grad = jnp.where(accept, grad_new, grad)
    # As jaxopt, the step test also applies to a rejected step: at a minimum in float32 the steps are
    # rejected for rounding noise, and waiting for mu to blow up would waste ~10 iterations per problem.
    small = ~done & (_step_converged(h, x, grad * free, tol, axis=0) | (accept & small_cost))
    stalled = ~done & ~accept & (mu > 1e16 * (1.0 + _diag_max(jtj)))
    iters = st.iters + (~done).astype(jnp.int32)
    capped = iters >= max_iter  # each problem's own cap: lanes run problems of different ages
    done = done | small | stalled | capped
    converged = st.converged | small | stalled
    # A fresh problem takes what _lm_init computes at x0 (x_new = x for it).
    mu0, done0, stationary0 = _start(solver, cost_new, jtj_new, grad_new, tol)
    return _LMState(x=x, cost=jnp.where(fresh, cost_new, cost), jtj=jnp.where(fresh, jtj_new, jtj),
                    grad=jnp.where(fresh, grad_new, grad), mu=jnp.where(fresh, mu0, mu), nu=jnp.where(fresh, 2.0, nu),
                    done=jnp.where(fresh, done0, done), converged=jnp.where(fresh, stationary0, converged),
                    iters=jnp.where(fresh, st.iters, iters), fresh=jnp.zeros_like(fresh),
                    cost0=jnp.where(fresh, cost_new, st.cost0))


def _to_batch_last(tree):
    return jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), tree)


def solve_loop(residual_fn, jacobian_fn, broadcasting, solver, x0, data, shared, lower, upper, transform=False,
               row_chunks=None):
    """The batched LM inside one jit (:func:`btfbench.fitting.solvers.lm.solve_in_jit`): a single while loop over
    all problems (no lanes); inputs and outputs batch first: ``(x [B, P], iterations [B], converged [B])``.
    ``transform``: bounds by reparametrisation, not projection (:func:`_lm_iterate`); ``row_chunks``: the residual
    chunks to sum (:func:`_normal_equations`)."""
    data_t, lower_t, upper_t = _to_batch_last((data, lower, upper))
    box = (lower_t, upper_t) if transform else None
    z0 = _to_z(x0.T, lower_t, upper_t) if transform else x0.T
    state = _lm_init(residual_fn, jacobian_fn, broadcasting, solver, z0, data_t, shared, box, row_chunks)
    state = _lm_iterate(residual_fn, jacobian_fn, broadcasting, solver, state, solver.max_iter, data_t, shared,
                        lower_t, upper_t, transform, row_chunks)
    x = _to_x(state.x, lower_t, upper_t)[0] if transform else state.x
    return x.T, state.iters, state.converged
