"""Fits per second of the k-lobe model (paper eq. 1), k = 2, 81 lights (UBO2003), per LM backend, against a
``scipy.optimize.least_squares(method="lm")`` per-texel loop on the same fields (prints numbers; no assertions).
With ``--model lafortune``: texels per second of the per-texel Lafortune fit on all 81 x 81 samples against a
scipy loop from the same starts (see :func:`lafortune_main`).

    python benchmarks/bench_fit.py                     # 8192 fields, scipy loop on the first 400 of them
    python benchmarks/bench_fit.py --fields 16384 --scipy 1000 --backends batched,jaxopt
    python benchmarks/bench_fit.py --lobes 4 --backends batched --no-pipeline   # other lobe counts
    python benchmarks/bench_fit.py --model lafortune   # 16 x 16 texels of two materials, scipy on 24 of them

Data: reflectance fields of the analytic ``klobe`` material (``btfbench.data.synthetic.analytic.klobe_truth``: a broad
lobe plus a glossy lobe near the mirror direction), the glossy lobe removed on 30 % of the fields (1-2 lobes),
plus Gaussian noise of 1 % of the field's maximum, clipped at 0.

Two measurements:

* **single solve**: one k = 2 LM solve from the same start (``btfbench.models.klobe.initial_theta``: broad low-pass lobe
  + strongest high-pass peak) on the same normalised fields, by every backend of ``btfbench.fitting.solvers.lm.solve_batched``
  (bounded, analytic Jacobian, klobe's LM settings ``btfbench.models.klobe.LM_DEFAULTS``: tol 1e-4, damping 1e-4), by
  the batched backend at the generic tight settings (tol 1e-6, damping 1e-3), by jaxopt with all its default options (CG linear solver, matrix-free
  Jacobian, maxiter 30, tol 1e-3; unbounded) and by the scipy loop (float64, analytic Jacobian, unbounded:
  method="lm" has no bounds).  The scipy rate over the first ``--scipy`` fields is the baseline of the ratio.
* **pipeline**: ``btfbench.models.klobe.fit_fields`` (what ``btfbench fit`` runs: the staged principal-direction
  initialisation, i.e. two 1-lobe candidate solves and one 2-lobe solve, plus pinned conversion).

``batched`` is what ``klobe`` runs by default (``LMOptions.solver="auto"``); ``jaxopt`` is the reference.

Compile (warm-up) time is excluded from the rates and reported separately; each LM rate is the fastest of
``--repeat`` timed runs.  XLA uses all cores; scipy one.  The machine may be shared: rates vary with its load
(printed), the scipy rate with them, so compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from btfbench.data.directions import get_sampling
from btfbench.data.synthetic.analytic import klobe_luminance as synthetic_luminance
from btfbench.data.synthetic.analytic import klobe_truth
from btfbench.fitting.driver import resolved_fit_options
from btfbench.fitting.solvers.lm import solve_batched
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.models.klobe import KLobe, bounds, fit_fields, initial_theta, lobe_jacobian, lobe_residual
import harness  # noqa: E402  (machine, versions, peak RSS, --json)


def make_fields(n_fields: int, lights: np.ndarray, seed: int) -> np.ndarray:
    """``[n_fields, L]`` float32 luminance fields (see the module docstring)."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n_fields / 9)))
    views = get_sampling("ubo2003").vectors[::9]  # 9 views: mirror directions at every ring
    lobes = klobe_truth(rng, max(side, 8), views, k=2)["lobes"].reshape(-1, 2, 4)[:n_fields].copy()
    one_lobe = rng.random(len(lobes)) < 0.3
    lobes[one_lobe, 1, :3] = 0.0
    y = synthetic_luminance(lobes[:, None], lights)[:, :, 0].T  # [N, L]
    y = y + rng.normal(0.0, 0.01, y.shape) * y.max(axis=1, keepdims=True)
    return np.clip(y, 0.0, None).astype(np.float32)


# --- scipy baseline: the same residual and analytic Jacobian in numpy float64 -----------------------------------


def _np_lobes(theta, lights):
    t = theta.reshape(-1, 4)
    p, q, g, n = t[:, 0], t[:, 1], t[:, 2], t[:, 3]
    inv_r = 1.0 / np.sqrt(1.0 + p * p + q * q)
    dot = (lights[:, 0:1] * p + lights[:, 1:2] * q + lights[:, 2:3]) * inv_r
    dot_c = np.maximum(dot, 1e-6)
    log_dot = np.log(dot_c)
    value = np.where(dot > 0, np.exp(np.clip(g + n * log_dot, -700, 80)), 0.0)
    return value, dot, dot_c, log_dot, p, q, n, inv_r


