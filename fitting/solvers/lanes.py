"""The ``"batched"`` LM backend's entry (:func:`solve`) and its refilled-lanes scheduler.

:func:`solve` runs a :class:`btfbench.fitting.solvers.problem.BatchedLM`: inside a caller's ``jit``, or with
``compact_every=0``, as one while loop over the whole batch (``batched_lm.solve_loop``); otherwise (concrete inputs,
``compact_every > 0``) the batched LM (:mod:`btfbench.fitting.solvers.batched_lm`) runs in a fixed number of
*lanes* (``BatchedLM.lanes``) that are refilled every ``BatchedLM.compact_every`` iterations: finished problems
leave, waiting ones enter
(:func:`_solve_lm_compacted`), so the iterations computed are close to the iterations the problems need,
whatever their spread (vmapped jaxopt's while loop runs every problem until the slowest one stops).

Two schedules (``BatchedLM.refill``):

* ``"host"`` (:func:`_solve_lm_compacted`): rounds of ``compact_every`` iterations, the lanes refilled by the host
  between them (below);
* ``"device"`` (:func:`_solve_lm_device`, the default): the lanes are refilled after every iteration inside one
  compiled while loop that holds all ``B`` problems (:func:`_device_lanes`): a finished lane writes its result
  and takes the next waiting problem in the same program, so no lane idles until a round ends and nothing runs
  between rounds; once no problem waits and at most a quarter of the lanes run, the host runs the rest at that
  width (one :func:`_lm_lanes` call).  The loop is compiled per batch size (klobe pads its batches to powers of
  two, and each parameter count comes with one batch size in a fit), and a smaller batch runs a loop compiled
  for up to 4x its size, padded (:data:`SHARE_BATCH_FACTOR`).  Against the host schedule it saves the idle lane
  iterations at the end of each round and the gathers, scatters and host refills between the rounds, at the same
  mean iterations and mean losses within float round-off.

Compiled shapes of the host's rounds: the LM state of all ``B`` problems is stored batch first between rounds;
each round gathers its lanes' rows of state, data and bounds (:func:`_gather`), runs the LM iterations on them
(:func:`_lm_lanes`) and writes the rows back in place (:func:`_scatter`).  Only the two small jits are compiled
per ``B``; the expensive one, the iterations, is compiled per lane width, parameter count and data shape of one
problem, so a fit of another texel count (another ``B``) reuses it.  The tail runs at two widths at most
(:func:`_bucket`).  The problems start *fresh* (``batched_lm.fresh_state_host``, on the host): a problem's first
iteration in the lanes evaluates the normal equations at its start (``batched_lm._lm_iterate``), so no
initialisation that evaluates the model is compiled per ``B``; the preparation and the finalisation
(:func:`_finish`) run in numpy.  The price is a little run time: the gathers and scatters run apart from the
iterations, a problem's first round spends one of its iterations on the start, and the tail runs wider.

Each problem's result depends on the batch width and the fusion it was computed in, in the last bits (XLA's code
rounds differently from one width to another).  ``x(z)`` of the MINUIT transform stays a jit of its own
(:func:`_to_x_jit`).  At the same widths the rounds give bit for bit the result of rounds that gather and
scatter inside their own jit (tests/fitting/test_lanes.py).  The two-width tail changes results in the last bits
(:data:`SHRINK`).
"""

from __future__ import annotations

import dataclasses
import threading

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.fitting.codegen import fast_compile_jit
from btfbench.fitting.solvers.batched_lm import _lm_iterate, _lm_step, _to_batch_last, fresh_state_host, solve_loop
from btfbench.fitting.solvers.bounds import _to_x, _to_z
from btfbench.fitting.solvers.lm import LMResult, _finalise, finish, prepare, solve_in_jit
from btfbench.fitting.solvers.problem import BatchedLM, LeastSquares
from btfbench.fitting.transfer import pad_rows, to_device

__all__ = ["solve"]

