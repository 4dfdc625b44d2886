"""The streaming fit driver: feeds chunks of texel rows of a BTF to a model's ``fit_chunk``.

Memory: a chunk is ``btf.texels(y0, y1)`` -> ``[V, L, rows, W, 3]`` float32, with ``rows * W`` close to
``FitOptions.chunk_texels``; only the chunk and the assembled parameter arrays are held in RAM, so a
memmapped native BTF far larger than RAM fits chunk by chunk (a 256^2 x 81 x 81 BTF is 5 GB as float32;
with the default 4096 texels a chunk is 4096 * 81 * 81 * 3 * 4 B = 320 MB plus its luminance).

Colour (pinned convention, :mod:`models.base`): ``colour = mean(RGB) / mean(Y)`` over the fitted samples
of the field (over the fitted lights per view for per-view models, over all views and fitted lights for
per-texel models), so ``Y(colour) = 1``.  A texel whose mean luminance is <= :data:`DARK_LUMINANCE` gets
the neutral colour ``(1, 1, 1)`` (``Y(1, 1, 1) = 1`` for Rec.709 weights) instead of a 0/0.

No NaN/Inf is ever stored: non-finite input samples are replaced by 0 before fitting (counted in
``record["nonfinite_samples"]``), and any non-finite parameter a model still returns is replaced by 0 and
flagged in ``stats["fallback"]`` (counted in ``record["convergence"]["fallback_count"]``).
"""

from __future__ import annotations

import dataclasses
import functools
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from btf.colour import luminance

from .options import FitOptions

__all__ = ["fit_btf", "iter_chunks", "Chunk", "field_colour", "light_indices", "code_version",
           "resolved_fit_options", "make_record", "sanitize_params", "DARK_LUMINANCE"]

#: Mean luminance at or below which a texel's average colour is undefined and set to neutral (1, 1, 1).
DARK_LUMINANCE = 1e-10


@dataclass
class Chunk:
    """One chunk of texel rows ``y0:y1`` (``N = (y1 - y0) * W`` texels, row-major).

    ``rgb``: ``[V, L, N, 3]`` float32 (fitted lights only, non-finite samples set to 0);
    ``lum``: ``[V, L, N]`` float32 luminance of ``rgb`` (:func:`btf.colour.luminance`).
    """

    y0: int
    y1: int
    rgb: np.ndarray
    lum: np.ndarray
    nonfinite: int


def light_indices(n_lights: int, options: FitOptions) -> np.ndarray:
    """Indices ``[L']`` of the fitted lights (all lights when ``options.light_mask`` is None)."""
    if options.light_mask is None:
        return np.arange(n_lights)
    mask = np.asarray(options.light_mask, dtype=bool)
    if mask.shape != (n_lights,):
        raise ValueError(f"light_mask has {mask.size} entries, the BTF has {n_lights} lights")
    if not mask.any():
        raise ValueError("light_mask selects no light")
    return np.flatnonzero(mask)


