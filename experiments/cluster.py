"""The steps of an experiment run as tasks on a Dask cluster, in the run's own step cache.

:func:`btfbench.experiments.runner.run` with a ``client`` hands its steps to :func:`run_steps`, which submits them
as one task graph instead of running them one after the other:

* one task per material (:func:`btfbench.experiments.materials.load_material`: a synthetic material is generated
  into ``<out>/cache/data`` once, a material by path opened and hashed);
* per (material, model) one fit task (:func:`btfbench.experiments.services.fit_model`, into the fit cache) and
  one score task that waits for it (:func:`btfbench.experiments.services.score_fit`, a cached JSON step);
* one task per output section, which waits for every fit and score and for the sections whose results it reads
  (:data:`btfbench.experiments.runner.SECTION_NEEDS`); independent sections run side by side.

Each task rebuilds the run's context over the same output folder (the :class:`btfbench.experiments.store.Store`
of ``<out>``, keyed by the driver's code version), so what one task computes is a cache hit for the next and for a
later run with or without a cluster.  Tasks send back the records they appended (and a section its result, its
figures and notes); the driver keeps them in the order a local run appends them, so ``records.jsonl``, the tables
and ``REPORT.md`` are those of a local run, apart from wall-clock times.  A section's fits (stability, held-out
views) run inside its task, one after the other.

Before anything is submitted, :func:`check_workers` asks every worker to find a file the driver has just written
into ``<out>/cache`` (so a worker that sees another folder under the same path is caught too), to see every
material given by path, and to run the same btfbench code: one ``FileNotFoundError`` naming the path (or
``ValueError`` naming the versions) otherwise.
"""

from __future__ import annotations

import contextlib
import io
import os
import socket
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from btfbench.data.files import atomic_write_text
from btfbench.experiments.config import Config, MaterialSpec, ModelSpec
from btfbench.experiments.context import FitEntry, RunContext
from btfbench.experiments.materials import load_material, loaded_line, open_material
from btfbench.experiments.services import bytes_per_texel, cached_fit, fit_model, score_fit, spill_large
from btfbench.experiments.stages import StageClock, StageTime
from btfbench.experiments.store import Store, code_version, stable_hash
from btfbench.models import load_plugins

# distributed and tqdm are imported inside the functions that need them: a run without a cluster imports neither.

__all__ = ["run_steps", "check_workers", "RunPlan"]


@dataclass(frozen=True)
class RunPlan:
    """What a task needs to rebuild the run's context on a worker: the (already overridden) config, the absolute
    output folder, ``force``, ``quick`` and the code version the cache keys carry."""

    config: Config
    out: str
    force: bool
    quick: bool
    version: str


@dataclass
class StepDone:
    """What a task sends back: the records it appended, its wall time and what its step produced."""

    records: list[dict]
    seconds: float
    value: dict = field(default_factory=dict)
    #: The step's time and the peak RSS of its worker process during it (:mod:`btfbench.experiments.stages`).
    stage: StageTime | None = None


# --- on the workers ------------------------------------------------------------------------------------------
def _context(plan: RunPlan) -> RunContext:
    load_plugins(plan.config.plugins)  # a worker process has not loaded the config (its plugins unregistered)
    store = Store(Path(plan.out), force=plan.force, version=plan.version)
    return RunContext(config=plan.config, store=store, out=Path(plan.out), quick=plan.quick)


#: Materials opened in this (worker) process: ``(out, name, content hash) -> BTF`` (memory-mapped).
_opened: dict[tuple, object] = {}


def _material(ctx: RunContext, spec: MaterialSpec, content_hash: str):
    key = (str(ctx.out), spec.name, content_hash)
    if key not in _opened:
        _opened[key] = open_material(ctx, spec, content_hash)
    return _opened[key]


@contextlib.contextmanager
def _quiet():
    """A task's progress bars and messages stay on the worker (the driver prints one line per step)."""
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        yield


def _material_task(plan: RunPlan, spec: MaterialSpec, after=None) -> StepDone:
    """``after``: the task of an earlier material with the same spec (the same cache file), waited for."""
    ctx = _context(plan)
    t0 = time.perf_counter()
    with _quiet(), ctx.clock.stage("data", spec.name):
        btf = load_material(ctx, spec)
    _opened[(str(ctx.out), spec.name, btf.content_hash)] = btf
    return StepDone(ctx.store.records, time.perf_counter() - t0, {"data_hash": btf.content_hash},
                    ctx.clock.times[-1])


