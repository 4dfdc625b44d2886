"""``lafortune``: per-texel Lafortune lobes over the whole 4D data (McAllister et al. 2002; Lafortune et al. 1997).

One parameter set per texel (``per_view = False``), fitted to all views x lights of the texel's apparent BRDF:

    f(l, v) = rho_d + sum_{i=1..k} rho_s,i * max(Cx,i lx vx + Cy,i ly vy + Cz,i lz vz, 0) ^ n_i

(tangent frame, z = normal, l and v pointing away from the surface; the data already contains the cosine
factor, so luminance = f).  ``max(s, 0)^n`` is taken as 0 for ``s <= 0`` (also when ``n = 0``) and
``s^n`` is evaluated as ``exp(min(n log s, MAX_LOG))`` (:data:`btfbench.models.lobes.MAX_LOG`) so that no
exponent overflows float32 (and its square in the normal equations is avoided because such a start has a huge
loss and LM steps away from it).

Layout (pinned): ``params["rho_d"]`` ``[H, W, 1]``, ``params["lobes"]`` ``[H, W, k, 5]`` = (rho_s, Cx, Cy, Cz, n).

Fit: Levenberg-Marquardt through :func:`btfbench.fitting.solvers.lm.solve_batched` with the analytic Jacobian
(:func:`lafortune_jacobian`), bounds ``rho_s >= 0``, ``0 <= n <= N_MAX``.  Initialisation is
data-driven: for each combination of ``k`` standard lobe shapes (forward scattering ``Cx = Cy < 0``,
retro-reflection ``Cx = Cy > 0``, normal-centred ``Cx = Cy = 0``; a few exponents) the linear coefficients
``rho_d, rho_s`` are solved by least squares (one pseudo-inverse per combination, shared by all texels since
the shapes only depend on the directions); each texel starts LM from its ``starts`` best combinations and
keeps the lowest loss.  With ``nested`` (default) the ``k - 1`` lobe fit plus a null lobe is one more start,
so ``k`` lobes never fit a texel worse than ``k - 1`` (LM does not increase the loss from its start).
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.models.base import Model
from btfbench.models.lobes import MAX_LOG
from btfbench.models.registry import register

__all__ = ["Lafortune", "lafortune_residual", "lafortune_jacobian", "lafortune_value", "STANDARD_LOBES",
           "N_MAX", "MAX_LOG"]

#: Upper bound of the lobe exponents (a sharper lobe is not resolved by a 15-degree sampling anyway).
N_MAX = 512.0
#: Smallest start value of rho_s relative to the texel's mean luminance: a start exactly on the bound 0 has a
#: zero derivative in the seam's bound reparametrisation and could never leave it.
RHO_FLOOR = 1e-2
#: Floats of Jacobian (``M x P``) per LM batch; bounds memory of one solver call.
JACOBIAN_BUDGET = 24_000_000

#: A lobe contributing nothing (rho_s = 0) appended to a (k-1)-lobe solution as a start for k lobes.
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


def _lobe_terms(x, q):
    """``x [1 + 5k]``, ``q [M, 3] = (lx vx, ly vy, lz vz)`` -> (s [M, k], positive, log s, s^n) pieces."""
    lobes = x[1:].reshape(-1, 5)
    rho_s, cvec, n = lobes[:, 0], lobes[:, 1:4], lobes[:, 4]
    s = q @ cvec.T  # [M, k]
    pos = s > 0
    log_s = jnp.log(jnp.where(pos, s, 1.0))
    expo = jnp.minimum(n * log_s, MAX_LOG)
    pn = jnp.where(pos, jnp.exp(expo), 0.0)
    return rho_s, n, s, pos, log_s, pn


def lafortune_value(x, q):
    """``f`` at the ``M`` direction pairs: ``x [1 + 5k]`` (rho_d, then (rho_s, Cx, Cy, Cz, n) per lobe) -> ``[M]``."""
    rho_s, _, _, _, _, pn = _lobe_terms(x, q)
    return x[0] + pn @ rho_s


def lafortune_residual(x, lum, q):
    """Residual ``f(x) - lum`` ``[M]`` of one texel: ``lum [M]``, ``q [M, 3]`` (shared by all texels)."""
    return lafortune_value(x, q) - lum


def lafortune_jacobian(x, lum, q):
    """Analytic Jacobian ``[M, 1 + 5k]`` of :func:`lafortune_residual`.

    d/d rho_d = 1;  d/d rho_s = p^n;  d/dC = rho_s n p^(n-1) q;  d/dn = rho_s p^n log p   (p = s > 0, else 0).
    """
    rho_s, n, s, pos, log_s, pn = _lobe_terms(x, q)
    m = q.shape[0]
    # n p^(n-1) = n p^n / p: formed from the capped p^n, zero where the lobe is clamped.
    dpow = jnp.where(pos, n * pn / jnp.where(pos, s, 1.0), 0.0)  # [M, k]
    d_rho_s = pn
    d_c = (rho_s * dpow)[:, :, None] * q[:, None, :]  # [M, k, 3]
    d_n = rho_s * pn * log_s
    lobe_cols = jnp.concatenate([d_rho_s[:, :, None], d_c, d_n[:, :, None]], axis=2)  # [M, k, 5]
    return jnp.concatenate([jnp.ones((m, 1), x.dtype), lobe_cols.reshape(m, -1)], axis=1)


def direction_products(views, lights) -> np.ndarray:
    """``q [V * L, 3] = (lx vx, ly vy, lz vz)`` for every (view, light) pair, view-major like ``lum [V, L]``."""
    v = np.asarray(views, np.float64)[:, None, :]
    lt = np.asarray(lights, np.float64)[None, :, :]
    return (v * lt).reshape(-1, 3)


def _clamped_pow(s, n):
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return np.where(s > 0, np.exp(np.minimum(n * np.log(np.where(s > 0, s, 1.0)), MAX_LOG)), 0.0)


@register
@dataclass(frozen=True)
class Lafortune(Model):
    """Sum of ``lobes`` generalized cosine lobes plus a diffuse term, one set per texel for all views/lights."""

    lobes: int = 2
    starts: int = 2
    nested: bool = True

    id: ClassVar[str] = "lafortune"
    per_view: ClassVar[bool] = False
    #: Hook ``models/lafortune.glsl`` reads (rho_s, Cx, Cy, Cz, n) per lobe, then rho_d.
    gpu_params: ClassVar[tuple[str, ...]] = ("lobes", "rho_d")
    citation: ClassVar[str] = ("D. K. McAllister, A. Lastra, W. Heidrich, 'Efficient Rendering of Spatial "
                               "Bi-directional Reflectance Distribution Functions', Graphics Hardware 2002; "
                               "E. P. F. Lafortune, S.-C. Foo, K. E. Torrance, D. P. Greenberg, 'Non-linear "
                               "Approximation of Reflectance Functions', SIGGRAPH 1997")

    def __post_init__(self):
        if not 1 <= int(self.lobes) <= len(STANDARD_LOBES):
            raise ValueError(f"lafortune needs 1 <= lobes <= {len(STANDARD_LOBES)}, got {self.lobes}")
        if int(self.starts) < 1:
            raise ValueError(f"lafortune needs starts >= 1, got {self.starts}")

    @property
    def n_params(self) -> int:
        return 1 + 5 * int(self.lobes)

    def param_shapes(self, n_lights: int) -> dict[str, tuple[int, ...]]:
        return {"rho_d": (1,), "lobes": (int(self.lobes), 5)}

    def evaluate(self, params: dict, light, view):
        """Luminance ``[...]`` for ``light``, ``view`` ``[..., 3]`` (broadcast together)."""
        light = jnp.asarray(light, jnp.float32)
        view = jnp.asarray(view, jnp.float32)
        q = light * view  # [..., 3]
        lobes = jnp.asarray(params["lobes"], jnp.float32)
        x = jnp.concatenate([jnp.asarray(params["rho_d"], jnp.float32).reshape(1), lobes.reshape(-1)])
        shape = q.shape[:-1]
        return lafortune_value(x, q.reshape(-1, 3)).reshape(shape)

    def gpu_defines(self, n_lights: int) -> dict:
        return {"LOBES": int(self.lobes)}

    def random_params(self, rng, views, lights, height, width, smooth_base=None, colour=None):
        """Forward-scattering lobes (``Cx = Cy`` in [-1.1, -0.6], ``Cz`` in [0.6, 1.1], n in [2, 30]); smooth:
        rho_d a smooth map around 0.2, exponents ``10 (1 + base)``."""
        from btfbench.models.base import smooth_map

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
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower/upper bounds ``[1 + 5k]``: rho_s >= 0, 0 <= n <= N_MAX; rho_d and C free.

        C is left unbounded: a two-sided bound would make the seam's sine reparametrisation scale C by the
        bound's half width; overflow is prevented by :data:`MAX_LOG` instead.
        """
        lo_lobe = [0.0, -np.inf, -np.inf, -np.inf, 0.0]
        hi_lobe = [np.inf, np.inf, np.inf, np.inf, N_MAX]
        lower = np.array([-np.inf] + lo_lobe * int(self.lobes), np.float32)
        upper = np.array([np.inf] + hi_lobe * int(self.lobes), np.float32)
        return lower, upper

    def initial_guesses(self, lum: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Data-driven starts: ``lum [M, N]`` -> ``x0 [starts, N, P]`` and their losses ``[starts, N]``.

        For every combination of ``k`` :data:`STANDARD_LOBES` the linear part (rho_d, rho_s) is solved by least
        squares (pseudo-inverse of the ``[M, 1 + k]`` shape matrix, shared by all texels), rho_s clipped to >= 0
        (then floored at :data:`RHO_FLOOR` times the mean so LM can move it);
        the ``starts`` combinations with the lowest loss are kept per texel.
        """
        k = int(self.lobes)
        m, n = lum.shape
        combos = list(itertools.combinations(range(len(STANDARD_LOBES)), k))
        guesses = np.zeros((len(combos), n, self.n_params))
        losses = np.zeros((len(combos), n))
        for ci, combo in enumerate(combos):
            shapes = np.array([STANDARD_LOBES[j] for j in combo])  # [k, 4]
            s = q @ shapes[:, :3].T  # [M, k]
            g = np.concatenate([np.ones((m, 1)), _clamped_pow(s, shapes[:, 3])], axis=1)  # [M, 1 + k]
            coef = np.linalg.pinv(g, rcond=1e-8) @ lum  # [1 + k, N]
            coef[1:] = np.maximum(coef[1:], 0.0)
            resid = g @ coef - lum
            coef[1:] = np.maximum(coef[1:], RHO_FLOOR * np.abs(lum).mean(axis=0) + 1e-6)
            losses[ci] = np.mean(resid * resid, axis=0)
            guesses[ci, :, 0] = coef[0]
            lobe = guesses[ci, :, 1:].reshape(n, k, 5)
            lobe[:, :, 0] = coef[1:].T
            lobe[:, :, 1:] = shapes[None]
        order = np.argsort(losses, axis=0, kind="stable")[: int(self.starts)]  # [starts, N]
        x0 = np.take_along_axis(guesses, order[:, :, None], axis=0)
        return x0.astype(np.float32), np.take_along_axis(losses, order, axis=0)

    def fit_chunk(self, lum, views, lights, options):
        """LM per texel over all ``V x L`` samples; ``lum [V, L, N]`` -> ``rho_d [N, 1]``, ``lobes [N, k, 5]``.

        ``options.lm`` must be resolved (the driver's :func:`btfbench.fitting.driver.resolved_fit_options`); the
        model does not resolve LM settings itself.
        """
        from btfbench.fitting.solvers.lm import solve_batched

        lum = np.asarray(lum, np.float64)
        v_count, l_count, n = lum.shape
        k = int(self.lobes)
        q = direction_products(views, lights)  # [M, 3]
        lum_m = lum.reshape(v_count * l_count, n)  # [M, N] (view-major like q)
        x0_all, init_loss = self.initial_guesses(lum_m, q)
        if k > 1 and self.nested:
            # The (k-1)-lobe fit plus a null lobe (rho_s = 0) is one more start: LM never increases the loss
            # from its start, so k lobes never fit worse than k - 1 on the same texel.
            sub, _ = dataclasses.replace(self, lobes=k - 1).fit_chunk(lum, views, lights, options)
            null = np.tile(np.array(NULL_LOBE, np.float32), (n, 1))
            x_sub = np.concatenate([sub["rho_d"], sub["lobes"].reshape(n, -1), null], axis=1)
            x0_all = np.concatenate([x0_all, x_sub[None]], axis=0)
        lower, upper = self.bounds()
        jac = lafortune_jacobian if options.lm.jacobian == "analytic" else None
        m = q.shape[0]
        batch = int(max(1, min(n, JACOBIAN_BUDGET // (m * self.n_params))))
        q32 = jnp.asarray(q, jnp.float32)
        lum_t = lum_m.T.astype(np.float32)  # [N, M]
        best_x = x0_all[0].copy()
        best_loss = np.full(n, np.inf)
        conv = np.zeros(n, bool)
        iters = np.zeros(n, np.int32)
        fallback = np.zeros(n, bool)
        for start in range(x0_all.shape[0]):
            for b0 in range(0, n, batch):
                b1 = min(n, b0 + batch)
                pad = batch - (b1 - b0)  # padded to the batch shape: one compilation per chunk size
                x0 = np.pad(x0_all[start, b0:b1], ((0, pad), (0, 0)), mode="edge")
                data_lum = np.pad(lum_t[b0:b1], ((0, pad), (0, 0)), mode="edge")
                res = solve_batched(lafortune_residual, jnp.asarray(x0), jnp.asarray(data_lum), options.lm,
                                    jacobian_fn=jac, lower=jnp.asarray(lower), upper=jnp.asarray(upper),
                                    shared=q32)
                xs = np.asarray(res.params)[: b1 - b0]
                loss = np.asarray(res.loss, np.float64)[: b1 - b0]  # mean squared residual
                finite = np.isfinite(xs).all(axis=1) & np.isfinite(loss)
                loss = np.where(finite, loss, np.inf)
                better = loss < best_loss[b0:b1]
                sl = slice(b0, b1)
                best_x[sl] = np.where(better[:, None], xs, best_x[sl])
                best_loss[sl] = np.where(better, loss, best_loss[sl])
                conv[sl] = np.where(better, np.asarray(res.converged)[: b1 - b0], conv[sl])
                iters[sl] = np.where(better, np.asarray(res.iterations)[: b1 - b0], iters[sl])
                fallback[sl] = np.where(better, np.asarray(res.fallback)[: b1 - b0], fallback[sl])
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