def rows_per_chunk(width: int, chunk_texels: int) -> int:
    return max(1, int(chunk_texels) // max(1, int(width)))


def iter_chunks(btf, options: FitOptions, desc: str | None = None):
    """Yield :class:`Chunk` objects over all texel rows of ``btf`` (progress bar when ``options.progress``)."""
    lights = light_indices(btf.n_lights, options)
    all_lights = len(lights) == btf.n_lights
    rows = rows_per_chunk(btf.width, options.chunk_texels)
    starts = range(0, btf.height, rows)
    bar = None
    if options.progress:
        from tqdm import tqdm

        bar = tqdm(total=btf.height * btf.width, unit="texel", desc=desc, leave=False)
    try:
        for y0 in starts:
            y1 = min(btf.height, y0 + rows)
            block = btf.texels(y0, y1)  # [V, L, rows, W, 3] float32 copy of just these rows
            if not all_lights:
                block = block[:, lights]
            v, l_count = block.shape[:2]
            rgb = block.reshape(v, l_count, -1, 3)
            bad = ~np.isfinite(rgb)
            nonfinite = int(bad.sum())
            if nonfinite:
                rgb = np.where(bad, np.float32(0), rgb)
            yield Chunk(y0, y1, rgb, luminance(rgb), nonfinite)
            if bar is not None:
                bar.update((y1 - y0) * btf.width)
    finally:
        if bar is not None:
            bar.close()


def field_colour(rgb: np.ndarray, lum: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    """``mean(RGB) / mean(Y)`` over ``axes`` of ``rgb [..., 3]`` / ``lum [...]``; neutral for dark texels."""
    mean_rgb = rgb.mean(axis=axes, dtype=np.float64)
    mean_y = lum.mean(axis=axes, dtype=np.float64)[..., None]
    dark = mean_y <= DARK_LUMINANCE
    colour = np.where(dark, 1.0, mean_rgb / np.where(dark, 1.0, mean_y))
    return colour.astype(np.float32)


def sanitize_params(params: dict, fallback: np.ndarray, per_view: bool) -> int:
    """Replace non-finite entries of per-texel params ``[V, N, ...]``/``[N, ...]`` by 0, in place.

    Sets ``fallback`` (``[V, N]`` / ``[N]`` bool) where a texel had any; returns the number of such texels.
    """
    lead = 2 if per_view else 1
    replaced = np.zeros(fallback.shape, dtype=bool)
    for name, arr in params.items():
        bad = ~np.isfinite(arr)
        if bad.any():
            replaced |= bad.reshape(arr.shape[:lead] + (-1,)).any(axis=-1)
            arr[bad] = 0
    fallback |= replaced
    return int(replaced.sum())


_SOURCE_DIRS = ("btf", "models", "fitting", "gpu")


def source_hash() -> str:
    """SHA-256 of the library sources (``.py`` and ``.glsl`` under btf/, models/, fitting/, gpu/).

    Identifies the code that produced a fit even outside a git checkout; the experiment cache keys on it.
    """
    import hashlib

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for d in _SOURCE_DIRS:
        for f in sorted((root / d).rglob("*")):
            if f.suffix in (".py", ".glsl") and "__pycache__" not in f.parts:
                h.update(f.relative_to(root).as_posix().encode())
                h.update(f.read_bytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def code_version() -> dict:
    """``{"package": version, "git": describe, "source": source_hash()}`` (git only inside a git checkout)."""
    try:
        from importlib.metadata import PackageNotFoundError, version

        try:
            pkg = version("btfbench")
        except PackageNotFoundError:
            pkg = None
    except ImportError:  # pragma: no cover
        pkg = None
    if pkg is None:
        import tomllib

        pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
        try:
            pkg = tomllib.loads(pyproject.read_text())["project"]["version"]
        except (OSError, KeyError, ValueError):
            pkg = "unknown"
    git = None
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], capture_output=True,
                             text=True, timeout=5, cwd=Path(__file__).resolve().parent)
        if out.returncode == 0:
            git = out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return {"package": pkg, "git": git, "source": source_hash()}


def convergence_summary(stats: dict) -> dict:
    conv = stats.get("converged")
    it = stats.get("iterations")
    fb = stats.get("fallback")
    loss = stats.get("loss")
    return {
        "converged_fraction": None if conv is None else float(np.mean(conv)),
        "mean_iterations": None if it is None else float(np.mean(it)),
        "fallback_count": None if fb is None else int(np.sum(fb)),
        "mean_loss": None if loss is None else float(np.mean(loss)),
    }


def resolved_fit_options(model, options: FitOptions) -> FitOptions:
    """``options`` with the LM settings ``model`` really uses (``"auto"`` / ``None`` resolved by
    ``model.lm_options``): what the fit record states and the experiment cache keys on."""
    return dataclasses.replace(options, lm=model.lm_options(options.lm))


def make_record(model, btf, options: FitOptions, stats: dict, wall_s: float, nonfinite: int = 0) -> dict:
    """The fit record: model, options, data hash, code version, fit time, convergence, held-out lights."""
    lights = light_indices(btf.n_lights, options)
    heldout = np.setdiff1d(np.arange(btf.n_lights), lights)
    return {
        "model": model.id,
        "label": model.label,
        "model_options": model.options(),
        "fit_options": resolved_fit_options(model, options).to_json(),
        "data_name": btf.name,
        "data_hash": btf.content_hash,
        "data_shape": [btf.n_views, btf.n_lights, btf.height, btf.width],
        "code_version": code_version(),
        "fit_wall_s": float(wall_s),
        "convergence": convergence_summary(stats),
        "nonfinite_samples": int(nonfinite),
        "fitted_lights": lights.tolist(),
        "heldout_lights": heldout.tolist(),
        "memory_bytes": int(model.memory_bytes(btf.height, btf.width, btf.n_views, len(lights))),
    }


def _stat_dtype(name: str):
    return {"converged": bool, "fallback": bool, "iterations": np.int32}.get(name, np.float32)


def fit_btf(model, btf, options: FitOptions | None = None):
    """Fit ``model`` to ``btf`` chunk by chunk through ``model.fit_chunk``; returns a :class:`models.base.Fit`.

    Parameter arrays: ``[V, H, W, *shape]`` (per-view models) or ``[H, W, *shape]``; stats ``converged``,
    ``iterations``, ``loss``, ``fallback``: ``[V, H, W]`` or ``[H, W]``; colour ``[V, H, W, 3]`` or ``[H, W, 3]``.
    ``options.light_mask`` restricts the fit to some lights (held out ones are listed in the record).
    """
    from models.base import Fit

    options = options or FitOptions()
    t0 = time.perf_counter()
    lights = light_indices(btf.n_lights, options)
    n_fit_lights = len(lights)
    views = np.asarray(btf.views, dtype=np.float32)
    light_vecs = np.asarray(btf.lights[lights], dtype=np.float32)
    height, width, n_views = btf.height, btf.width, btf.n_views
    lead = (n_views, height, width) if model.per_view else (height, width)
    params = {name: np.zeros(lead + tuple(shape), dtype=np.float32)
              for name, shape in model.param_shapes(n_fit_lights).items()}
    stats = {name: np.zeros(lead, dtype=_stat_dtype(name))
             for name in ("converged", "iterations", "loss", "fallback")}
    colour = None if model.rgb_native else np.zeros(lead + (3,), dtype=np.float32)
    nonfinite = 0
    for chunk in iter_chunks(btf, options, desc=f"fit {model.label}"):
        n = chunk.lum.shape[-1]
        rows = chunk.y1 - chunk.y0
        p, s = model.fit_chunk(chunk.lum, views, light_vecs, options)
        p = {k: np.array(v, dtype=np.float32) for k, v in p.items()}
        s = {k: np.asarray(v) for k, v in s.items()}
        fb = np.array(s.get("fallback", np.zeros(p[next(iter(p))].shape[:2 if model.per_view else 1], bool)),
                      dtype=bool)
        sanitize_params(p, fb, model.per_view)
        s["fallback"] = fb
        s["loss"] = np.where(np.isfinite(s.get("loss", 0.0)), s.get("loss", 0.0), np.inf).astype(np.float32)
        nonfinite += chunk.nonfinite
        if model.per_view:
            for name, arr in p.items():
                params[name][:, chunk.y0:chunk.y1] = arr.reshape((n_views, rows, width) + arr.shape[2:])
            for name in stats:
                stats[name][:, chunk.y0:chunk.y1] = np.broadcast_to(s[name], (n_views, n)).reshape(
                    n_views, rows, width)
            if colour is not None:
                colour[:, chunk.y0:chunk.y1] = field_colour(chunk.rgb, chunk.lum, (1,)).reshape(
                    n_views, rows, width, 3)
        else:
            for name, arr in p.items():
                params[name][chunk.y0:chunk.y1] = arr.reshape((rows, width) + arr.shape[1:])
            for name in stats:
                stats[name][chunk.y0:chunk.y1] = np.broadcast_to(s[name], (n,)).reshape(rows, width)
            if colour is not None:
                colour[chunk.y0:chunk.y1] = field_colour(chunk.rgb, chunk.lum, (0, 1)).reshape(rows, width, 3)
    wall = time.perf_counter() - t0
    return Fit(
        model_id=model.id,
        options=model.options(),
        params=params,
        colour=colour,
        view_sampling=btf.view_sampling,
        light_sampling=btf.light_sampling,
        stats=stats,
        record=make_record(model, btf, options, stats, wall, nonfinite),
    )