def _fit_task(plan: RunPlan, spec: MaterialSpec, material: StepDone, model: ModelSpec, after=None) -> StepDone:
    """``after``: the score task of an earlier fit of the same model on the same material spec (one cache entry)."""
    ctx = _context(plan)
    btf = _material(ctx, spec, material.value["data_hash"])
    t0 = time.perf_counter()
    with _quiet(), ctx.clock.stage("fit", f"{spec.name} {model.label}"):
        _, key, seconds, cached = fit_model(ctx, spec.name, btf, model)
    return StepDone(ctx.store.records, time.perf_counter() - t0, {"key": key, "seconds": seconds, "cached": cached},
                    ctx.clock.times[-1])


def _score_task(plan: RunPlan, spec: MaterialSpec, material: StepDone, model: ModelSpec, fitted: StepDone) -> StepDone:
    ctx = _context(plan)
    btf = _material(ctx, spec, material.value["data_hash"])
    t0 = time.perf_counter()
    with _quiet(), ctx.clock.stage("score", f"{spec.name} {model.label}"):
        fit = cached_fit(ctx, btf, model, fitted.value["key"])
        score = score_fit(ctx, spec.name, btf, fit, fitted.value["key"], model.label)
    return StepDone(ctx.store.records, time.perf_counter() - t0, {"score": score}, ctx.clock.times[-1])


def _section_task(plan: RunPlan, name: str, step, materials: list, entries: list, needs: dict) -> StepDone:
    """Run section ``name`` (``step(ctx)``) on a context with every material, every fitted entry and the results
    of the sections in ``needs`` (their tasks' :class:`StepDone`); sends back its result, figures and notes with
    its records."""
    ctx = _context(plan)
    for spec, material in materials:
        ctx.materials[spec.name] = _material(ctx, spec, material.value["data_hash"])
    with _quiet():
        for spec, model, fitted, scored in entries:
            btf = ctx.materials[spec.name]
            entry = FitEntry(spec.name, model, cached_fit(ctx, btf, model, fitted.value["key"]),
                             fitted.value["key"], scored.value["score"], fitted.value["seconds"],
                             fitted.value["cached"], bytes_per_texel(model, btf))
            spill_large(ctx, entry)
            ctx.entries.append(entry)
        for section, done in needs.items():
            setattr(ctx.results, section, done.value["result"])
        t0 = time.perf_counter()
        with ctx.clock.stage(name):
            result = step(ctx)
    return StepDone(ctx.store.records, time.perf_counter() - t0,
                    {"result": result, "figures": ctx.figures, "notes": ctx.notes}, ctx.clock.times[-1])


def _probe(probe: str, token: str, paths: list[str]) -> str | None:
    """On a worker: None when it sees the driver's ``probe`` file (with ``token``) in a folder it may write, and
    every path in ``paths``; else the problem, naming the path."""
    where = f"worker {socket.gethostname()} (pid {os.getpid()})"
    folder = os.path.dirname(probe)
    try:
        seen = Path(probe).read_text()
    except OSError:
        seen = None
    if seen != token:
        return (f"{folder}: {where} does not see the run's output folder under this path (every Dask worker must "
                f"see the output folder under the same path)")
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"{folder}: {where} cannot write the run's cache folder"
    for path in paths:
        if not os.path.exists(path):
            return f"{path}: {where} does not see this material (every Dask worker must see the data path)"
    return None


def check_workers(client, out: Path, paths=(), version: str | None = None, timeout: float = 10.0) -> int:
    """Check that the cluster has a worker (waiting up to ``timeout`` s), that every worker sees ``out/cache``
    (a file written there now) and every path in ``paths``, and runs code ``version``; returns the worker count.

    Raises ``FileNotFoundError`` naming the path a worker does not see, ``ValueError`` for another code version,
    ``ConnectionError`` when there is no worker."""
    if not client.scheduler_info()["workers"]:
        try:
            client.wait_for_workers(1, timeout=timeout)
        except TimeoutError:
            raise ConnectionError(f"the Dask cluster has no workers (waited {timeout:g} s)") from None
    token = uuid.uuid4().hex
    probe = Path(out).resolve() / "cache" / f".worker-probe-{token}"
    atomic_write_text(probe, token)
    try:
        problems = client.run(_probe, str(probe), token, [str(Path(p).resolve()) for p in paths])
    finally:
        probe.unlink(missing_ok=True)
    for problem in problems.values():
        if problem is not None:
            raise FileNotFoundError(problem)
    if version is not None:
        for address, theirs in client.run(code_version).items():
            if theirs != version:
                raise ValueError(f"the Dask worker at {address} runs btfbench {theirs}, this process {version}: "
                                   f"every worker must run the same code")
    return len(problems)


