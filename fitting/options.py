"""Fitting options, set explicitly (never rely on a solver's defaults: jaxopt's LM default is CG).

``LMOptions`` are the user-facing Levenberg-Marquardt settings (config files, ``btfbench fit`` flags, fit records),
one flat record for every backend; once resolved, :func:`btfbench.fitting.solvers.problem.solver_for` turns them into
the solver object of their backend, which holds only the fields that apply to it (the models do so at the start of a
fit).  ``FitOptions`` configure the streaming driver (:mod:`btfbench.fitting.driver`) that feeds chunks
of texels to a model's ``fit_chunk``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

__all__ = ["LMOptions", "FitOptions", "GENERIC_LM", "INDEPENDENT_CHUNK_TEXELS", "STREAM_CHUNK_TEXELS",
           "MAX_FIT_THREADS"]

#: What ``"auto"`` / ``None`` fields of :class:`LMOptions` mean for a model without its own preference
#: (``btfbench.models.base.Model.lm_defaults``): the reference backend and tight tolerances.
GENERIC_LM = {"solver": "jaxopt", "tol": 1e-6, "damping": 1e-3, "scaling": "identity", "refill": "device"}


@dataclass(frozen=True)
class LMOptions:
    """Levenberg-Marquardt settings.

    ``"auto"`` / ``None`` fields mean the model's preference (``btfbench.models.base.Model.lm_defaults``), else
    :data:`GENERIC_LM`.  They are resolved once, by :func:`btfbench.fitting.driver.resolved_fit_options` (which
    calls :meth:`resolved`; the fit record stores the resolved values);
    :func:`btfbench.fitting.solvers.problem.solver_for` refuses unresolved options with ``ValueError``.

    solver: ``"auto"`` (default: the model's preferred backend, ``Model.lm_defaults`` -- ``"batched"`` for
        ``klobe`` and ``lafortune``, :data:`GENERIC_LM`'s ``"jaxopt"`` for the others), ``"jaxopt"``
        (jaxopt.LevenbergMarquardt, the reference the tests compare against;
        :mod:`btfbench.fitting.solvers.jaxopt_lm`), ``"batched"`` (the hand-written batch-last LM with refilled
        lanes, :mod:`btfbench.fitting.solvers.batched_lm` and :mod:`btfbench.fitting.solvers.lanes`: on klobe
        k = 2 several times faster than vmapped jaxopt at the same loss, see benchmarks/bench_fit.py; with
        Marquardt's scaling and the MINUIT bound transform it also fits Lafortune at scipy's loss or lower) or
        ``"optimistix"`` (comparison, :mod:`btfbench.fitting.solvers.optimistix_lm`); see
        :mod:`btfbench.fitting.solvers.lm`.
    jacobian: ``"analytic"`` (the model's closed-form Jacobian) or ``"forward"`` (jax forward mode).
    linear_solver: solver of the damped normal equations (``"cholesky"``; jaxopt also offers ``"cg"``, ``"lu"``).
    max_iter, tol: iteration cap and convergence tolerance (xtol/gtol in the backend's sense; the batched
        backend also stops on a relative cost decrease <= tol, MINPACK's ftol).  ``tol=None``: the model's
        (klobe 1e-4, others 1e-6).
    damping: initial LM damping relative to ``max(diag(J^T J))`` (``None``: the model's; klobe 1e-4, others
        1e-3).
    scaling: the damping term of the batched backend: ``"identity"`` (``mu I``, as jaxopt and optimistix),
        ``"marquardt"`` (``mu diag(J^T J)``, as MINPACK / scipy's ``method="lm"``: invariant to the units of the
        parameters) or ``"auto"`` (the model's: ``"marquardt"`` for ``lafortune``, else ``"identity"``).  The
        jaxopt and optimistix backends always damp with ``mu I``.
    compact_every: ``"batched"`` only: every this many iterations, finished problems leave their lanes and
        waiting ones take them (with ``refill="host"``; with ``"device"`` any value > 0 refills after every
        iteration).  0: never; one while loop over the whole batch (also what happens when the solve is called
        inside a caller's ``jit``).
    lanes: ``"batched"`` with ``compact_every > 0`` only: problems iterated side by side (the compiled batch
        width).  256: the lanes' Jacobians ``[81, P, lanes]`` stay in the caches, which made warm klobe fits
        faster than wider lanes (and their cold compiles shorter) at the same mean losses to 1e-4 relative.
        Lafortune caps its own lanes lower (``btfbench.models.lafortune.LANES``).
    narrow_tail: ``"batched"`` with ``compact_every > 0`` only: once no problem waits, the last ones run in a
        quarter of the lanes (a second compiled width; :func:`btfbench.fitting.solvers.lanes._bucket`).  False:
        the tail stays at ``lanes``, one compiled width (klobe's small chunks, where the second compile costs
        more than the narrow tail saves: :data:`btfbench.models.klobe.ONE_WIDTH_FIELDS`).
    refill: ``"batched"`` with ``compact_every > 0`` only: where finished problems leave their lanes.
        ``"host"``: rounds of ``compact_every`` iterations, between which the host refills the lanes (one compiled
        round per lane width, whatever the batch size); ``"device"``: after every iteration, inside one compiled
        loop per batch size, which holds the waiting problems (no idle iterations, no round trips; the narrow tail
        on the host as before); ``"auto"``: the model's preference, else :data:`GENERIC_LM`'s ``"device"``
        (faster on klobe and Lafortune: :mod:`btfbench.fitting.solvers.lanes`).
    """

    solver: str = "auto"
    jacobian: str = "analytic"
    linear_solver: str = "cholesky"
    max_iter: int = 50
    tol: float | None = None
    damping: float | None = None
    scaling: str = "auto"
    compact_every: int = 4
    lanes: int = 256
    narrow_tail: bool = True
    refill: str = "auto"

    def resolved(self, solver: str | None = None, tol: float | None = None,
                 damping: float | None = None, scaling: str | None = None,
                 refill: str | None = None) -> "LMOptions":
        """These options with ``"auto"`` / ``None`` fields replaced by the given preferences, then by
        :data:`GENERIC_LM`; explicit fields are kept."""
        prefer = {"solver": solver, "tol": tol, "damping": damping, "scaling": scaling, "refill": refill}
        changes = {}
        for name, generic in GENERIC_LM.items():
            current = getattr(self, name)
            if current is None or current == "auto":
                choice = prefer[name] if prefer[name] not in (None, "auto") else generic
                changes[name] = choice
        return dataclasses.replace(self, **changes) if changes else self

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


#: Default chunk (= tile) of the independent-texel models (klobe, ptm, lafortune): small enough that a 64^2 texture
#: is 4 tiles for the fit threads to share (``FitOptions.threads``), large enough that every klobe chunk fills
#: its LM lanes (1024 texels x 81 views = 82,944 fields, 10 batches of 8192).
INDEPENDENT_CHUNK_TEXELS = 1024
#: Default chunk of the models that stream the BTF themselves (pca, raw, neural; neural trains a texture of one
#: chunk in memory, so a smaller chunk changes its training).
STREAM_CHUNK_TEXELS = 4096
#: Most fit threads ``FitOptions.threads = 0`` picks (each holds a tile and its LM state).
MAX_FIT_THREADS = 8


@dataclass(frozen=True)
class FitOptions:
    """Driver settings.

    chunk_texels: texels fitted per chunk (bounds peak memory when streaming a large BTF).  None: the model's
    choice, filled in once by :func:`btfbench.fitting.driver.resolved_fit_options` (and stored resolved in the
    record): :data:`INDEPENDENT_CHUNK_TEXELS` for models whose texels are fitted independently (their chunks
    are the tiles the fit threads and a Dask cluster share out), :data:`STREAM_CHUNK_TEXELS` for models that
    stream the BTF themselves (pca, raw, neural).
    light_mask: optional tuple of bools ``[L]``: fit only on lights marked True (held-out evaluation).
    seed: seed for anything random in initialisation.
    threads: tiles fitted at once in this process (independent-texel models only), each in its own thread;
    0: one per available CPU core (``os.sched_getaffinity``), at most :data:`MAX_FIT_THREADS` and at most the
    number of tiles.  Never changes a result (every tile is fitted by the same code on the same chunks), so it
    is not part of :meth:`to_json` or of any cache key; the record stores the count used (``fit_threads``).
    """

    lm: LMOptions = field(default_factory=LMOptions)
    chunk_texels: int | None = None
    light_mask: tuple[bool, ...] | None = None
    seed: int = 0
    progress: bool = False
    threads: int = 0

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("progress")
        d.pop("threads")
        return d