def np_residual(theta, y, lights):
    return _np_lobes(theta, lights)[0].sum(axis=1) - y


def np_jacobian(theta, y, lights):
    value, dot, dot_c, log_dot, p, q, n, inv_r = _np_lobes(theta, lights)
    d_dot = value * n / dot_c
    d_p = d_dot * (lights[:, 0:1] - dot * p * inv_r) * inv_r
    d_q = d_dot * (lights[:, 1:2] - dot * q * inv_r) * inv_r
    return np.stack([d_p, d_q, value, value * log_dot], axis=-1).reshape(len(lights), -1)


def scipy_loop(theta0, fields, lights):
    lights64 = lights.astype(np.float64)
    out, nfev = np.empty_like(theta0, dtype=np.float64), 0
    losses = np.empty(len(fields))
    for i in range(len(fields)):
        sol = scipy.optimize.least_squares(np_residual, theta0[i].astype(np.float64), jac=np_jacobian,
                                           method="lm", args=(fields[i].astype(np.float64), lights64))
        out[i], nfev = sol.x, nfev + sol.nfev
        losses[i] = np.mean(sol.fun ** 2)
    return out, losses, nfev / len(fields)


# --- jaxopt with every option at its default ---------------------------------------------------------------------


def jaxopt_defaults(theta0, fields, lights):
    """``jaxopt.LevenbergMarquardt(residual_fun)`` with its defaults, vmapped and jitted (unbounded)."""
    import jaxopt

    @jax.jit
    def run(theta0, fields):
        solver = jaxopt.LevenbergMarquardt(residual_fun=lobe_residual)
        sol = jax.vmap(lambda t, y: solver.run(t, y, lights))(theta0, fields)
        return sol.params, sol.state.iter_num

    return run


def _timed(fn):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t0