# --- on the driver -------------------------------------------------------------------------------------------
def run_steps(ctx: RunContext, client, sections, steps: dict, needs: dict, on_step=None) -> None:
    """Run the materials, fits, scores and ``sections`` of ``ctx``'s config as tasks on ``client``'s cluster and
    fill ``ctx`` (materials, entries, results, figures, notes, records) as the local runner does.

    ``steps``: section -> step function; ``needs``: section -> the earlier sections whose results it reads;
    ``on_step(done, total, label)``: called as each task finishes."""
    from distributed import as_completed

    cfg = ctx.config
    plan = RunPlan(config=cfg, out=str(ctx.out.resolve()), force=ctx.store.force, quick=ctx.quick,
                   version=ctx.store.version)
    check_workers(client, ctx.out, [m.path for m in cfg.materials if m.path is not None], version=plan.version)
    ctx.clock.workers = True
    run = uuid.uuid4().hex[:8]

    def submit(fn, label, *args):
        return client.submit(fn, plan, *args, key=f"btfbench-{label}-{run}".replace(" ", "_"), pure=False)

    # Steps that share a cache entry (two materials of one spec, a model listed twice) run one after the other,
    # so that the later one is a cache hit, as in a local run.
    first_of: dict[str, object] = {}
    materials = []
    for m in cfg.materials:
        same = stable_hash(m.key())
        materials.append((m, submit(_material_task, f"material-{m.name}", m, first_of.get(same))))
        first_of.setdefault(same, materials[-1][1])
    fits = []  # (material spec, model spec, fit future, score future), in the local runner's order
    for spec, material in materials:
        for model in cfg.models:
            same = stable_hash([spec.key(), model.label])
            fitted = submit(_fit_task, f"fit-{spec.name}-{model.label}", spec, material, model, first_of.get(same))
            scored = submit(_score_task, f"score-{spec.name}-{model.label}", spec, material, model, fitted)
            first_of.setdefault(same, scored)
            fits.append((spec, model, fitted, scored))
    done_sections = {}
    for name in sections:
        deps = {d: done_sections[d] for d in needs.get(name, ()) if d in done_sections}
        done_sections[name] = submit(_section_task, name, name, steps[name], materials, fits, deps)
    labels = {f.key: f"material {m.name}" for m, f in materials}
    for spec, model, fitted, scored in fits:
        labels[fitted.key] = f"fit {spec.name} {model.label}"
        labels[scored.key] = f"score {spec.name} {model.label}"
    labels.update({f.key: name for name, f in done_sections.items()})
    futures = [f for _, f in materials] + [f for *_, a, b in fits for f in (a, b)] + list(done_sections.values())
    try:
        for i, future in enumerate(as_completed(futures, loop=client.loop), 1):
            future.result()  # re-raises a task's exception here, with its own type and message
            if on_step is not None:
                on_step(i, len(futures), labels[future.key])
        # Merge in the local runner's order: materials, then (fit, score) per entry, then the sections.
        for spec, future in materials:
            material = future.result()
            ctx.store.records.extend(material.records)
            ctx.clock.times.append(material.stage)
            btf = ctx.materials[spec.name] = open_material(ctx, spec, material.value["data_hash"])
            if spec.path is None:
                record = material.records[-1]
                say(loaded_line(spec, btf, record["cached"], record["seconds"]))
        for spec, model, fitted, scored in fits:
            fit_done, score_done = fitted.result(), scored.result()
            ctx.store.records.extend(fit_done.records + score_done.records)
            ctx.clock.times += [fit_done.stage, score_done.stage]
            btf = ctx.materials[spec.name]
            key = fit_done.value["key"]
            entry = FitEntry(spec.name, model, cached_fit(ctx, btf, model, key), key, score_done.value["score"],
                             fit_done.value["seconds"], fit_done.value["cached"], bytes_per_texel(model, btf))
            spill_large(ctx, entry)
            ctx.entries.append(entry)
            say(entry.summary())
        for name, future in done_sections.items():
            section = future.result()
            ctx.store.records.extend(section.records)
            ctx.clock.times.append(section.stage)
            if section.value["result"] is not None:
                setattr(ctx.results, name, section.value["result"])
            for kind, paths in section.value["figures"].items():
                ctx.figures.setdefault(kind, []).extend(paths)
            ctx.notes.extend(section.value["notes"])
            say(f"[{name}] done in {section.seconds:.1f} s")
    finally:
        client.cancel(futures)


def say(msg: str) -> None:
    """The runner's progress line, printed above the progress bar (if any) on stderr."""
    from tqdm import tqdm

    tqdm.write(msg, file=sys.stderr)
