"""``lafortune``: per-texel Lafortune lobes over the whole 4D data (McAllister et al. 2002; Lafortune et al. 1997).

One parameter set per texel (``per_view = False``), fitted to all views x lights of the texel's BTF values:

    Y(l, v) = ( rho_d + sum_{i=1..k} rho_s,i * max(Cx,i lx vx + Cy,i ly vy + Cz,i lz vz, 0) ^ n_i ) * cos(theta_l)

(tangent frame, z = normal, l and v pointing away from the surface, ``cos(theta_l) = max(lz, 0)``).  The bracket
is the Lafortune BRDF; BTF values in btfbench include the foreshortening cosine (the renderer relies on that:
see :mod:`btfbench.models.base`), and McAllister et al. fit the lobes to BRDF values, so the model multiplies
the cosine in (``cosine=True``, the default).  ``cosine=False`` fits the bracket to the values as they are: right
only for data whose cosine was divided out (an apparent-BRDF table), and what fits written before the option
existed meant (:meth:`Lafortune.legacy_options`).

``max(s, 0)^n`` is taken as 0 for ``s <= 0`` (also when ``n = 0``) and ``s^n`` is evaluated as
``exp(min(n log s, MAX_LOG))`` (:data:`btfbench.models.lobes.MAX_LOG`) so that no exponent overflows float32.

Layout (pinned): ``params["rho_d"]`` ``[H, W, 1]``, ``params["lobes"]`` ``[H, W, k, 5]`` = (rho_s, Cx, Cy, Cz, n).

Generalisation: a lobe narrower than the spacing of the measured directions is not determined by the samples
(LM can park it between them, where it then blows up).  The exponents are therefore bounded by what the light
sampling resolves: :func:`exponent_bound` allows a full width at half maximum down to the mean angular spacing
of the fitted lights (``n <= ln(1/2) / ln(cos(spacing / 2))``: 80 for the 15-degree Bonn sampling), never above
:data:`N_MAX`.

Fit: Levenberg-Marquardt (:func:`btfbench.fitting.solvers.problem.least_squares`), by default on the batched
backend (``lm_defaults``), with the analytic Jacobian (:func:`lafortune_jacobian`); residual and Jacobian
broadcast over a trailing batch axis, and the normal equations are accumulated over chunks of
:data:`RESIDUAL_CHUNK` of the ``V x L`` samples (``LeastSquares.residual_chunk``), which keeps each chunk's
Jacobian in cache.  Samples with equal ``l * v`` in float32 (on the Bonn sampling, ``(v, l)``, ``(l, v)`` and
their mirror images) are merged into one row first (:func:`merge_equal_samples`, exact in the solver's float32:
6561 samples -> 1464-1529 rows), padded with rows of weight 0 to a bucket (:func:`row_bucket`).  Bounds ``rho_s >= 0``,
``0 <= n <= exponent_bound``, kept by the MINUIT reparametrisation (``BatchedLM(bounds="transform")``, see
:data:`BOUNDS`), so a lobe can leave ``rho_s = 0`` again.  Initialisation is data-driven: for each
combination of ``k`` standard lobe shapes (forward scattering ``Cx = Cy < 0``, retro-reflection ``Cx = Cy > 0``,
normal-centred ``Cx = Cy = 0``; a few exponents) the linear coefficients ``rho_d, rho_s`` are solved by
least squares (one pseudo-inverse per combination, shared by all texels since the shapes only depend on the
directions); each texel starts LM from its ``starts`` best combinations -- all starts of all texels in one
batched solve -- and keeps the lowest loss.  With ``nested`` (default) the ``k - 1`` lobe fit plus a null lobe
is one more start, so ``k`` lobes never fit a texel worse than ``k - 1`` (LM does not increase the loss from its
start).

This module holds the model and its fit; the lobe terms, residual, Jacobian, exponent bound and the merged
sample rows are :mod:`btfbench.models.lafortune_terms`'s, the shape buckets :mod:`btfbench.models.buckets`'s (all
importable from here too).
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from btfbench.fitting.solvers.problem import BatchedLM, LeastSquares, least_squares, solver_for
from btfbench.fitting.transfer import to_device
from btfbench.models.base import Model, smooth_map
from btfbench.models.buckets import MIN_PROBLEMS, MIN_ROW_CHUNKS, RESIDUAL_CHUNK, problem_bucket, row_bucket
from btfbench.models.lafortune_terms import (N_MAX, _clamped_pow, _losses, coarse_rows, cosine_weights,
                                             direction_products, exponent_bound, lafortune_jacobian,
                                             lafortune_residual, lafortune_value, merge_equal_samples, pad_rows)
from btfbench.models.lobes import MAX_LOG
from btfbench.models.lafortune_spec import SPEC
from btfbench.models.registry import register
from btfbench.models.spec import ModelSpec

__all__ = ["Lafortune", "lafortune_residual", "lafortune_jacobian", "lafortune_value", "direction_products",
           "cosine_weights", "exponent_bound", "STANDARD_LOBES", "N_MAX", "MAX_LOG", "RESIDUAL_CHUNK",
           "merge_equal_samples", "coarse_rows", "row_bucket", "pad_rows", "problem_bucket", "BOUNDS", "MIN_PROBLEMS"]

#: Smallest start value of rho_s relative to the texel's mean luminance: a start exactly on the bound 0 has a
#: zero derivative and could never leave it.
RHO_FLOOR = 1e-2
#: :data:`btfbench.models.buckets.MIN_ROW_CHUNKS` for the coarse stage too (:func:`coarse_rows`: 609 merged rows
#: of the Bonn sampling, 3 chunks): the full stage's bucket, so that the coarse and the full solves of one
#: parameter count run one compiled LM round (the lanes take ``tol`` and ``max_iter`` as traced values,
#: :mod:`btfbench.fitting.solvers.lanes`): fewer compiles, and warm fits as fast as with a bucket of their own.
COARSE_MIN_ROW_CHUNKS = MIN_ROW_CHUNKS
#: Problems (texel x start) per LM solve: bounds the memory of one call (the data is ``[B, M]``).
BATCH_PROBLEMS = 8192
#: Below this many samples per texel every start runs on all samples; from it on, first on a quarter
#: (:func:`coarse_rows`, see ``Lafortune._solve_starts``).
COARSE_MIN_SAMPLES = 2048
#: One sample in this many takes part in the coarse stage.
COARSE_STRIDE = 4
#: LM lanes of the batched backend for Lafortune (its Jacobian chunk is ``[RESIDUAL_CHUNK, P, lanes]``), refilled
#: every :data:`COMPACT_EVERY` iterations.  An iteration over 1529 rows costs so much more than a refill that
#: narrow lanes refilled often lose the least to finished problems (wide lanes refilled rarely sit partly idle).
#: Since the rounds gather and scatter in jits of their own, a refill every 2 iterations is faster than every one.
#: The result is the same bit for bit: each problem's iterations are its own whichever lanes share its round, and
#: the lanes take ``compact_every`` as a traced value.  With the lanes refilled on the device after every
#: iteration (``LMOptions.refill = "device"``, the default) there are no rounds and ``COMPACT_EVERY`` applies only
#: to ``refill = "host"``; the device schedule is the faster one at the same mean loss and iterations.
LANES = 64
COMPACT_EVERY = 2
#: Iteration cap and tolerance of the coarse stage (``_solve_starts``), which only chooses the start: looser than
#: the full stage's 50 and 1e-6, for more texels/s at the same loss against the bounded scipy loop
#: (``benchmarks/bench_fit.py --model lafortune`` compares them).
COARSE_MAX_ITER = 20
COARSE_TOL = 1e-4

#: Bounds of the LM (``BatchedLM.bounds``): ``"transform"``, LM in MINUIT coordinates, so that a lobe whose rho_s
#: approaches 0 can come back (projected, corduroy lost a lobe for good on 2 of 3 texels: loss 1.19x scipy's).
BOUNDS = "transform"
#: A lobe (rho_s, Cx, Cy, Cz, n) appended to a (k-1)-lobe solution as a start for k lobes; its rho_s is set to
#: the texel's start floor (:data:`RHO_FLOOR`): in the MINUIT coordinates of the LM a lobe starting at exactly 0
#: has a zero derivative and could never grow.
NULL_LOBE = (0.0, 0.0, 0.0, 1.0, 1.0)

#: Standard start lobes ``(Cx, Cy, Cz, n)``: forward scattering (specular-like), retro-reflection, normal-centred.
STANDARD_LOBES = (
    (-1.0, -1.0, 1.0, 8.0),
    (-1.0, -1.0, 1.0, 32.0),
    (-1.0, -1.0, 1.0, 2.0),
    (1.0, 1.0, 1.0, 8.0),
    (1.0, 1.0, 1.0, 2.0),
    (0.0, 0.0, 1.0, 1.0),
    (0.0, 0.0, 1.0, 4.0),
)


@register
@dataclass(frozen=True)
class Lafortune(Model):
    """Sum of ``lobes`` generalized cosine lobes plus a diffuse term, one set per texel for all views/lights,
    times the light's cosine (``cosine``)."""

    lobes: int = 2
    starts: int = 2
    nested: bool = True
    cosine: bool = True

    spec: ClassVar[ModelSpec] = SPEC
    #: Hook ``models/lafortune.glsl`` reads (rho_s, Cx, Cy, Cz, n) per lobe, then rho_d.
    gpu_params: ClassVar[tuple[str, ...]] = ("lobes", "rho_d")

    def __post_init__(self):
        if not 1 <= int(self.lobes) <= len(STANDARD_LOBES):
            raise ValueError(f"lafortune needs 1 <= lobes <= {len(STANDARD_LOBES)}, got {self.lobes}")
        if int(self.starts) < 1:
            raise ValueError(f"lafortune needs starts >= 1, got {self.starts}")

    @classmethod
    def legacy_options(cls, options: dict) -> dict:
        """Fits written before the ``cosine`` option existed evaluated the bracket alone (``cosine=False``)."""
        return options if "cosine" in options else {**options, "cosine": False}

    @property
    def n_params(self) -> int:
        return 1 + 5 * int(self.lobes)

    def param_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        return {"rho_d": (1,), "lobes": (int(self.lobes), 5)}

    def evaluate(self, params: dict, light, view):
        """Luminance ``[...]`` for ``light``, ``view`` ``[..., 3]`` (broadcast together)."""
        light = jnp.asarray(light, jnp.float32)
        view = jnp.asarray(view, jnp.float32)
        light, view = jnp.broadcast_arrays(light, view)
        q = light * view  # [..., 3]
        lobes = jnp.asarray(params["lobes"], jnp.float32)
        x = jnp.concatenate([jnp.asarray(params["rho_d"], jnp.float32).reshape(1), lobes.reshape(-1)])
        shape = q.shape[:-1]
        y = lafortune_value(x, q.reshape(-1, 3)).reshape(shape)
        return y * jnp.maximum(light[..., 2], 0.0) if self.cosine else y

    def gpu_defines(self, n_lights: int) -> dict:
        return {"LOBES": int(self.lobes), "LAFORTUNE_COSINE": int(bool(self.cosine))}

    def random_params(self, rng, views, lights, height, width, smooth_base=None, colour=None):
        """Forward-scattering lobes (``Cx = Cy`` in [-1.1, -0.6], ``Cz`` in [0.6, 1.1], n in [2, 30]); smooth:
        rho_d a smooth map around 0.2, exponents ``10 (1 + base)``."""
        k, h, w = int(self.lobes), height, width
        rho_d = rng.uniform(0.05, 0.3, (h, w, 1)).astype(np.float32)
        lob = np.zeros((h, w, k, 5), np.float32)
        lob[..., 0] = rng.uniform(0.2, 1.0, (h, w, k))
        lob[..., 1:3] = -rng.uniform(0.6, 1.1, (h, w, k, 1))
        lob[..., 3] = rng.uniform(0.6, 1.1, (h, w, k))
        lob[..., 4] = rng.uniform(2.0, 30.0, (h, w, k))
        if smooth_base is not None:
            rho_d[...] = (0.2 + 0.1 * smooth_map(rng, (h, w), 1.0))[..., None]
            lob[..., 4] = 10.0 * (1 + smooth_base)[..., None]
        return {"rho_d": rho_d, "lobes": lob}

    # --- fitting -------------------------------------------------------------------------------------------
    def bounds(self, n_max: float = N_MAX) -> tuple[np.ndarray, np.ndarray]:
        """Lower/upper bounds ``[1 + 5k]``: rho_s >= 0, 0 <= n <= ``n_max``; rho_d and C free.

        C is left unbounded (its scale trades off against rho_s); overflow is prevented by :data:`MAX_LOG`.
        """
        lo_lobe = [0.0, -np.inf, -np.inf, -np.inf, 0.0]
        hi_lobe = [np.inf, np.inf, np.inf, np.inf, float(n_max)]
        lower = np.array([-np.inf] + lo_lobe * int(self.lobes), np.float32)
        upper = np.array([np.inf] + hi_lobe * int(self.lobes), np.float32)
        return lower, upper

    def initial_guesses(self, lum: np.ndarray, q: np.ndarray, weights: np.ndarray | None = None,
                        n_max: float = N_MAX) -> tuple[np.ndarray, np.ndarray]:
        """Data-driven starts: ``lum [M, N]`` -> ``x0 [starts, N, P]`` and their losses ``[starts, N]``.

        For every combination of ``k`` :data:`STANDARD_LOBES` (exponents clipped to ``n_max``) the linear part
        (rho_d, rho_s) is solved by least squares (pseudo-inverse of the ``[M, 1 + k]`` shape matrix, rows times
        ``weights [M]`` (the cosines; ``None``: 1), shared by all texels), rho_s clipped to >= 0 (then floored
        at :data:`RHO_FLOOR` times the mean so LM can move it); the ``starts`` combinations with the lowest loss
        are kept per texel.
        """
        k = int(self.lobes)
        m, n = lum.shape
        wcol = np.ones((m, 1)) if weights is None else np.asarray(weights, np.float64).reshape(m, 1)
        combos = list(itertools.combinations(range(len(STANDARD_LOBES)), k))
        guesses = np.zeros((len(combos), n, self.n_params))
        losses = np.zeros((len(combos), n))
        floor = RHO_FLOOR * np.abs(lum).mean(axis=0) + 1e-6
        lum_sq = np.einsum("mn,mn->n", lum, lum)
        every = np.array(STANDARD_LOBES, np.float64)  # [7, 4]
        every[:, 3] = np.minimum(every[:, 3], n_max)
        # The columns of every combination are among 1 + 7 shared ones: their products are formed once.
        basis = wcol * np.concatenate([np.ones((m, 1)), _clamped_pow(q @ every[:, :3].T, every[:, 3])], axis=1)
        basis_t = np.ascontiguousarray(basis.T)  # a transposed operand makes numpy's matmul far slower
        basis_lum = basis_t @ lum  # [8, N]
        basis_sq = basis_t @ basis  # [8, 8]
        for ci, combo in enumerate(combos):
            shapes = every[list(combo)]  # [k, 4]
            cols = [0] + [1 + j for j in combo]
            gtl = basis_lum[cols]  # [1 + k, N]
            gtg = basis_sq[np.ix_(cols, cols)]
            coef = np.linalg.pinv(gtg, rcond=1e-10, hermitian=True) @ gtl  # least squares, [1 + k, N]
            coef[1:] = np.maximum(coef[1:], 0.0)
            # mean squared residual of the clipped coefficients, from the normal equations (exact)
            sq = lum_sq - 2 * np.einsum("cn,cn->n", coef, gtl) + np.einsum("cn,cd,dn->n", coef, gtg, coef)
            losses[ci] = np.maximum(sq, 0.0) / m
            coef[1:] = np.maximum(coef[1:], floor)
            guesses[ci, :, 0] = coef[0]
            lobe = guesses[ci, :, 1:].reshape(n, k, 5)
            lobe[:, :, 0] = coef[1:].T
            lobe[:, :, 1:] = shapes[None]
        order = np.argsort(losses, axis=0, kind="stable")[: int(self.starts)]  # [starts, N]
        x0 = np.take_along_axis(guesses, order[:, :, None], axis=0)
        return x0.astype(np.float32), np.take_along_axis(losses, order, axis=0)

    def fit_chunk(self, lum, views, lights, options):
        """LM per texel over all ``V x L`` samples; ``lum [V, L, N]`` -> ``rho_d [N, 1]``, ``lobes [N, k, 5]``.

        Every start of every texel goes into one batched solve (up to :data:`BATCH_PROBLEMS` problems per call).
        ``options.lm`` must be resolved (the driver's :func:`btfbench.fitting.driver.resolved_fit_options`); the
        model does not resolve LM settings itself.  The exponent bound is :func:`exponent_bound` of ``lights``.
        """
        lum = np.asarray(lum, np.float64)
        v_count, l_count, n = lum.shape
        k = int(self.lobes)
        q = direction_products(views, lights)  # [M, 3]
        weights = cosine_weights(v_count, lights) if self.cosine else None
        n_max = exponent_bound(lights)
        lum_m = lum.reshape(v_count * l_count, n)  # [M, N] (view-major like q)
        x0_all, init_loss = self.initial_guesses(lum_m, q, weights, n_max)
        x_sub = None
        if k > 1 and self.nested:
            # The (k-1)-lobe fit plus a null lobe (rho_s = 0) is one more start, and the result if nothing beats
            # it: so k lobes never fit a texel worse than k - 1.
            sub, sub_stats = dataclasses.replace(self, lobes=k - 1).fit_chunk(lum, views, lights, options)
            null = np.tile(np.array(NULL_LOBE, np.float32), (n, 1))
            null[:, 0] = RHO_FLOOR * np.abs(lum_m).mean(axis=0) + 1e-6
            x_sub = np.concatenate([sub["rho_d"], sub["lobes"].reshape(n, -1), null], axis=1)
            x0_all = np.concatenate([x0_all, x_sub[None]], axis=0)
        best_x, best_loss, conv, iters, fallback = self._solve_starts(x0_all, lum_m, q, weights, n_max, options,
                                                                      l_count)
        if x_sub is not None:
            keep = np.asarray(sub_stats["loss"], np.float64) < best_loss
            best_x[keep] = x_sub[keep]
            best_loss[keep] = sub_stats["loss"][keep]
            conv[keep] = sub_stats["converged"][keep]
            fallback[keep] = sub_stats["fallback"][keep]
        # A texel where no LM run gave a finite result keeps its best linear start.
        failed = ~np.isfinite(best_loss)
        if failed.any():
            best_x[failed] = x0_all[0, failed]
            best_loss[failed] = init_loss[0, failed]
            fallback[failed] = True
        params = {"rho_d": best_x[:, :1].astype(np.float32),
                  "lobes": best_x[:, 1:].reshape(n, k, 5).astype(np.float32)}
        stats = {"converged": conv, "iterations": iters, "loss": best_loss.astype(np.float32),
                 "fallback": fallback}
        return params, stats

    def _solve_starts(self, x0_all, lum_m, q, weights, n_max, options, n_lights):
        """LM from every start ``x0_all [S, N, P]`` on ``lum_m [M, N]``; per texel the lowest loss wins.

        With at least :data:`COARSE_MIN_SAMPLES` samples every start is first refined on a stratified
        ``1 / COARSE_STRIDE`` of the samples (:func:`coarse_rows`), the refined or original start with the lowest
        loss on *all* samples is kept per texel, and LM finishes from it on all samples: the result is an LM
        solution of the full problem, at a fraction of the cost of running every start on all samples.

        The solves run on the samples merged by :func:`merge_equal_samples` (an exact reduction of the same
        objective: on the Bonn sampling, where views and lights are the same 81 directions, 1529 rows instead of
        6561); the losses returned are those of all ``M`` samples.  The coarse stage runs at most
        :data:`COARSE_MAX_ITER` iterations at tolerance :data:`COARSE_TOL`: it only picks the start.

        Returns ``(x [N, P], loss [N], converged [N], iterations [N] (coarse + full, of the winning start),
        fallback [N])``.
        """
        n_starts, n, n_params = x0_all.shape
        m_all = q.shape[0]
        w = np.ones(m_all) if weights is None else np.asarray(weights, np.float64)
        coarse = coarse_rows(m_all // n_lights, n_lights, COARSE_STRIDE) if m_all >= COARSE_MIN_SAMPLES else None
        lum_g, q_g, w_g = merge_equal_samples(lum_m, q, w)
        rows = len(q_g)
        lum_t, q_g, w_g = pad_rows(lum_g, q_g, w_g, MIN_ROW_CHUNKS)  # [N, R]: R >= G + 1 rows, padding of weight 0
        solver = _solver(options.lm)
        if coarse is None:
            xs, loss, conv, iters, bad = self._solve(x0_all, lum_t, q_g, w_g, n_max, solver, rows)
            coarse_iters = np.zeros(n, np.int32)
        else:
            # The coarse pattern is symmetric in (view, light), so it keeps or drops the samples of a group together.
            lum_c, q_c, w_c = merge_equal_samples(lum_m[coarse], q[coarse], w[coarse])
            rows_c = len(q_c)
            lum_c, q_c, w_c = pad_rows(lum_c, q_c, w_c, COARSE_MIN_ROW_CHUNKS)
            coarse_solver = dataclasses.replace(solver, max_iter=min(int(solver.max_iter), COARSE_MAX_ITER),
                                                tol=max(float(solver.tol), COARSE_TOL))
            xc, _, _, iters_c, _ = self._solve(x0_all, lum_c, q_c, w_c, n_max, coarse_solver, rows_c)
            # Chosen on all samples, not on the coarse ones: on corduroy the coarse loss preferred narrow lobes
            # that fit the quarter and missed the rest (1.18x scipy's loss against 1.00x).
            candidates = np.concatenate([x0_all, xc], axis=0)  # [2S, N, P]
            pick = np.argmin(_losses(candidates, lum_t, q_g, w_g), axis=0)  # the same padding for all: argmin
            cols = np.arange(n)
            coarse_iters = np.concatenate([np.zeros_like(iters_c), iters_c], axis=0)[pick, cols]
            xs, loss, conv, iters, bad = self._solve(candidates[pick, cols][None], lum_t, q_g, w_g, n_max, solver,
                                                     rows)
        win = np.argmin(loss, axis=0)  # [N]; the first start wins ties
        cols = np.arange(n)
        best_loss = loss[win, cols] * (rows / m_all)  # mean over the merged rows -> over all M samples
        best_x = np.where(np.isfinite(best_loss)[:, None], xs[win, cols], x0_all[0])
        return (best_x.astype(np.float32), best_loss, conv[win, cols], coarse_iters + iters[win, cols],
                ~np.isfinite(best_loss))

    def _solve(self, x0_all, lum_t, q, w, n_max, solver, rows=None):
        """One batched LM solve of every start by ``solver`` (:func:`_solver`): ``x0_all [S, N, P]``,
        ``lum_t [N, M]``, ``q [M, 3]``, ``w [M]`` (of which the first ``rows`` are real, the rest padding of weight
        0: :func:`pad_rows`) -> ``(x [S, N, P], loss [S, N] (mean over the real rows, inf where not finite),
        converged, iterations, fallback)``."""
        n_starts, n, n_params = x0_all.shape
        lower, upper = self.bounds(n_max)
        shared = (to_device(q, jnp.float32), to_device(w, jnp.float32))
        out = [np.zeros((n_starts, n, n_params), np.float32), np.full((n_starts, n), np.inf),
               np.zeros((n_starts, n), bool), np.zeros((n_starts, n), np.int32), np.ones((n_starts, n), bool)]
        block = max(1, BATCH_PROBLEMS // n_starts)  # texels per call; all their starts together
        pad = np.zeros(n_params, np.float32)
        pad[1:] = np.tile(np.asarray(NULL_LOBE, np.float32), int(self.lobes))
        for b0 in range(0, n, block):
            b1 = min(n, b0 + block)
            width = b1 - b0
            count = n_starts * width
            size = problem_bucket(count)
            # Padding problems (MIN_PROBLEMS) after the real ones: data 0 and every term 0 (rho_d = rho_s = 0), so
            # the residual and the gradient are exactly 0 and the LM is done with them before its first step.
            x0 = np.empty((size, n_params), np.float32)
            x0[:count] = x0_all[:, b0:b1].reshape(-1, n_params)  # [S * width, P], start-major
            x0[count:] = pad
            data = np.zeros((size, lum_t.shape[1]), lum_t.dtype)
            data[:count].reshape(n_starts, width, -1)[:] = lum_t[b0:b1]  # each start's copy of the texels' rows
            problem = LeastSquares(lafortune_residual, to_device(data), jacobian=lafortune_jacobian, shared=shared,
                                   lower=to_device(lower), upper=to_device(upper), broadcasting=True,
                                   residual_chunk=RESIDUAL_CHUNK, residual_rows=rows)
            res = least_squares(problem, solver, to_device(x0))
            xs = np.asarray(res.params)[:count].reshape(n_starts, width, n_params)
            loss = np.asarray(res.loss, np.float64)[:count].reshape(n_starts, width)  # mean squared residual
            fb = np.asarray(res.fallback)[:count].reshape(n_starts, width)
            finite = np.isfinite(xs).all(axis=2) & np.isfinite(loss) & ~fb
            out[0][:, b0:b1] = xs
            out[1][:, b0:b1] = np.where(finite, loss, np.inf)
            out[2][:, b0:b1] = np.asarray(res.converged)[:count].reshape(n_starts, width)
            out[3][:, b0:b1] = np.asarray(res.iterations)[:count].reshape(n_starts, width)
            out[4][:, b0:b1] = ~finite
        return tuple(out)


def _solver(lm):
    """The solver of the resolved settings ``lm`` (:func:`btfbench.fitting.solvers.problem.solver_for`, the batched
    backend's bounds :data:`BOUNDS`), the batched backend's lanes capped at :data:`LANES` and its rounds at
    :data:`COMPACT_EVERY`."""
    solver = solver_for(lm, bounds=BOUNDS)
    if isinstance(solver, BatchedLM):
        solver = dataclasses.replace(solver, lanes=min(int(solver.lanes), LANES),
                                     compact_every=min(int(solver.compact_every), COMPACT_EVERY))
    return solver
