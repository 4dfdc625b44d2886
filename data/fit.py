"""The fitted-model container and its on-disk format, below the models and the fitting code.

A :class:`Fit` holds arrays and facts only; it does not know the model classes.  Who needs the model asks the
registry (:func:`btfbench.models.model_of`); who loads a fit from disk and wants it checked against its
model's declared shapes uses :func:`btfbench.models.load_fit`.

On disk a fit is a folder::

    params.npz   param__NAME (parameter arrays), stat__NAME (per-texel statistics), colour (optional);
                 a fit saved in 8-bit storage holds q8__NAME / q8table__NAME instead of param__NAME (and
                 q8__colour / q8table__colour): codes and tables, read back by :func:`dequantise_u8`
    fit.json     {"format": "btfbench-fit", "version": 2, "model", "options", "per_view", "shared",
                  "view_sampling", "light_sampling", "record"}

Version 1 files (before the layout was stored) have no ``per_view`` / ``shared``; :meth:`Fit.load` returns
them with ``per_view = None`` and :func:`btfbench.models.load_fit` fills both in from the model.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from btfbench.data.directions import Sampling
from btfbench.data.errors import BTFFormatError
from btfbench.data.files import atomic_folder, check_readable, has_sidecar, json_default, read_sidecar

__all__ = ["Fit", "FIT_FORMAT", "FIT_VERSION", "STAT_NAMES", "dequantise_u8"]

FIT_FORMAT = "btfbench-fit"
FIT_VERSION = 2
#: Per-texel statistics every fit carries (``[V, H, W]`` or ``[H, W]``).
STAT_NAMES = ("converged", "iterations", "loss", "fallback")


def dequantise_u8(codes, table, per_view: bool = True) -> np.ndarray:
    """The values of 8-bit codes (the ``u8`` storage of :mod:`btfbench.gpu.storage`, which the shader reads the
    same way): ``code / 255 * |scale| + offset`` in float32, then ``exp2`` where the scale is negative (a channel
    stored as log2, whose code 0 is exactly 0).

    ``codes``: uint8 ``[F, H, W, *shape]`` (``per_view``) or ``[H, W, *shape]``; ``table``: float32
    ``[2, F, *shape]`` (row 0 the signed scale, row 1 the offset; F = 1 for a per-texel array).  Returns float32
    in the layout of ``codes``.
    """
    c = np.asarray(codes)
    c = c if per_view else c[None]
    table = np.asarray(table, np.float32)
    scale, offset = table[0][:, None, None], table[1][:, None, None]
    x = c.astype(np.float32) / np.float32(255) * np.abs(scale) + offset
    with np.errstate(over="ignore"):
        x = np.where(scale < 0, np.where(c > 0, np.exp2(x), np.float32(0)), x).astype(np.float32)
    return x if per_view else x[0]


@dataclass
class Fit:
    """A fitted model: parameters, average colours, per-texel convergence statistics and a record.

    ``params``: name -> ``[V, H, W, *shape]`` (``per_view``) or ``[H, W, *shape]``; the arrays named in
    ``shared`` are per field and shared by its texels: ``[V, *shape]`` (per-view), ``[*shape]`` (per-texel
    models have one field).
    ``colour``: ``[V, H, W, 3]`` or ``[H, W, 3]`` (``None`` for RGB-native models).
    ``stats``: ``converged`` (bool), ``iterations`` (int), ``loss`` (float; mean squared luminance residual),
    each ``[V, H, W]`` or ``[H, W]``; plus ``fallback`` (bool: non-finite result replaced by the initial guess).
    ``record``: model id, options, data content hash, code version, fit wall time, convergence summary.
    ``per_view``: one parameter set per measured view and texel (True) or per texel (False); ``None`` only
    for a version-1 file read by :meth:`load` (see the module docstring).
    """

    model_id: str
    options: dict[str, Any]
    params: dict[str, np.ndarray]
    colour: np.ndarray | None
    view_sampling: Sampling
    light_sampling: Sampling
    per_view: bool | None
    shared: tuple[str, ...] = ()
    stats: dict[str, np.ndarray] = field(default_factory=dict)
    record: dict[str, Any] = field(default_factory=dict)

    @property
    def height(self) -> int:
        return int(self.texel_shape[0])

    @property
    def width(self) -> int:
        return int(self.texel_shape[1])

    @property
    def texel_shape(self) -> tuple[int, int]:
        """``(H, W)``, read off the first per-texel parameter array."""
        if self.per_view is None:
            raise ValueError(f"fit of {self.model_id!r} has no stored layout; load it with btfbench.models.load_fit")
        names = [k for k in self.params if k not in self.shared]
        if not names:
            raise ValueError(f"fit of {self.model_id!r} has no per-texel parameters")
        arr = self.params[names[0]]
        return tuple(int(s) for s in (arr.shape[1:3] if self.per_view else arr.shape[0:2]))

    @property
    def n_fields(self) -> int:
        """Reflectance fields stored: the views of a per-view fit, 1 for a per-texel one."""
        if not self.per_view:
            return 1
        names = [k for k in self.params if k not in self.shared]
        return int(self.params[names[0]].shape[0])

    def field_params(self, view: int) -> dict[str, np.ndarray]:
        """Parameters of one reflectance field ``view`` (per-view) or the texel arrays (per-texel models)."""
        if not self.per_view:
            return dict(self.params)
        return {k: v[view] for k, v in self.params.items()}

    def window(self, y: slice, x: slice) -> "Fit":
        """The fit of the texels ``[y, x]`` (two slices) alone: per-texel parameters, colours and statistics
        cut to them (copies), shared arrays and the record kept.  Evaluating a few texels of a large fit through
        their window costs those texels, not the texture."""
        def cut(a, per_view: bool):
            return np.array(a[((slice(None),) if per_view else ()) + (y, x)])

        params = {k: v if k in self.shared else cut(v, bool(self.per_view)) for k, v in self.params.items()}
        colour = None if self.colour is None else cut(self.colour, self.colour.ndim == 4)
        stats = {k: cut(v, bool(self.per_view) and np.ndim(v) == 3) for k, v in self.stats.items()}
        return replace(self, params=params, colour=colour, stats=stats, record=dict(self.record))

    # --- persistence -----------------------------------------------------------------------------------
    def save(self, path, overwrite: bool = False, quantised: dict | None = None) -> Path:
        """Write to folder ``path`` (``params.npz`` + ``fit.json``), atomically.

        ``quantised``: array name (a parameter, or ``"colour"``) -> ``(codes, table)`` of its 8-bit form
        (:func:`btfbench.gpu.storage.save_stored` makes them), stored instead of the float array; the record
        then says ``storage: u8``.
        """
        quantised = dict(quantised or {})
        path = Path(path)
        if self.per_view is None:
            raise ValueError(f"{path}: fit has no layout (per_view); refusing to save")
        for name, arr in self.params.items():
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{path}: parameter {name!r} holds non-finite values; refusing to save")
        with atomic_folder(path, overwrite=overwrite) as tmp:
            arrays = {f"param__{k}": v for k, v in self.params.items() if k not in quantised}
            arrays.update({f"stat__{k}": v for k, v in self.stats.items()})
            if self.colour is not None and "colour" not in quantised:
                arrays["colour"] = self.colour
            for name, (codes, table) in quantised.items():
                arrays[f"q8__{name}"] = np.asarray(codes, np.uint8)
                arrays[f"q8table__{name}"] = np.asarray(table, np.float32)
            np.savez(tmp / "params.npz", **arrays)
            meta = {
                "format": FIT_FORMAT,
                "version": FIT_VERSION,
                "model": self.model_id,
                "options": self.options,
                "per_view": bool(self.per_view),
                "shared": list(self.shared),
                "view_sampling": self.view_sampling.to_json(),
                "light_sampling": self.light_sampling.to_json(),
                "record": dict(self.record, storage="u8") if quantised else self.record,
            }
            (tmp / "fit.json").write_text(json.dumps(meta, indent=1, default=json_default))
        return path

    @staticmethod
    def is_fit(path) -> bool:
        return has_sidecar(Path(path) / "fit.json", FIT_FORMAT)

    @staticmethod
    def load(path) -> "Fit":
        """Read a fit folder; any unreadable or inconsistent file, or a parameter or colour array holding NaN/Inf,
        raises :class:`BTFFormatError` naming it."""
        path = Path(path)
        meta_path = path / "fit.json"
        check_readable(path / "params.npz", "a fit's params.npz")
        meta = read_sidecar(meta_path, FIT_FORMAT, "not a btfbench fit")
        if meta.get("version", 1) > FIT_VERSION:
            raise BTFFormatError(meta_path, f"version {meta['version']} is newer than this btfbench reads "
                                            f"({FIT_VERSION})")
        for key in ("model", "view_sampling", "light_sampling"):
            if key not in meta:
                raise BTFFormatError(meta_path, f"no {key!r} entry")
        npz = path / "params.npz"
        try:
            with open(npz, "rb") as fh, np.load(fh) as z:  # our handle: closed even when np.load fails
                params = {k[len("param__"):]: z[k] for k in z.files if k.startswith("param__")}
                stats = {k[len("stat__"):]: z[k] for k in z.files if k.startswith("stat__")}
                colour = z["colour"] if "colour" in z.files else None
                per_view_meta = bool(meta.get("per_view", True))
                for k in z.files:   # 8-bit storage: codes and tables, read back as float32
                    if k.startswith("q8__"):
                        name = k[len("q8__"):]
                        value = dequantise_u8(z[k], z[f"q8table__{name}"], per_view_meta)
                        if name == "colour":
                            colour = value
                        else:
                            params[name] = value
        except FileNotFoundError:
            raise BTFFormatError(npz, "missing") from None
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
            raise BTFFormatError(npz, f"unreadable ({type(exc).__name__}: {exc})") from None
        arrays = dict(params, **({"colour": colour} if colour is not None else {}))
        for name, arr in arrays.items():  # a fit never holds NaN/Inf (save refuses them): damaged or edited
            if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
                bad = int(np.count_nonzero(~np.isfinite(arr)))
                raise BTFFormatError(npz, f"{'parameter ' + repr(name) if name != 'colour' else 'the colour array'} "
                                          f"holds {bad} non-finite values (NaN/Inf): not a usable fit")
        try:
            view_sampling = Sampling.from_json(meta["view_sampling"])
            light_sampling = Sampling.from_json(meta["light_sampling"])
        except (KeyError, TypeError, ValueError) as exc:
            raise BTFFormatError(meta_path, f"bad sampling entry ({exc})") from None
        per_view = meta.get("per_view")
        return Fit(
            model_id=meta["model"],
            options=meta.get("options", {}),
            params=params,
            colour=colour,
            view_sampling=view_sampling,
            light_sampling=light_sampling,
            per_view=None if per_view is None else bool(per_view),
            shared=tuple(meta.get("shared", ())),
            stats=stats,
            record=meta.get("record", {}),
        )
