"""The one Levenberg-Marquardt seam: batched, jitted non-linear least squares for per-texel fits.

Every model that fits by non-linear least squares (``klobe``, Meseth et al. 2003 eq. 1; ``lafortune``) calls
:func:`solve_batched`; this is the only library module that imports jaxopt (benchmarks/bench_fit.py also
runs jaxopt with its own defaults, for comparison).  One call fits ``B`` independent problems
(texels, or texel x reflectance field) of the same size::

    minimise_x  0.5 * sum_m residual_fn(x, data_i, shared)[m] ** 2      for each i in 0..B-1

Backends (``LMOptions.solver``), all behind the same call and result (``"auto"``, the default, means the
model's preferred backend: ``klobe`` resolves it to ``"batched"`` before calling; here it means ``"jaxopt"``):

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
  whose state holds all ``B`` problems, the analytic Jacobian ``[B, M, P]``, the normal matrices ``[B, P, P]``
  solved by one batched Cholesky, per-problem damping (Nielsen's update, as jaxopt) and per-problem
  convergence masks (a converged problem is frozen).  Called outside ``jit`` it also compacts: every
  ``LMOptions.compact_every`` iterations the problems not yet done are gathered into a smaller padded batch
  (:func:`_solve_lm_compacted`), so the slow tail does not cost whole-batch iterations; that is most of its
  advantage over vmapped jaxopt, whose while loop runs every problem until the slowest one stops.  Measured
  on klobe (benchmarks/bench_fit.py) it is 1.5-3x faster than jaxopt; on the ill-conditioned Lafortune fits it
  needs more iterations than jaxopt, so jaxopt stays the default there (``solver="auto"``).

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

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import jaxopt

from .options import LMOptions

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
                  lower=None, upper=None, shared=None) -> LMResult:
    """Solve ``B`` independent non-linear least-squares problems by Levenberg-Marquardt.

    residual_fn(x ``[P]``, data_i, shared) -> r ``[M]`` (jax, pure); ``data_i`` is one problem's slice of
    ``data`` (a pytree whose leaves have leading dimension ``B``); ``shared`` is a pytree common to all problems
    (e.g. the light directions ``[M, 3]``), passed unbatched.
    jacobian_fn(x, data_i, shared) -> J ``[M, P]`` (``dr/dx``), analytic; used when ``options.jacobian ==
    "analytic"``; ``None`` (or ``options.jacobian == "forward"``) means ``jax.jacfwd`` of ``residual_fn``.
    x0 ``[B, P]`` initial guesses (clipped into the bounds first).
    lower, upper: ``[P]`` or ``[B, P]`` box bounds (``None``: unbounded; use ``-inf``/``inf`` per coordinate).
    options: :class:`fitting.options.LMOptions` (solver backend, Jacobian, linear solver, max_iter, tol, damping).

    Returns :class:`LMResult`.  Never raises for a bad problem (see the module docstring for the fallback).
    """
    if options.solver == "auto":
        # "auto" = the model's preferred backend; a model without a preference gets the reference, jaxopt.
        options = dataclasses.replace(options, solver="jaxopt")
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
        return _solve_lm_compacted(residual_fn, jac, options, x0, data, shared, lower, upper)
    return _solve_jit(residual_fn, jac, options, x0, data, shared, lower, upper)


def _traced(*trees) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(trees))


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _solve_jit(residual_fn, jacobian_fn, options, x0, data, shared, lower, upper) -> LMResult:
    x0 = jnp.clip(x0, lower, upper)
    if options.solver == "batched":
        x, iterations, converged = _solve_lm_batched(residual_fn, jacobian_fn, options, x0, data, shared,
                                                     lower, upper)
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


def _finalise(residual_fn, x0, x, iterations, converged, data, shared, lower, upper) -> LMResult:
    """Recompute the loss at the result and replace non-finite problems by their (finite) initial guess."""
    x = jnp.clip(x, lower, upper)
    loss = _mean_sq(residual_fn, x, data, shared)
    bad = ~(jnp.all(jnp.isfinite(x), axis=-1) & jnp.isfinite(loss))
    x = jnp.where(bad[:, None], x0, x)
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


def _step_converged(delta, x, grad, tol):
    """Madsen-Nielsen stopping test: ``||delta||_2 <= tol (||x||_2 + tol)`` or ``||grad||_inf <= tol``."""
    small_step = jnp.linalg.norm(delta, axis=-1) <= tol * (jnp.linalg.norm(x, axis=-1) + tol)
    small_grad = jnp.max(jnp.abs(grad), axis=-1) <= tol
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


# --- hand-written batched LM -----------------------------------------------------------------------------------


def _linear_solve(a, b, method):
    """Solve the damped normal equations ``a [B, P, P] x = b [B, P]``: batched LAPACK Cholesky for
    ``"cholesky"`` (a hand-unrolled Cholesky was tried: equally fast at run time for P = 8 but 5x slower to
    compile), LU otherwise.  A failed factorisation gives NaN, which the caller rejects as a step."""
    if method == "cholesky":
        factor = jax.scipy.linalg.cho_factor(a)
        return jax.scipy.linalg.cho_solve(factor, b[..., None])[..., 0]
    return jnp.linalg.solve(a, b[..., None])[..., 0]


class _LMState(NamedTuple):
    """State of the batched LM for ``B`` problems (all arrays have leading dimension ``B``)."""

    x: jax.Array          # [B, P]
    cost: jax.Array       # [B]  0.5 * sum r^2
    jtj: jax.Array        # [B, P, P]
    grad: jax.Array       # [B, P]  J^T r
    mu: jax.Array         # [B]  damping
    nu: jax.Array         # [B]  damping increase factor
    done: jax.Array       # [B]  bool: frozen (converged, stalled or non-finite)
    converged: jax.Array  # [B]  bool
    iters: jax.Array      # [B]  int32: iterations run


def _normal_equations(residual_fn, jacobian_fn, x, data, shared):
    """``(r [B, M], J^T J [B, P, P], J^T r [B, P])``; residual and Jacobian in one jitted computation, so XLA
    shares their common subexpressions (the lobe values)."""
    jac = jacobian_fn if jacobian_fn is not None else make_jacobian(residual_fn)
    r = jax.vmap(residual_fn, in_axes=(0, 0, None))(x, data, shared)
    j = jax.vmap(jac, in_axes=(0, 0, None))(x, data, shared)
    return r, jnp.einsum("bmp,bmq->bpq", j, j), jnp.einsum("bmp,bm->bp", j, r)


def _lm_init(residual_fn, jacobian_fn, options, x0, data, shared) -> _LMState:
    n_batch = x0.shape[0]
    r, jtj, grad = _normal_equations(residual_fn, jacobian_fn, x0, data, shared)
    cost = 0.5 * jnp.sum(jnp.square(r), axis=-1)
    diag_max = jnp.max(jnp.diagonal(jtj, axis1=-2, axis2=-1), axis=-1)
    mu = options.damping * jnp.maximum(diag_max, jnp.finfo(x0.dtype).tiny)
    finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(grad), axis=-1)
    # A problem already stationary at x0 (a dark texel, a padded row) is done before the first step.
    stationary = finite & (jnp.max(jnp.abs(grad), axis=-1) <= options.tol)
    return _LMState(x=x0, cost=cost, jtj=jtj, grad=grad, mu=mu, nu=jnp.full((n_batch,), 2.0, x0.dtype),
                    done=~finite | stationary, converged=stationary, iters=jnp.zeros((n_batch,), jnp.int32))


def _lm_iterate(residual_fn, jacobian_fn, options, state: _LMState, n_iter, data, shared, lower, upper):
    """Up to ``n_iter`` LM iterations on every problem not yet done (Madsen & Nielsen 2004, alg. 3.16, as
    jaxopt): solve ``(J^T J + mu I) h = -J^T r`` on the free coordinates, ``x_new = clip(x + h)``, gain ratio
    ``rho = (F(x) - F(x_new)) / (L(0) - L(h))``; accept when ``rho > 0`` and ``F(x_new)`` finite, then
    ``mu *= max(1/3, 1 - (2 rho - 1)^3), nu = 2``, else ``mu *= nu, nu *= 2``.  A problem is done when a
    step passes the Madsen-Nielsen test, an accepted step passes MINPACK's ftol test (relative cost decrease
    <= tol), or
    when ``mu`` exceeds ``1e16 (1 + max diag J^T J)`` (no descent left at this precision: converged)."""
    n_params = state.x.shape[1]
    eye = jnp.eye(n_params, dtype=state.x.dtype)
    tol = options.tol

    def cond(carry):
        it, st = carry
        return (it < n_iter) & ~jnp.all(st.done)

    def body(carry):
        it, st = carry
        x, cost, jtj, grad, mu, nu, done = st.x, st.cost, st.jtj, st.grad, st.mu, st.nu, st.done
        # Coordinates at a bound whose descent direction points outward are held fixed this step.
        active = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = (~active).astype(x.dtype)
        a = jtj * free[:, :, None] * free[:, None, :] + eye * (1.0 - free)[:, None, :]
        a = a + mu[:, None, None] * eye
        step = _linear_solve(a, -grad * free, options.linear_solver)
        x_new = jnp.clip(x + step, lower, upper)
        h = x_new - x
        r_new, jtj_new, grad_new = _normal_equations(residual_fn, jacobian_fn, x_new, data, shared)
        cost_new = 0.5 * jnp.sum(jnp.square(r_new), axis=-1)
        predicted = -jnp.sum(h * grad, axis=-1) - 0.5 * jnp.einsum("bp,bpq,bq->b", h, jtj, h)
        rho = (cost - cost_new) / jnp.where(predicted > 0, predicted, jnp.inf)
        ok = jnp.isfinite(cost_new) & jnp.all(jnp.isfinite(grad_new), axis=-1) & jnp.isfinite(rho)
        accept = ok & (rho > 0) & ~done
        mu_accept = mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        mu = jnp.where(accept, mu_accept, jnp.where(done, mu, mu * nu))
        nu = jnp.where(accept, 2.0, jnp.where(done, nu, 2.0 * nu))
        x = jnp.where(accept[:, None], x_new, x)
        small_cost = (cost - cost_new) <= tol * cost
        cost = jnp.where(accept, cost_new, cost)
        jtj = jnp.where(accept[:, None, None], jtj_new, jtj)
        grad = jnp.where(accept[:, None], grad_new, grad)
        # As jaxopt, the step test also applies to a rejected step: at a minimum in float32 the steps are
        # rejected for rounding noise, and waiting for mu to blow up would waste ~10 iterations per problem.
        small = ~done & (_step_converged(h, x, grad * free, tol) | (accept & small_cost))
        diag_max = jnp.max(jnp.diagonal(jtj, axis1=-2, axis2=-1), axis=-1)
        stalled = ~done & ~accept & (mu > 1e16 * (1.0 + diag_max))
        iters = st.iters + (~done).astype(jnp.int32)
        return it + 1, _LMState(x=x, cost=cost, jtj=jtj, grad=grad, mu=mu, nu=nu, done=done | small | stalled,
                                converged=st.converged | small | stalled, iters=iters)

    return jax.lax.while_loop(cond, body, (jnp.asarray(0), state))[1]


def _solve_lm_batched(residual_fn, jacobian_fn, options, x0, data, shared, lower, upper):
    """The batched LM inside one jit: a single while loop over all problems (no compaction)."""
    state = _lm_init(residual_fn, jacobian_fn, options, x0, data, shared)
    state = _lm_iterate(residual_fn, jacobian_fn, options, state, options.max_iter, data, shared, lower, upper)
    return state.x, state.iters, state.converged


_lm_init_jit = jax.jit(_lm_init, static_argnums=(0, 1, 2))
_lm_iterate_jit = jax.jit(_lm_iterate, static_argnums=(0, 1, 2))
_finalise_jit = jax.jit(_finalise, static_argnums=(0,))


def _bucket(count, full):
    """Padded size of a compacted batch: ``full / 4^j`` (>= 16), so that few shapes are ever compiled."""
    size = full
    while size // 4 >= max(count, 16):
        size //= 4
    return size


def _solve_lm_compacted(residual_fn, jacobian_fn, options, x0, data, shared, lower, upper) -> LMResult:
    """The batched LM with active-set compaction (Python loop over jitted rounds; concrete inputs only).

    Every ``options.compact_every`` iterations the problems not yet done are gathered into a smaller padded
    batch, so the last iterations of the few slow problems do not cost a whole-batch iteration each.  The
    full LM state is carried across rounds, so the result is the one of the uncompacted loop.
    """
    x0 = jnp.clip(x0, lower, upper)
    state = _lm_init_jit(residual_fn, jacobian_fn, options, x0, data, shared)
    n_batch = x0.shape[0]
    used = 0
    while used < options.max_iter:
        active = np.flatnonzero(~np.asarray(state.done))
        if active.size == 0:
            break
        n_iter = min(options.compact_every, options.max_iter - used)
        size = _bucket(active.size, n_batch)
        if size == n_batch:
            state = _lm_iterate_jit(residual_fn, jacobian_fn, options, state, n_iter, data, shared, lower, upper)
        else:
            index = np.concatenate([active, np.full(size - active.size, active[-1])])
            take = lambda a: a[index]  # noqa: E731
            sub = _lm_iterate_jit(residual_fn, jacobian_fn, options, jax.tree.map(take, state), n_iter,
                                  jax.tree.map(take, data), shared, take(lower), take(upper))
            real = index[:active.size]
            state = jax.tree.map(lambda full, part: full.at[real].set(part[:active.size]), state, sub)
        used += n_iter
    return _finalise_jit(residual_fn, x0, state.x, state.iters, state.converged, data, shared, lower, upper)