def solve(problem: LeastSquares, solver: BatchedLM, x0) -> LMResult:
    """Solve ``problem`` from ``x0 [B, P]`` with the batched LM (what
    :func:`btfbench.fitting.solvers.problem.least_squares` runs for a ``BatchedLM``): the shared preparation and
    finalisation of :mod:`btfbench.fitting.solvers.lm` around the refilled lanes (concrete inputs,
    ``compact_every > 0``; ``refill`` picks :func:`_solve_lm_device` or :func:`_solve_lm_compacted`) or one jitted
    while loop (``batched_lm.solve_loop``: inside a caller's ``jit``, or ``compact_every=0``).
    ``solver.bounds = "transform"``: LM in the MINUIT coordinates; ``problem.residual_rows``: the loops sum only
    the residual chunks up to the last real row."""
    p = prepare(problem, solver, x0)
    transform = solver.bounds == "transform"
    row_chunks = None if p.rows is None else jnp.asarray(-(-p.rows // p.layout), jnp.int32)
    if solver.compact_every > 0 and not p.traced():
        schedule = _solve_lm_device if solver.refill == "device" else _solve_lm_compacted
        result = schedule(p.residual, p.jacobian, p.layout, solver, p.x0, p.data, p.shared, p.lower, p.upper,
                          transform, row_chunks)
    else:
        # Concrete inputs: compiled like the lanes (the same fits up to their schedules); a caller's jit takes no
        # compiler options.
        result = solve_in_jit(solve_loop, p, solver, transform, row_chunks, fast=not p.traced())
    return finish(p, result)


#: Fewest lanes run side by side (a smaller ``BatchedLM.lanes`` is raised to it).
MIN_LANES = 16
#: Once no problem waits and at most ``1 / SHRINK`` of the lanes are busy, the tail runs at that narrower width, if
#: it has at least :data:`TAIL_MIN_LANES` lanes (:func:`_bucket`): klobe's 256 lanes at 256 and 64, Lafortune's 64
#: at 64 only, two compiled widths at most (fewer compiled rounds than a tail shrinking further, whose narrow
#: widths run few, cheap rounds).  Widths change results in the last bits (module docstring).
SHRINK = 4
TAIL_MIN_LANES = 64


def _static_options(solver):
    """``(solver without tol, max_iter and compact_every, (tol, max_iter, compact_every) as arrays)``: the jits
    below take the three as traced values, so fits that differ only in them (Lafortune's coarse and full stages,
    its small and large calls) share their programs.  The tolerance is the float32 the state is compared in
    either way.  ``narrow_tail`` and ``refill`` choose the schedule (:func:`_refill`, :func:`_solve_lm_device`),
    not the iterations, so they are dropped too (a width the device loop stops at is its own static argument)."""
    static = dataclasses.replace(solver, tol=0.0, max_iter=0, compact_every=1, narrow_tail=True, refill="host")
    return static, (jnp.asarray(solver.tol, jnp.float32), jnp.asarray(solver.max_iter, jnp.int32),
                    jnp.asarray(solver.compact_every, jnp.int32))


@fast_compile_jit(static_argnums=(0, 1, 2, 3, 4), donate_argnums=(5,))
def _lm_lanes(residual_fn, jacobian_fn, broadcasting, solver, transform, state, data, shared, lower, upper,
              row_chunks=None, limits=None):
    """One round of :func:`_solve_lm_compacted`: ``solver.compact_every`` LM iterations on the ``W`` lanes'
    ``state``, batch first in and out (data leaves ``[W, ...]``, bounds ``[W, P]``), iterated batch last.
    ``transform``: bounds by reparametrisation (``state.x`` holds ``z``), as in ``_lm_iterate``; ``row_chunks``: the
    residual chunks summed (``batched_lm._normal_equations``); ``limits``: ``(tol, max_iter, compact_every)``
    traced (:func:`_static_options`).  Compiled with :func:`btfbench.fitting.codegen.fast_compile_jit`'s options
    (about half the compile time at the same run time)."""
    tol, max_iter, n_iter = (None, None, solver.compact_every) if limits is None else limits
    state = _lm_iterate(residual_fn, jacobian_fn, broadcasting, solver, _to_batch_last(state),
                        n_iter, _to_batch_last(data), shared, lower.T, upper.T, transform, row_chunks,
                        tol=tol, max_iter=max_iter)
    return _to_batch_first(state)


def _to_batch_first(tree):
    return jax.tree.map(lambda a: jnp.moveaxis(a, -1, 0), tree)


def _finish(n_res, x0, x, iters, converged, lower, upper, cost, cost0) -> LMResult:
    """:func:`btfbench.fitting.solvers.lm._finalise` of the final batch-first state, on the host (numpy: a jit would
    be compiled per batch size): ``cost`` / ``cost0`` = 0.5 sum r^2 at the end / at ``x0``, ``n_res`` residuals
    each."""
    scale = np.float32(2.0 / n_res)  # cost = 0.5 sum r^2 -> mean r^2
    result = _finalise(None, x0, x, iters, converged, None, None, lower, upper, cost * scale, cost0 * scale, xp=np)
    return LMResult(*(to_device(a) for a in result))


@jax.jit
def _to_x_jit(z, lower, upper):
    """``x(z)`` of the MINUIT transform, in a jit of its own: fused into a jitted finalisation, XLA's code for it
    rounded differently in the last bits."""
    return _to_x(z, lower, upper)[0]


def _bucket(count, full, narrow_tail=True):
    """Lane count for the tail of ``count`` remaining problems in ``full`` lanes: ``full / SHRINK`` when they fit
    and that is at least :data:`TAIL_MIN_LANES`, else ``full``; two compiled widths at most (one without
    ``narrow_tail``: always ``full``)."""
    narrow = full // SHRINK
    return narrow if narrow_tail and count <= narrow and narrow >= TAIL_MIN_LANES else full


@fast_compile_jit
def _gather(full, data, lower, upper, index):
    """The rows ``index [W]`` of the batch-first state ``full``, ``data``, ``lower`` and ``upper`` of all
    problems: ``(state, data, lower, upper)`` of the lanes (a small jit, compiled per ``B`` and ``W``; on the host
    instead, in numpy, the rounds of a warm klobe or Lafortune fit took 1.2-1.4x as long)."""
    return jax.tree.map(lambda a: a[index], (full, data, lower, upper))


@fast_compile_jit(donate_argnums=(0,))
def _scatter(full, index, part):
    """``full`` with the lanes ``part`` written back into its rows ``index`` (in place: ``full`` is donated; a
    repeated index is written with the same values twice)."""
    return jax.tree.map(lambda f, lane: f.at[index].set(lane), full, part)


def _refill(done, width, run_round, narrow_tail=True):
    """Run every problem not ``done [B]`` (bool, host) through rounds of ``width`` lanes, refilled as they
    finish: ``run_round(index [W])`` runs one round of the problems ``index`` and returns their ``done [W]``.

    Spare lanes hold a finished problem (frozen: rerunning it changes nothing); until one exists, a copy of a
    running one (the same computation, written back twice).  Once no problem waits, the lanes shrink
    (:func:`_bucket`; not without ``narrow_tail``)."""
    full_width = width
    waiting = np.flatnonzero(~done)
    finished = int(np.flatnonzero(done)[0]) if done.any() else None
    running = np.empty(0, np.int64)
    pos = 0
    while True:
        new = waiting[pos:pos + width - running.size]
        pos += new.size
        current = np.concatenate([running, new])
        if current.size == 0:
            return
        if pos >= waiting.size:
            width = _bucket(current.size, full_width, narrow_tail)
        spare = current[-1] if finished is None else finished
        lane_done = np.asarray(run_round(np.concatenate([current, np.full(width - current.size, spare)])))
        lane_done = lane_done[:current.size]
        if finished is None and lane_done.any():
            finished = int(current[np.argmax(lane_done)])
        running = current[~lane_done]


def _solve_lm_compacted(residual_fn, jacobian_fn, broadcasting, solver, x0, data, shared, lower,
                        upper, transform=False, row_chunks=None) -> LMResult:
    """The batched LM over a fixed number of lanes, refilled as problems finish (concrete inputs only).

    All ``B`` problems start fresh (evaluated at ``x0`` in their first lane iteration); ``min(B, solver.lanes)``
    of them run in the lanes for ``solver.compact_every`` iterations at a time, after which every finished lane
    is written back and refilled with the next waiting problem (:func:`_refill`).  So the iterations computed are
    the iterations the problems need (plus at most ``compact_every - 1`` idle ones per problem), whatever their
    spread, with one compiled lane shape; once no problem waits, the lanes shrink (:func:`_bucket`) as the last
    ones finish.  Each problem carries its own LM state and iteration count across rounds, so the result is the
    one of a single while loop over the batch.  ``transform``: bounds by reparametrisation instead of projection
    (``batched_lm._lm_iterate``); ``row_chunks``: the residual chunks summed (``batched_lm._normal_equations``).
    """
    static_options, limits = _static_options(solver)
    statics = (residual_fn, jacobian_fn, broadcasting, static_options, transform)
    n_res = _residual_count(residual_fn, x0, data, shared)
    # Every problem starts fresh, its state built on the host: its first lane iteration evaluates it at x0.
    lower_h, upper_h = np.asarray(lower), np.asarray(upper)
    x0 = np.clip(np.asarray(x0), lower_h, upper_h)
    state = {"full": jax.tree.map(to_device, fresh_state_host(x0))}

    def run_round(index):
        index = to_device(index)
        lane_state, lane_data, lane_lower, lane_upper = _gather(state["full"], data, lower, upper, index)
        lanes = _lm_lanes(*statics, lane_state, lane_data, shared, lane_lower, lane_upper, row_chunks, limits)
        state["full"] = _scatter(state["full"], index, lanes)
        return lanes.done

    _refill(np.zeros(x0.shape[0], bool), min(x0.shape[0], max(int(solver.lanes), MIN_LANES)), run_round,
            bool(solver.narrow_tail))
    full = jax.tree.map(np.asarray, state["full"])
    x = np.asarray(_to_x_jit(full.x, lower, upper)) if transform else full.x
    return _finish(n_res, x0, x, full.iters, full.converged, lower_h, upper_h, full.cost, full.cost0)


def _residual_count(residual_fn, x0, data, shared) -> int:
    """Residuals per problem, from the shapes of the first problem (traced, not run), remembered per residual
    function, shapes and dtypes (:data:`_RESIDUAL_COUNTS`), so that it is not traced in every solve.  A leaf that
    cannot be hashed is traced every time."""

    key = _shapes_key(residual_fn, (x0, data), shared)
    try:
        return _RESIDUAL_COUNTS[key]
    except TypeError:  # unhashable
        key = None
    except KeyError:
        pass
    count = jax.eval_shape(lambda: residual_fn(x0[0], jax.tree.map(lambda a: a[0], data), shared)).shape[0]
    if key is not None:
        if len(_RESIDUAL_COUNTS) >= 256:
            _RESIDUAL_COUNTS.clear()
        _RESIDUAL_COUNTS[key] = count
    return count


#: ``(residual_fn, treedef, leaves) -> residuals per problem`` of :func:`_residual_count` (at most 256).
_RESIDUAL_COUNTS: dict = {}


def _shapes_key(head, per_problem, whole) -> tuple:
    """``(head, treedef, leaves)``: a key of the shapes and dtypes of ``per_problem`` (pytree of batch-first
    arrays, the batch axis left out) and ``whole`` (pytree, whole shapes); leaves that are not arrays enter as
    themselves, so the key may be unhashable."""

    def struct(a, drop):
        return (np.shape(a)[drop:], str(a.dtype)) if hasattr(a, "dtype") else a

    leaves, treedef = jax.tree.flatten((jax.tree.map(lambda a: struct(a, 1), per_problem),
                                        jax.tree.map(lambda a: struct(a, 0), whole)))
    return head, treedef, tuple(leaves)


def _fresh_lanes(x0, index):
    """Batch-last state of the problems ``index [W]`` not evaluated yet, started at ``x0 [B, P]``
    (``batched_lm.fresh_state_host`` built inside the jit)."""
    return _to_batch_last(fresh_state_host(x0[index], xp=jnp))


@fast_compile_jit(static_argnums=(0, 1, 2, 3, 4, 5, 6))
def _device_lanes(residual_fn, jacobian_fn, broadcasting, solver, transform, width, stop_active, x0, data, shared,
                  lower, upper, row_chunks, limits, n_problems):
    """The LM over ``width`` lanes refilled after every iteration, in one while loop (:func:`_solve_lm_device`).

    All batch first: ``x0 [B, P]`` (inside the bounds), data leaves ``[B, ...]``, bounds ``[B, P]``.  The lanes
    start on problems ``0 .. width - 1``; after each iteration (``batched_lm._lm_step``) every lane whose problem is
    done writes its result into the outputs and takes the next waiting problem, fresh (its next iteration
    evaluates it at its start).  A lane with no problem left holds the id ``B`` (frozen; its writes are dropped).
    The loop ends once no problem waits and at most ``stop_active`` lanes still run.  ``n_problems`` (int32
    scalar, traced): only problems ``0 .. n_problems - 1`` are solved, the rows after them being padding that
    never enters a lane (:data:`SHARE_BATCH_FACTOR`), so one compiled loop serves every problem count up to ``B``.

    Returns ``(lanes, ids [width], (x, iters, converged, cost, cost0))``: the lanes' batch-last state and problem
    ids at the end, and per problem ``[B, ...]`` the results of every problem that finished (``x`` holds ``z``
    with ``transform``); the problems still running are those lanes with ``ids < n_problems`` not done."""
    tol, max_iter, _ = limits
    n_rows = x0.shape[0]  # out of range: a lane without a problem, a dropped write
    n_batch = jnp.asarray(n_problems, jnp.int32)

    def rows(tree, index):
        return _to_batch_last(jax.tree.map(lambda a: a[index], tree))

    ids = jnp.arange(width, dtype=jnp.int32)
    lanes = _fresh_lanes(x0, ids)
    out = (jnp.zeros_like(x0), jnp.zeros((n_rows,), jnp.int32), jnp.zeros((n_rows,), bool),
           jnp.zeros((n_rows,), x0.dtype), jnp.zeros((n_rows,), x0.dtype))

    def cond(carry):
        lanes, ids, waiting, _, _, _, _ = carry
        running = jnp.sum((~lanes.done & (ids < n_batch)).astype(jnp.int32))
        return (waiting < n_batch) | (running > stop_active)

    def body(carry):
        lanes, ids, waiting, out, lane_data, lane_lower, lane_upper = carry
        if transform:  # a fresh problem holds its start x0; the iterations run in its z
            lanes = lanes._replace(x=jnp.where(lanes.fresh, _to_z(lanes.x, lane_lower, lane_upper), lanes.x))
        lanes = _lm_step(residual_fn, jacobian_fn, broadcasting, solver, lanes, lane_data, shared, lane_lower,
                         lane_upper, transform, row_chunks, tol, max_iter)
        finished = lanes.done & (ids < n_batch)
        written = jnp.where(finished, ids, n_rows)  # out of range: dropped
        out = tuple(o.at[written].set(v, mode="drop") for o, v in
                    zip(out, (lanes.x.T, lanes.iters, lanes.converged, lanes.cost, lanes.cost0)))
        count = finished.astype(jnp.int32)
        new_id = waiting + jnp.cumsum(count) - 1
        refilled = finished & (new_id < n_batch)
        ids = jnp.where(finished, jnp.where(refilled, new_id, n_rows), ids)
        waiting = jnp.minimum(waiting + jnp.sum(count), n_batch)
        index = jnp.clip(new_id, 0, n_batch - 1)

        def merge(old, new):
            return jnp.where(refilled, new, old)

        lanes = jax.tree.map(merge, lanes, _fresh_lanes(x0, index))
        lane_data = jax.tree.map(merge, lane_data, rows(data, index))
        return (lanes, ids, waiting, out, lane_data, merge(lane_lower, lower[index].T),
                merge(lane_upper, upper[index].T))

    carry = (lanes, ids, jnp.asarray(width, jnp.int32), out, rows(data, ids), lower[ids].T, upper[ids].T)
    lanes, ids, _, out, _, _, _ = jax.lax.while_loop(cond, body, carry)
    return lanes, ids, out


def _solve_lm_device(residual_fn, jacobian_fn, broadcasting, solver, x0, data, shared, lower, upper,
                     transform=False, row_chunks=None) -> LMResult:
    """The batched LM over ``solver.lanes`` lanes refilled on the device after every iteration
    (``BatchedLM.refill = "device"``; concrete inputs only).

    Against :func:`_solve_lm_compacted` (rounds of ``compact_every`` iterations, refilled by the host): no lane sits
    idle until a round ends, and no round trip to the host, gather or scatter runs between rounds; the price is that
    the loop, which holds all ``B`` problems, is compiled per batch size (the models pad their batches to a few
    sizes; a batch at most :data:`SHARE_BATCH_FACTOR` times smaller than one compiled before is padded to it and
    runs that loop, :func:`_shared_rows`).  Once no problem waits and at most a quarter of the lanes run, the loop
    ends and the host runs the rest at that narrower width (:func:`_bucket`, without ``narrow_tail`` or below
    :data:`TAIL_MIN_LANES`: the loop runs to the end), in one :func:`_lm_lanes` call until they are all done.  Each
    problem's iterations are those of a single while loop over the batch (``batched_lm._lm_step``), computed in
    other lanes and fusions (the last bits may differ, as between lane widths)."""
    static_options, limits = _static_options(solver)
    n_res = _residual_count(residual_fn, x0, data, shared)
    lower_h, upper_h = np.asarray(lower), np.asarray(upper)
    x0 = np.clip(np.asarray(x0), lower_h, upper_h)
    n_batch = x0.shape[0]
    width = min(n_batch, max(int(solver.lanes), MIN_LANES))
    tail = _bucket(width // SHRINK, width, bool(solver.narrow_tail))
    stop_active = tail if tail < width else 0
    statics = (residual_fn, jacobian_fn, broadcasting, static_options, transform, width, stop_active)
    n_rows = _shared_rows(statics, x0, data, shared, lower, row_chunks)
    if n_rows > n_batch:  # padded to a batch compiled before: copies of the last problem, never solved
        x0_rows = pad_rows(x0, n_rows)
        data = jax.tree.map(lambda a: to_device(pad_rows(np.asarray(a), n_rows)), data)
        lower, upper = to_device(pad_rows(lower_h, n_rows)), to_device(pad_rows(upper_h, n_rows))
    else:
        x0_rows = x0
    lanes, ids, out = _device_lanes(*statics, to_device(x0_rows), data, shared, lower, upper, row_chunks, limits,
                                    to_device(np.int32(n_batch)))
    x, iters, converged, cost, cost0 = (np.array(a)[:n_batch] for a in out)
    ids = np.asarray(ids)
    running = np.flatnonzero((ids < n_batch) & ~np.asarray(lanes.done))
    if running.size:
        # The tail: the running lanes' states at the narrow width, spare lanes frozen copies of the last one.
        pick = np.concatenate([running, np.full(tail - running.size, running[-1])])
        state = jax.tree.map(lambda a: np.moveaxis(np.asarray(a), -1, 0)[pick], lanes)
        state = state._replace(done=state.done | (np.arange(tail) >= running.size))
        index = to_device(ids[pick])
        until_done = (limits[0], limits[1], limits[1])  # one call: every problem stops at its own max_iter
        part = _lm_lanes(residual_fn, jacobian_fn, broadcasting, static_options, transform,
                         jax.tree.map(to_device, state), jax.tree.map(lambda a: a[index], data), shared,
                         lower[index], upper[index], row_chunks, until_done)
        mine = ids[running]
        for name, values in (("x", x), ("iters", iters), ("converged", converged), ("cost", cost),
                             ("cost0", cost0)):
            values[mine] = np.asarray(getattr(part, name))[:running.size]
    if transform:  # on the unpadded rows: the compiled shapes (and so the last bits) of an unpadded solve
        x = np.asarray(_to_x_jit(x, lower_h, upper_h))
    return _finish(n_res, x0, x, iters, converged, lower_h, upper_h, cost, cost0)


#: A call of :func:`_solve_lm_device` runs a device loop compiled for up to this many times its problem count
#: when one exists (the same program in all else: residual, solver, lane widths, the shapes of one problem's
#: data): its problems are padded to that batch with copies of the last one, which never enter a lane
#: (``_device_lanes(..., n_problems=)``), so the fits of other sizes in one process share the loop the first
#: compiled (in a quick run: Lafortune's 256-problem solves after the 1024 and 512 of its batched starts, klobe's
#: 4096- and 8192-field batches after its 8192 and 16384).  Each problem is solved as without the padding, bit
#: for bit (``tests/fitting/test_lanes.py``).  1: every batch size compiles its own loop.
SHARE_BATCH_FACTOR = 4
#: ``key of the statics and one problem's shapes -> batch sizes compiled`` (:func:`_shared_rows`; at most 256 keys).
_BATCH_ROWS: dict = {}
_BATCH_ROWS_LOCK = threading.Lock()


def _shared_rows(statics, x0, data, shared, lower, row_chunks) -> int:
    """The batch to run ``x0.shape[0]`` problems at: the smallest one compiled before for the same ``statics`` and
    shapes of one problem, if at most :data:`SHARE_BATCH_FACTOR` times theirs, else their own (then remembered).
    Arguments that cannot be hashed: their own."""
    n = int(x0.shape[0])
    if SHARE_BATCH_FACTOR <= 1:
        return n

    key = _shapes_key(statics, (x0, data, lower), (shared, row_chunks is None))
    try:
        hash(key)
    except TypeError:  # unhashable
        return n
    with _BATCH_ROWS_LOCK:  # fit threads solve side by side
        sizes = _BATCH_ROWS.get(key)
        fits = [size for size in sizes or () if n <= size <= n * SHARE_BATCH_FACTOR]
        if fits:
            return min(fits)
        if sizes is None:
            if len(_BATCH_ROWS) >= 256:
                _BATCH_ROWS.clear()
            sizes = _BATCH_ROWS.setdefault(key, set())
        sizes.add(n)
    return n