def lafortune_main(args) -> None:
    """Lafortune k = 2 (``btfbench.models.lafortune``, with the light's cosine) on the 81 x 81 samples of each
    texel of synthetic materials (``--materials``, ``--texels``^2 texels each, 1 % Gaussian noise of the texel
    maximum added with ``--seed``), four measurements in one run:

    * **scipy bounded**: ``scipy.optimize.least_squares(method="lm")`` per texel, float64, the same residual and
      analytic Jacobian written in numpy, from each of the texel's two best linear-least-squares starts
      (``Lafortune.initial_guesses``), the better result kept, over the first ``--scipy`` texels, with the
      model's bounds (``rho_s >= 0``, ``0 <= n <= exponent_bound``) by the MINUIT reparametrisation that the seam
      documents (:mod:`btfbench.fitting.solvers.bounds`; method="lm" has no bounds of its own), the Jacobian
      times ``dx/dz``.  This is the reference of the error ratio: the same problem, bounds included.
    * **scipy unbounded**: the same loop without the bounds (what this benchmark ran before the bounded row was
      added).  It is shown for its rate and its error: on corduroy it reaches a loss about 1 % lower by lobes with
      ``rho_s < 0``, which the model does not allow (the bounded optimum found by ``method="trf"`` with the bounds
      was as high as the bounded row's).  The speed ratio is against the *faster* of the two scipy loops, so
      the reparametrisation cannot make the baseline slower than it was.
    * **same starts**: btfbench's LM (``Lafortune._solve_starts``: batched backend, coarse-to-fine) from exactly
      those two starts, on every texel;
    * **btfbench fit**: what ``btfbench fit --model lafortune --lobes 2`` runs per chunk (``fit_chunk``: the
      starts, the nested 1-lobe start, the solve), on every texel, as one chunk on one thread;
    * **fit, N threads**: the same through the driver (``fit_btf``) with the texels cut into one tile per core
      (``chunk_texels = N / cores``), the tiles fitted side by side (``FitOptions.threads``), as a texture of
      several default 1024-texel tiles is fitted by ``btfbench fit``.

    Each rate is the faster of two warm runs; the compile time (first run minus warm run) is printed apart.
    Errors: mean squared residual per texel over the scipy subset, as a ratio to the bounded scipy loop's
    (``loss/scipy``, <= 1: equal or lower) and to the unbounded one's (``loss/unb``).
    """
    from btfbench.data import synthetic
    from btfbench.data.container import BTF
    from btfbench.fitting.driver import fit_btf, fit_threads
    from btfbench.models.lafortune import Lafortune, cosine_weights, direction_products, exponent_bound

    model = Lafortune(lobes=2)
    options = resolved_fit_options(model, FitOptions(lm=LMOptions(max_iter=args.max_iter)))
    print(f"lafortune k = 2, {args.texels}^2 texels x 81 x 81 samples per material; LM {options.lm.solver}; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'material':12s} {'measurement':16s} {'compile s':>9s} {'run s':>7s} {'texels/s':>9s} {'x scipy':>8s} "
          f"{'loss/scipy':>10s} {'loss/unb':>8s} {'mean loss':>10s}")
    rng = np.random.default_rng(args.seed)
    for material in args.materials.split(","):
        btf = synthetic.generate(material, texels=args.texels, seed=args.seed)
        lum = btf.luminance().reshape(btf.n_views, btf.n_lights, -1).astype(np.float64)
        lum = lum + rng.normal(0.0, 0.01, lum.shape) * lum.max(axis=(0, 1), keepdims=True)
        views, lights = btf.views, btf.lights
        n = lum.shape[-1]
        q = direction_products(views, lights)
        w = cosine_weights(len(views), lights)
        n_max = exponent_bound(lights)
        lum_m = lum.reshape(-1, n)
        x0, _ = model.initial_guesses(lum_m, q, w, n_max)  # [2, N, P]

        m = min(args.scipy, n)
        lower, upper = (b.astype(np.float64) for b in model.bounds(n_max))
        scipy_runs = {bounded: _scipy_lafortune(x0[:, :m], lum_m[:, :m], q, w, lower, upper, bounded)
                      for bounded in (True, False)}
        sp_loss, unb_loss = scipy_runs[True][0].mean(), scipy_runs[False][0].mean()
        sp_rate = max(m / run[1] for run in scipy_runs.values())
        for bounded in (True, False):
            loss, sp_time = scipy_runs[bounded]
            name = "scipy bounded" if bounded else "scipy unbounded"
            print(f"{material:12s} {name:16s} {0.0:9.1f} {sp_time:7.2f} {m / sp_time:9.1f} "
                  f"{m / sp_time / sp_rate:8.2f} {loss.mean() / sp_loss:10.4f} {loss.mean() / unb_loss:8.4f} "
                  f"{loss.mean():10.3e}")

        def same_starts():
            return model._solve_starts(x0, lum_m, q, w, n_max, options, btf.n_lights)[1]

        def pipeline():
            return model.fit_chunk(lum, views, lights, options)[1]["loss"]

        # The noisy luminance as a grey BTF (Y of R = G = B = lum is lum: the weights sum to 1) for the driver.
        grey = BTF(np.repeat(lum.reshape(btf.n_views, btf.n_lights, btf.height, btf.width, 1), 3, axis=-1)
                   .astype(np.float32), btf.view_sampling, btf.light_sampling, name=f"{material}-noisy")
        cores = fit_threads(FitOptions(), n)
        tiled = dataclasses.replace(options, chunk_texels=max(1, -(-n // cores)), threads=cores)

        def threaded():
            return fit_btf(model, grey, tiled).stats["loss"].reshape(-1)

        for name, fn in (("same starts", same_starts), ("btfbench fit", pipeline),
                         (f"fit, {cores} threads", threaded)):
            t0 = time.perf_counter()
            fn()
            first = time.perf_counter() - t0
            runs = []
            for _ in range(2):
                t0 = time.perf_counter()
                loss = np.asarray(fn(), np.float64)
                runs.append(time.perf_counter() - t0)
            run = min(runs)
            print(f"{material:12s} {name:16s} {first - run:9.1f} {run:7.2f} {n / run:9.1f} {n / run / sp_rate:8.2f} "
                  f"{loss[:m].mean() / sp_loss:10.4f} {loss[:m].mean() / unb_loss:8.4f} {loss.mean():10.3e}")
    print(f"load average after: {os.getloadavg()[0]:.1f}")


def _scipy_lafortune(x0, lum_m, q, w, lower, upper, bounded):
    """The scipy loop of :func:`lafortune_main` on ``lum_m [M, m]`` from the starts ``x0 [S, m, P]``: per texel the
    lowest mean squared residual ``[m]`` over its starts, and the seconds taken.  ``bounded``: in the MINUIT
    coordinates ``z`` of ``lower <= x <= upper`` (:func:`_np_to_x`)."""
    q64, w64 = q.astype(np.float64), w.astype(np.float64)
    t0 = time.perf_counter()
    losses = np.full(lum_m.shape[1], np.inf)
    for i in range(lum_m.shape[1]):
        y = lum_m[:, i]
        for start in x0[:, i].astype(np.float64):
            if bounded:
                sol = scipy.optimize.least_squares(
                    lambda z: _np_lafortune(_np_to_x(z, lower, upper)[0], q64, w64)[0] - y,
                    _np_to_z(np.clip(start, lower, upper), lower, upper),
                    jac=lambda z: _np_lafortune_jz(z, lower, upper, q64, w64), method="lm")
            else:
                sol = scipy.optimize.least_squares(lambda x: _np_lafortune(x, q64, w64)[0] - y, start,
                                                   jac=lambda x: _np_lafortune(x, q64, w64)[1], method="lm")
            losses[i] = min(losses[i], float(np.mean(sol.fun ** 2)))
    return losses, time.perf_counter() - t0


def _np_lafortune_jz(z, lower, upper, q, w):
    """Jacobian ``[M, P]`` of the bounded scipy residual with respect to the MINUIT coordinates ``z``."""
    x, dxdz = _np_to_x(z, lower, upper)
    return _np_lafortune(x, q, w)[1] * dxdz[None, :]


def _np_to_x(z, lower, upper):
    """``(x, dx/dz)`` of the MINUIT transforms in numpy (the formulas of ``btfbench.fitting.solvers.bounds``):
    two-sided ``lo + (hi - lo) (1 + sin z) / 2``, lower only ``lo - 1 + sqrt(z^2 + 1)``, else ``x = z``."""
    two, low = np.isfinite(lower) & np.isfinite(upper), np.isfinite(lower) & ~np.isfinite(upper)
    lo, half = np.where(np.isfinite(lower), lower, 0.0), 0.5 * np.where(two, upper - lower, 0.0)
    root = np.sqrt(z * z + 1.0)
    x = np.where(two, lo + half * (1.0 + np.sin(z)), np.where(low, lo - 1.0 + root, z))
    return x, np.where(two, half * np.cos(z), np.where(low, z / root, 1.0))


def _np_to_z(x, lower, upper):
    """Inverse of :func:`_np_to_x` for ``x`` inside the bounds."""
    two, low = np.isfinite(lower) & np.isfinite(upper), np.isfinite(lower) & ~np.isfinite(upper)
    lo, span = np.where(np.isfinite(lower), lower, 0.0), np.where(two, upper - lower, 1.0)
    z_two = np.arcsin(np.clip(2.0 * (x - lo) / span - 1.0, -1.0, 1.0))
    z_low = np.sqrt(np.maximum((x - lo + 1.0) ** 2 - 1.0, 0.0))
    return np.where(two, z_two, np.where(low, z_low, x))


def _np_lafortune(x, q, w):
    """Cosine-weighted Lafortune value ``[M]`` and Jacobian ``[M, 1 + 5k]`` in numpy float64 (scipy baseline)."""
    value = np.full(len(q), x[0])
    cols = [np.ones(len(q))]
    for i in range((len(x) - 1) // 5):
        rho_s, cx, cy, cz, n = x[1 + 5 * i: 6 + 5 * i]
        s = q @ np.array([cx, cy, cz])
        pos = s > 0
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            log_s = np.log(np.where(pos, s, 1.0))
            pn = np.where(pos, np.exp(np.minimum(n * log_s, 80.0)), 0.0)
            dpow = rho_s * np.where(pos, n * pn / np.where(pos, s, 1.0), 0.0)
        value = value + rho_s * pn
        cols += [pn, dpow * q[:, 0], dpow * q[:, 1], dpow * q[:, 2], rho_s * pn * log_s]
    return w * value, w[:, None] * np.stack(cols, axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="klobe", choices=("klobe", "lafortune"))
    ap.add_argument("--materials", default="lafortune,corduroy", help="lafortune only: synthetic materials")
    ap.add_argument("--texels", type=int, default=16, help="lafortune only: texels per side")
    ap.add_argument("--fields", type=int, default=8192, help="reflectance fields (texel x view) fitted")
    ap.add_argument("--scipy", type=int, default=400, help="fields fitted by the scipy loop (a prefix)")
    ap.add_argument("--backends", default="batched,jaxopt,optimistix")
    ap.add_argument("--no-pipeline", action="store_true", help="skip the fit_fields measurement")
    ap.add_argument("--max-iter", type=int, default=50)
    ap.add_argument("--lobes", type=int, default=2, choices=(1, 2, 3, 4),
                    help="lobes fitted (the data stay the 1-2 lobe fields; the target is stated for k = 2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per LM measurement (the fastest is shown)")
    args = ap.parse_args()
    if args.model == "lafortune":
        if "--scipy" not in os.sys.argv:
            args.scipy = 24
        return lafortune_main(args)

    lights = get_sampling("ubo2003").vectors.astype(np.float32)
    fields = make_fields(args.fields, lights, args.seed)
    n = len(fields)
    normalised = fields / np.maximum(fields.max(axis=1, keepdims=True), 1e-10)
    k = args.lobes
    theta0 = np.asarray(initial_theta(normalised, lights, k))
    lower, upper = bounds(k)
    print(f"{n} fields x {len(lights)} lights, k = {k}; devices {jax.devices()}; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    rows = []  # (what, backend, compile s, run s, fits/s, median rmse, mean iterations)

    def rmse(loss):
        return float(np.median(np.sqrt(np.asarray(loss))))

    t0 = time.perf_counter()
    m = min(args.scipy, n)
    _, sp_loss, sp_nfev = scipy_loop(theta0[:m], normalised[:m], lights)
    sp_time = time.perf_counter() - t0
    sp_rate = m / sp_time
    rows.append(("single solve", f"scipy lm loop ({m})", 0.0, sp_time, sp_rate, rmse(sp_loss), sp_nfev))

    def klobe_lm(**kw) -> LMOptions:
        """LM settings as ``btfbench fit`` resolves them for klobe (the seam takes resolved options only)."""
        return resolved_fit_options(KLobe(k), FitOptions(lm=LMOptions(max_iter=args.max_iter, **kw))).lm

    settings = [(backend, klobe_lm(solver=backend)) for backend in args.backends.split(",")]
    # The batched backend once more at the generic tight settings (tol 1e-6, damping 1e-3), for the cost of them.
    settings.append(("batched tol 1e-6", LMOptions(solver="batched", max_iter=args.max_iter).resolved()))
    for name, options in settings:

        def solve(options=options):
            return solve_batched(lobe_residual, theta0, normalised, options, jacobian_fn=lobe_jacobian,
                                 lower=lower, upper=upper, shared=lights, broadcasting=True)

        _, first = _timed(solve)
        runs = [_timed(solve) for _ in range(args.repeat)]
        result, run = min(runs, key=lambda r: r[1])
        rows.append(("single solve", name, first - run, run, n / run, rmse(result.loss),
                     float(np.mean(result.iterations))))

    run_defaults = jaxopt_defaults(theta0, normalised, lights)
    _, first = _timed(lambda: run_defaults(theta0, normalised))
    (params, iters), run = _timed(lambda: run_defaults(theta0, normalised))
    loss = jnp.mean(jax.vmap(lambda t, y: lobe_residual(t, y, lights))(params, normalised) ** 2, axis=-1)
    finite = np.isfinite(np.asarray(loss))
    rows.append(("single solve", f"jaxopt defaults ({np.sum(~finite)} non-finite)", first - run, run, n / run,
                 rmse(np.asarray(loss)[finite]), float(np.mean(iters))))

    if not args.no_pipeline:
        for backend in args.backends.split(","):
            options = klobe_lm(solver=backend)
            _, first = _timed(lambda: fit_fields(fields, lights, k, options))
            (_, stats), run = min((_timed(lambda: fit_fields(fields, lights, k, options))
                                   for _ in range(args.repeat)), key=lambda r: r[1])
            scale = np.maximum(fields.max(axis=1), 1e-10)
            rows.append(("pipeline", backend, first - run, run, n / run, rmse(stats["loss"] / scale ** 2),
                         float(np.mean(stats["iterations"]))))

    print(f"{'measurement':13s} {'backend':32s} {'compile s':>9s} {'run s':>8s} {'fits/s':>9s} "
          f"{'x scipy':>8s} {'med rmse':>9s} {'iters':>6s}")
    for what, backend, compile_s, run_s, rate, err, iters in rows:
        print(f"{what:13s} {backend:32s} {compile_s:9.1f} {run_s:8.2f} {rate:9.0f} {rate / sp_rate:8.1f} "
              f"{err:9.5f} {iters:6.1f}")
    print("rmse on fields normalised to max 1; scipy 'iters' = mean residual evaluations (nfev).")
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    harness.run(main, "bench_fit")
