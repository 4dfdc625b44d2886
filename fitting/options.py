"""Fitting options, set explicitly (never rely on a solver's defaults: jaxopt's LM default is CG).

``LMOptions`` configure the one Levenberg-Marquardt seam (:mod:`fitting.lm`); ``FitOptions`` configure the
streaming driver (:mod:`fitting.driver`) that feeds chunks of texels to a model's ``fit_chunk``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

__all__ = ["LMOptions", "FitOptions"]


@dataclass(frozen=True)
class LMOptions:
    """Levenberg-Marquardt settings.

    solver: ``"auto"`` (default: the model's preferred backend -- ``"batched"`` for ``klobe``, where it is
        1.5-2.7x faster warm than jaxopt at k = 2..4 with the same losses (benchmarks/bench_fit.py), and
        ``"jaxopt"`` for every other model, e.g. ``lafortune``), ``"jaxopt"`` (jaxopt.LevenbergMarquardt, the
        reference the tests compare against),
        ``"batched"`` (the hand-written LM over the whole batch with active-set compaction: 1.5-3x faster on
        klobe, see benchmarks/bench_fit.py, but slower to converge than jaxopt on the ill-conditioned
        Lafortune fits, hence not what ``lafortune`` resolves ``"auto"`` to) or ``"optimistix"``
        (comparison); see :mod:`fitting.lm`.
    jacobian: ``"analytic"`` (the model's closed-form Jacobian) or ``"forward"`` (jax forward mode).
    linear_solver: solver of the damped normal equations (``"cholesky"``; jaxopt also offers ``"cg"``, ``"lu"``).
    max_iter, tol: iteration cap and convergence tolerance (xtol/gtol in the backend's sense; the batched
        backend also stops on a relative cost decrease <= tol, MINPACK's ftol).
    damping: initial LM damping relative to ``max(diag(J^T J))``.
    compact_every: ``"batched"`` only: gather the problems not yet converged into a smaller batch every this
        many iterations (0: never; one while loop over the whole batch; also what happens when
        ``solve_batched`` is called inside a caller's ``jit``).
    """

    solver: str = "auto"
    jacobian: str = "analytic"
    linear_solver: str = "cholesky"
    max_iter: int = 50
    tol: float = 1e-6
    damping: float = 1e-3
    compact_every: int = 8

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class FitOptions:
    """Driver settings.

    chunk_texels: texels fitted per chunk (bounds peak memory when streaming a large BTF).
    light_mask: optional tuple of bools ``[L]``: fit only on lights marked True (held-out evaluation).
    seed: seed for anything random in initialisation.
    """

    lm: LMOptions = field(default_factory=LMOptions)
    chunk_texels: int = 4096
    light_mask: tuple[bool, ...] | None = None
    seed: int = 0
    progress: bool = False

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("progress")
        return d
