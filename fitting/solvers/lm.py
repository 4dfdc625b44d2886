"""The one Levenberg-Marquardt seam: batched, jitted non-linear least squares for per-texel fits.

Every model that fits by non-linear least squares (``klobe``, Meseth et al. 2003 eq. 1; ``lafortune``) calls
:func:`solve_batched`; this is the only library module that imports jaxopt (benchmarks/bench_fit.py also
runs jaxopt with its own defaults, for comparison).  One call fits ``B`` independent problems
(texels, or texel x reflectance field) of the same size::

    minimise_x  0.5 * sum_m residual_fn(x, data_i, shared)[m] ** 2      for each i in 0..B-1

Backends (``LMOptions.solver``), all behind the same call and result (``"auto"``, the default, means the
model's preferred backend: ``klobe`` resolves it to ``"batched"`` before calling; here it means ``"jaxopt"``;
``tol``/``damping`` left ``None`` likewise take the model's values or :data:`btfbench.fitting.options.GENERIC_LM`):

* ``"jaxopt"`` -- ``jaxopt.LevenbergMarquardt`` vmapped over the batch (the reference implementation that the
  tests compare the others against).  ``materialize_jac=True`` with the linear solver of ``LMOptions``.
  jaxopt 0.8.5 has a bug: with ``materialize_jac=True`` and ``jac_fun=...`` its ``__post_init__`` never sets
  ``self._jac_fun`` (the assignment sits in the ``materialize_jac=False`` branch), so ``init_state`` raises
  ``AttributeError: _jac_fun``.  :class:`_JaxoptLM` subclasses the solver and sets the attribute after the
  parent's ``__post_init__``; that is the smallest fix (no change to jaxopt's algorithm, no custom_jvp
  indirection) and the test suite checks that the analytic function is really traced and agrees with
  forward mode.
* ``"optimistix"`` -- ``optimistix.LevenbergMarquardt`` (imported lazily, optional), for comparison.  The
  analytic Jacobian reaches it through a ``jax.custom_jvp`` wrapper of the residual (:func:`_with_jacobian`).
* ``"batched"`` -- a hand-written LM over the whole batch at once (:func:`_lm_iterate`): a ``lax.while_loop``
  whose state holds all problems *batch last* (parameters ``[P, B]``, Jacobian ``[M, P, B]``, normal matrices
  ``[P, P, B]``), so every operation is elementwise across problems and XLA vectorises it; the ``P (P + 1) / 2``
  distinct entries of ``J^T J`` are separate reductions over the residuals, and the damped ``P x P`` systems
  are solved by a Cholesky factorisation unrolled over ``P`` (:func:`_cholesky_solve`).  Per-problem damping
  (Nielsen's update, as jaxopt), per-problem convergence masks and per-problem iteration caps.  Called
  outside ``jit`` it runs a fixed number of *lanes* (``LMOptions.lanes``) that are refilled every
  ``LMOptions.compact_every`` iterations: finished problems leave, waiting ones enter
  (:func:`_solve_lm_compacted`), so the iterations computed are close to the iterations the problems need,
  whatever their spread (vmapped jaxopt's while loop runs every problem until the slowest one stops).  With
  ``broadcasting=True`` the model's residual and Jacobian are called once on the whole batch; otherwise they
  are vmapped.  Measured on klobe k = 2 (benchmarks/bench_fit.py, 2-core CPU): 34,084 fits/s against 5,537
  for vmapped jaxopt at the same settings and 184 for a scipy loop.  On the ill-conditioned Lafortune fits
  it needs more iterations than jaxopt, so jaxopt stays the default there (``solver="auto"``).

  What was measured on the way (per fit and iteration, B = 2048, k = 2): the batch-first layout with batched
  einsums for ``J^T J`` and LAPACK Cholesky calls cost about 6.5 us; batch last, 1.9 us, almost all of it the
  residual, Jacobian and reductions (a GEMM over light monomials, variadic reductions, scans over lights and
  tree sums were all as slow or slower in XLA on CPU).

Box bounds ``lower <= x <= upper`` (``-inf``/``inf`` for free coordinates): jaxopt and optimistix have none, so
the seam reparametrises (MINUIT's transforms: ``x = lo + (hi - lo) (1 + sin z) / 2`` for two-sided bounds,
``x = lo - 1 + sqrt(z^2 + 1)`` / ``x = hi + 1 - sqrt(z^2 + 1)`` for one-sided ones, chain rule applied to the
Jacobian); the batched backend projects (clips) and fixes coordinates whose bound is active.

Non-finite results never escape: a problem whose parameters or loss end non-finite (NaN in its data, an
overflow) gets ``x0`` back with ``fallback = True`` and ``converged = False``; its loss is the loss at ``x0`` when
finite, else :data:`LOSS_NONFINITE`.  Each problem is independent, so one bad problem cannot poison another.

Functions passed as ``residual_fn``/``jacobian_fn`` are static arguments of a jitted function: pass module-level
functions (not a fresh lambda per call) so compiled code is reused across chunks.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import jaxopt

from btfbench.fitting.options import LMOptions

__all__ = ["LMResult", "solve_batched", "SOLVERS", "LOSS_NONFINITE", "make_jacobian"]

#: Loss reported for a problem whose loss is not finite even at ``x0`` (e.g. NaN data); flagged ``fallback``.
LOSS_NONFINITE = float(np.finfo(np.float32).max)

SOLVERS = ("jaxopt", "optimistix", "batched")


class LMResult(NamedTuple):
    """Result of :func:`solve_batched` for ``B`` problems.

    params ``[B, P]``; converged ``[B]`` bool; iterations ``[B]`` int32; loss ``[B]`` float (mean squared
    residual, ``mean_m r_m^2``, at ``params``); fallback ``[B]`` bool (non-finite result replaced by ``x0``).
    """

    params: jax.Array
    converged: jax.Array
    iterations: jax.Array
    loss: jax.Array
    fallback: jax.Array


def make_jacobian(residual_fn: Callable) -> Callable:
    """Forward-mode Jacobian ``J(x, data_i, shared) -> [M, P]`` of ``residual_fn`` with respect to ``x``."""
    return jax.jacfwd(residual_fn, argnums=0)


def solve_batched(residual_fn: Callable, x0, data, options: LMOptions, jacobian_fn: Callable | None = None,
                  lower=None, upper=None, shared=None, broadcasting: bool = False) -> LMResult:
    """Solve ``B`` independent non-linear least-squares problems by Levenberg-Marquardt.

    residual_fn(x ``[P]``, data_i, shared) -> r ``[M]`` (jax, pure); ``data_i`` is one problem's slice of
    ``data`` (a pytree whose leaves have leading dimension ``B``); ``shared`` is a pytree common to all problems
    (e.g. the light directions ``[M, 3]``), passed unbatched.
    jacobian_fn(x, data_i, shared) -> J ``[M, P]`` (``dr/dx``), analytic; used when ``options.jacobian ==
    "analytic"``; ``None`` (or ``options.jacobian == "forward"``) means ``jax.jacfwd`` of ``residual_fn``.
    x0 ``[B, P]`` initial guesses (clipped into the bounds first).
    lower, upper: ``[P]`` or ``[B, P]`` box bounds (``None``: unbounded; use ``-inf``/``inf`` per coordinate).
    options: :class:`btfbench.fitting.options.LMOptions` (solver backend, Jacobian, linear solver, max_iter, tol, damping).
    broadcasting: ``residual_fn`` and ``jacobian_fn`` also accept a trailing batch dimension -- ``x`` ``[P, B]``
    and data leaves ``[..., B]`` give ``r`` ``[M, B]`` and ``J`` ``[M, P, B]`` (``shared`` stays unbatched).
    The batched backend then calls them once on the whole batch in its batch-last layout (XLA vectorises
    across problems); otherwise it vmaps them over the last axis (same result, slower).  The other backends
    always use the one-problem signature.

    Returns :class:`LMResult`.  Never raises for a bad problem (see the module docstring for the fallback).
    """
    # "auto" / None = the model's preference; a model that resolved nothing gets the reference (GENERIC_LM).
    options = options.resolved()
    if options.solver not in SOLVERS:
        raise ValueError(f"unknown LM solver {options.solver!r}; known: {SOLVERS} or 'auto'")
    if options.jacobian not in ("analytic", "forward"):
        raise ValueError(f"LMOptions.jacobian must be 'analytic' or 'forward', not {options.jacobian!r}")
    x0 = jnp.asarray(x0)
    if x0.ndim != 2:
        raise ValueError(f"x0 must be [B, P], got shape {x0.shape}")
    dtype = x0.dtype if jnp.issubdtype(x0.dtype, jnp.floating) else jnp.float32
    x0 = x0.astype(dtype)
    n_params = x0.shape[1]
    lower = jnp.full((n_params,), -jnp.inf, dtype) if lower is None else jnp.asarray(lower, dtype)
    upper = jnp.full((n_params,), jnp.inf, dtype) if upper is None else jnp.asarray(upper, dtype)
    lower = jnp.broadcast_to(lower, x0.shape)
    upper = jnp.broadcast_to(upper, x0.shape)
    use_analytic = options.jacobian == "analytic" and jacobian_fn is not None
    jac = jacobian_fn if use_analytic else None
    if options.solver == "batched" and options.compact_every > 0 and not _traced(x0, data, shared, lower, upper):
        return _solve_lm_compacted(residual_fn, jac, bool(broadcasting), options, x0, data, shared, lower, upper)
    return _solve_jit(residual_fn, jac, bool(broadcasting), options, x0, data, shared, lower, upper)


def _traced(*trees) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(trees))


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _solve_jit(residual_fn, jacobian_fn, broadcasting, options, x0, data, shared, lower, upper) -> LMResult:
    x0 = jnp.clip(x0, lower, upper)
    if options.solver == "batched":
        x, iterations, converged = _solve_lm_batched(residual_fn, jacobian_fn, broadcasting, options, x0, data,
                                                     shared, lower, upper)
    else:
        solve_one = _solve_one_jaxopt if options.solver == "jaxopt" else _solve_one_optimistix
        x, iterations, converged = jax.vmap(
            lambda x0_i, d_i, lo_i, hi_i: solve_one(residual_fn, jacobian_fn, options, x0_i, d_i, shared, lo_i, hi_i),
            in_axes=(0, 0, 0, 0),
        )(x0, data, lower, upper)
    return _finalise(residual_fn, x0, x, iterations, converged, data, shared, lower, upper)


def _mean_sq(residual_fn, x, data, shared):
    r = jax.vmap(residual_fn, in_axes=(0, 0, None))(x, data, shared)
    return jnp.mean(jnp.square(r), axis=-1)


def _finalise(residual_fn, x0, x, iterations, converged, data, shared, lower, upper, loss=None,
              loss0=None) -> LMResult:
    """Replace non-finite problems by their (finite) initial guess; ``loss`` / ``loss0`` (mean squared residual
    at ``x`` / ``x0``) are recomputed unless given (the batched LM has them from its state)."""
    x = jnp.clip(x, lower, upper)
    if loss is None:
        loss = _mean_sq(residual_fn, x, data, shared)
    bad = ~(jnp.all(jnp.isfinite(x), axis=-1) & jnp.isfinite(loss))
    x = jnp.where(bad[:, None], x0, x)
    if loss0 is None:
        loss0 = _mean_sq(residual_fn, x0, data, shared)
    loss = jnp.where(bad, loss0, loss)
    # x0 itself may be non-finite if the caller's initialisation saw NaN data: zero it rather than leak it.
    x = jnp.where(jnp.isfinite(x), x, 0.0)
    loss = jnp.where(jnp.isfinite(loss), loss, LOSS_NONFINITE)
    return LMResult(params=x, converged=converged & ~bad, iterations=iterations.astype(jnp.int32),
                    loss=loss, fallback=bad)


# --- bounds by reparametrisation (jaxopt, optimistix) -----------------------------------------------------------


def _to_x(z, lo, hi):
    """Bounded ``x`` from unbounded ``z`` (MINUIT transforms), elementwise; returns ``(x, dx/dz)``."""
    has_lo, has_hi = jnp.isfinite(lo), jnp.isfinite(hi)
    lo_f = jnp.where(has_lo, lo, 0.0)
    hi_f = jnp.where(has_hi, hi, 0.0)
    half = 0.5 * (hi_f - lo_f)
    x_two = lo_f + half * (1.0 + jnp.sin(z))
    d_two = half * jnp.cos(z)
    root = jnp.sqrt(z * z + 1.0)
    x_lo = lo_f - 1.0 + root
    x_hi = hi_f + 1.0 - root
    d_one = z / root
    x = jnp.where(has_lo & has_hi, x_two, jnp.where(has_lo, x_lo, jnp.where(has_hi, x_hi, z)))
    dxdz = jnp.where(has_lo & has_hi, d_two, jnp.where(has_lo, d_one, jnp.where(has_hi, -d_one, 1.0)))
    return x, dxdz


def _to_z(x, lo, hi):
    """Inverse of :func:`_to_x` (``x`` already inside the bounds)."""
    has_lo, has_hi = jnp.isfinite(lo), jnp.isfinite(hi)
    lo_f = jnp.where(has_lo, lo, 0.0)
    hi_f = jnp.where(has_hi, hi, 0.0)
    span = jnp.where(has_lo & has_hi, hi_f - lo_f, 1.0)
    z_two = jnp.arcsin(jnp.clip(2.0 * (x - lo_f) / span - 1.0, -1.0, 1.0))
    z_lo = jnp.sqrt(jnp.maximum(jnp.square(x - lo_f + 1.0) - 1.0, 0.0))
    z_hi = jnp.sqrt(jnp.maximum(jnp.square(hi_f - x + 1.0) - 1.0, 0.0))
    return jnp.where(has_lo & has_hi, z_two, jnp.where(has_lo, z_lo, jnp.where(has_hi, z_hi, x)))


def _z_problem(residual_fn, jacobian_fn, lo, hi):
    """Residual and (analytic or None) Jacobian in the unbounded ``z`` coordinates."""

    def residual_z(z, data_i, shared):
        return residual_fn(_to_x(z, lo, hi)[0], data_i, shared)

    if jacobian_fn is None:
        return residual_z, None

    def jacobian_z(z, data_i, shared):
        x, dxdz = _to_x(z, lo, hi)
        return jacobian_fn(x, data_i, shared) * dxdz[None, :]

    return residual_z, jacobian_z


def _step_converged(delta, x, grad, tol, axis=-1):
    """Madsen-Nielsen stopping test: ``||delta||_2 <= tol (||x||_2 + tol)`` or ``||grad||_inf <= tol``, norms
    over the parameter ``axis``."""
    small_step = jnp.linalg.norm(delta, axis=axis) <= tol * (jnp.linalg.norm(x, axis=axis) + tol)
    small_grad = jnp.max(jnp.abs(grad), axis=axis) <= tol
    return small_step | small_grad


# --- jaxopt (reference) ----------------------------------------------------------------------------------------


class _JaxoptLM(jaxopt.LevenbergMarquardt):
    """``jaxopt.LevenbergMarquardt`` with the 0.8.5 ``materialize_jac=True, jac_fun=...`` bug fixed.

    Upstream ``__post_init__`` only stores ``jac_fun`` as ``_jac_fun`` when ``materialize_jac`` is False, so the
    materialised path raises ``AttributeError: _jac_fun``.  Setting it here makes jaxopt call the analytic
    Jacobian exactly where it would call its own ``jax.jacfwd``.
    """

    def __post_init__(self):
        super().__post_init__()
        if self.materialize_jac and self.jac_fun is not None:
            self._jac_fun = self.jac_fun


def _solve_one_jaxopt(residual_fn, jacobian_fn, options, x0, data_i, shared, lo, hi):
    residual_z, jacobian_z = _z_problem(residual_fn, jacobian_fn, lo, hi)
    solver = _JaxoptLM(
        residual_fun=residual_z,
        maxiter=options.max_iter,
        damping_parameter=options.damping,
        stop_criterion="madsen-nielsen",
        tol=options.tol,
        xtol=options.tol,
        gtol=options.tol,
        solver=options.linear_solver,
        materialize_jac=True,
        jac_fun=jacobian_z,
        implicit_diff=False,
        jit=True,
        unroll=False,
    )
    z0 = _to_z(x0, lo, hi)
    z, state = solver.run(z0, data_i, shared)
    converged = _step_converged(state.delta, z, state.gradient, options.tol)
    return _to_x(z, lo, hi)[0], state.iter_num, converged


# --- optimistix (comparison) -----------------------------------------------------------------------------------


def _with_jacobian(residual_fn, jacobian_fn):
    """``residual_fn`` whose forward-mode derivative in ``x`` is ``jacobian_fn(x, ...) @ dx``.

    Tangents of ``data_i``/``shared`` are ignored: the seam never differentiates with respect to the data.
    """

    @jax.custom_jvp
    def residual(x, data_i, shared):
        return residual_fn(x, data_i, shared)

    @residual.defjvp
    def _jvp(primals, tangents):
        x, data_i, shared = primals
        return residual_fn(x, data_i, shared), jacobian_fn(x, data_i, shared) @ tangents[0]

    return residual


def _solve_one_optimistix(residual_fn, jacobian_fn, options, x0, data_i, shared, lo, hi):
    import lineax as lx
    import optimistix as optx

    residual_z, jacobian_z = _z_problem(residual_fn, jacobian_fn, lo, hi)
    if jacobian_z is not None:
        residual_z = _with_jacobian(residual_z, jacobian_z)
    linear = {"cholesky": lx.Cholesky(), "lu": lx.LU(), "qr": lx.QR()}.get(options.linear_solver, lx.QR())
    if isinstance(linear, lx.Cholesky):
        # optimistix's damped step solves the stacked [J; sqrt(mu) I] system, which is not square: QR it is.
        linear = lx.QR()
    solver = optx.LevenbergMarquardt(rtol=options.tol, atol=options.tol, linear_solver=linear)
    z0 = _to_z(x0, lo, hi)
    sol = optx.least_squares(lambda z, args: residual_z(z, *args), solver, z0, args=(data_i, shared),
                             max_steps=options.max_iter, throw=False)
    converged = sol.result == optx.RESULTS.successful
    return _to_x(sol.value, lo, hi)[0], sol.stats["num_steps"], converged


# --- hand-written batched LM (batch-last layout) ----------------------------------------------------------------
#
# Everything here is "batch last" (structure of arrays): parameters ``[P, B]``, residuals ``[M, B]``, Jacobians
# ``[M, P, B]``, normal matrices ``[P, P, B]``, per-problem scalars ``[B]``.  On CPU, XLA then vectorises every
# elementwise operation and every reduction over the residuals across problems; the batched-matrix layout
# ``[B, P, P]`` with batched einsums and LAPACK Cholesky calls was measured 2-3x slower per iteration for the
# normal equations and 13x slower for the 8 x 8 solves (P = 8, B = 8192, 2-core CPU).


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


def _normal_equations(residual_fn, jacobian_fn, broadcasting, x, data, shared):
    """``(cost [B] = 0.5 sum r^2, J^T J [P, P, B], J^T r [P, B])`` at ``x`` ``[P, B]``.

    Residual and Jacobian are traced into one computation (XLA shares their common subexpressions, e.g. the
    lobe values); the ``P (P + 1) / 2`` distinct entries of ``J^T J`` are separate reductions over the
    residual axis, each vectorised across the batch (faster on CPU than any batched contraction tried).
    """
    res_b, jac_b = _batch_fns(residual_fn, jacobian_fn, broadcasting)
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


#: Largest parameter count solved by the unrolled Cholesky (its code grows as P^3; LAPACK beyond).
UNROLLED_MAX_PARAMS = 16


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


def _linear_solve(a, b, method):
    """Solve the damped normal equations ``a [P, P, B] x = b [P, B]`` (batch last): the unrolled Cholesky for
    ``"cholesky"`` and ``P <= UNROLLED_MAX_PARAMS``, batched LAPACK (Cholesky or LU) otherwise.  A failed
    factorisation gives NaN, which the caller rejects as a step."""
    if method == "cholesky" and a.shape[0] <= UNROLLED_MAX_PARAMS:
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


def _diag_max(jtj):
    return jnp.max(jnp.diagonal(jtj, axis1=0, axis2=1), axis=-1)


def _lm_init(residual_fn, jacobian_fn, broadcasting, options, x0, data, shared) -> _LMState:
    n_batch = x0.shape[-1]
    cost, jtj, grad = _normal_equations(residual_fn, jacobian_fn, broadcasting, x0, data, shared)
    mu = options.damping * jnp.maximum(_diag_max(jtj), jnp.finfo(x0.dtype).tiny)
    finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(grad), axis=0)
    # A problem already stationary at x0 (a dark texel, a padded row) is done before the first step.
    stationary = finite & (jnp.max(jnp.abs(grad), axis=0) <= options.tol)
    return _LMState(x=x0, cost=cost, jtj=jtj, grad=grad, mu=mu, nu=jnp.full((n_batch,), 2.0, x0.dtype),
                    done=~finite | stationary, converged=stationary, iters=jnp.zeros((n_batch,), jnp.int32))


def _lm_iterate(residual_fn, jacobian_fn, broadcasting, options, state: _LMState, n_iter, data, shared, lower,
                upper):
    """Up to ``n_iter`` LM iterations on every problem not yet done (Madsen & Nielsen 2004, alg. 3.16, as
    jaxopt): solve ``(J^T J + mu I) h = -J^T r`` on the free coordinates, ``x_new = clip(x + h)``, gain ratio
    ``rho = (F(x) - F(x_new)) / (L(0) - L(h))``; accept when ``rho > 0`` and ``F(x_new)`` finite, then
    ``mu *= max(1/3, 1 - (2 rho - 1)^3), nu = 2``, else ``mu *= nu, nu *= 2``.  A problem is done when a
    step passes the Madsen-Nielsen test, an accepted step passes MINPACK's ftol test (relative cost decrease
    <= tol), or when ``mu`` exceeds ``1e16 (1 + max diag J^T J)`` (no descent left at this precision:
    converged).  All arrays batch last (:class:`_LMState`)."""
    n_params = state.x.shape[0]
    eye = jnp.eye(n_params, dtype=state.x.dtype)[:, :, None]
    tol = options.tol

    def cond(carry):
        it, st = carry
        return (it < n_iter) & ~jnp.all(st.done)

    def body(carry):
        it, st = carry
        x, cost, jtj, grad, mu, nu, done = st.x, st.cost, st.jtj, st.grad, st.mu, st.nu, st.done
        # Coordinates at a bound whose descent direction points outward are held fixed this step.
        active = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = (~active).astype(x.dtype)  # [P, B]
        a = jtj * free[:, None] * free[None, :] + eye * (1.0 - free)[None, :] + mu * eye
        step = _linear_solve(a, -grad * free, options.linear_solver)
        x_new = jnp.clip(x + step, lower, upper)
        h = x_new - x
        cost_new, jtj_new, grad_new = _normal_equations(residual_fn, jacobian_fn, broadcasting, x_new, data,
                                                        shared)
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
        capped = iters >= options.max_iter  # each problem's own cap: lanes run problems of different ages
        return it + 1, _LMState(x=x, cost=cost, jtj=jtj, grad=grad, mu=mu, nu=nu,
                                done=done | small | stalled | capped, converged=st.converged | small | stalled,
                                iters=iters)

    return jax.lax.while_loop(cond, body, (jnp.asarray(0), state))[1]


def _to_batch_last(tree):
    return jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), tree)


def _solve_lm_batched(residual_fn, jacobian_fn, broadcasting, options, x0, data, shared, lower, upper):
    """The batched LM inside one jit: a single while loop over all problems (no compaction); inputs and
    outputs batch first, as :func:`solve_batched`."""
    data_t, lower_t, upper_t = _to_batch_last((data, lower, upper))
    state = _lm_init(residual_fn, jacobian_fn, broadcasting, options, x0.T, data_t, shared)
    state = _lm_iterate(residual_fn, jacobian_fn, broadcasting, options, state, options.max_iter, data_t, shared,
                        lower_t, upper_t)
    return state.x.T, state.iters, state.converged


_finalise_jit = jax.jit(_finalise, static_argnums=(0,))


def _lm_round(residual_fn, jacobian_fn, broadcasting, options, full, index, data, shared, lower, upper):
    """One round of :func:`_solve_lm_compacted`: gather problems ``index`` ``[W]`` of ``full`` (an
    :class:`_LMState` stored batch first, rows contiguous) into batch-last lanes, run ``options.compact_every``
    iterations, scatter the lanes back.  Returns ``(full, done [W])``."""
    def lanes(a):
        return jnp.moveaxis(a[index], 0, -1)

    state = _lm_iterate(residual_fn, jacobian_fn, broadcasting, options, jax.tree.map(lanes, full),
                        options.compact_every, jax.tree.map(lanes, data), shared, lanes(lower), lanes(upper))
    full = jax.tree.map(lambda f, part: f.at[index].set(jnp.moveaxis(part, -1, 0)), full, state)
    return full, state.done


_lm_round_jit = jax.jit(_lm_round, static_argnums=(0, 1, 2, 3), donate_argnums=(4,))


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _lm_init_batch_first(residual_fn, jacobian_fn, broadcasting, options, x0, data, shared):
    state = _lm_init(residual_fn, jacobian_fn, broadcasting, options, x0.T, _to_batch_last(data), shared)
    return jax.tree.map(lambda a: jnp.moveaxis(a, -1, 0), state)


def _bucket(count, full):
    """Lane count for ``count`` remaining problems: ``full / 4^j`` (>= 16), so that few shapes are compiled."""
    size = full
    while size // 4 >= max(count, 16):
        size //= 4
    return size


def _solve_lm_compacted(residual_fn, jacobian_fn, broadcasting, options, x0, data, shared, lower,
                        upper) -> LMResult:
    """The batched LM over a fixed number of lanes, refilled as problems finish (concrete inputs only).

    All ``B`` problems are initialised at once; then ``min(B, options.lanes)`` of them run in the lanes for
    ``options.compact_every`` iterations at a time, after which every finished lane is written back and refilled
    with the next waiting problem.  So the iterations computed are the iterations the problems need (plus at most
    ``compact_every - 1`` idle ones per problem), whatever their spread, with one compiled lane shape; once no
    problem waits, the lanes shrink by factors of 4 as the last ones finish.  Each problem carries its own LM
    state and iteration count across rounds, so the result is the one of a single while loop over the batch.
    """
    x0 = jnp.clip(x0, lower, upper)
    full = _lm_init_batch_first(residual_fn, jacobian_fn, broadcasting, options, x0, data, shared)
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
        full, done = _lm_round_jit(residual_fn, jacobian_fn, broadcasting, options, full, jnp.asarray(index), data,
                                   shared, lower, upper)
        done = np.asarray(done)[:current.size]
        if finished is None and done.any():
            finished = int(current[np.argmax(done)])
        running = current[~done]
    scale = 2.0 / n_res  # cost = 0.5 sum r^2 -> mean r^2
    return _finalise_jit(residual_fn, x0, full.x, full.iters, full.converged, data, shared, lower, upper,
                         full.cost * scale, cost0 * scale)
