"""Experiment configs: TOML files in ``experiments/`` (``table1.toml``, ``quick.toml``).

A config names materials (synthetic by name or any loadable path), models with their options, fit options,
renders, figures and the beyond-the-paper studies.  Example (see ``quick.toml`` for every key)::

    name = "quick"
    [materials.corduroy]
    synthetic = "corduroy"      # or: path = "/data/corduroy"  (anything btfbench.data.io.open_btf reads)
    texels = 16
    seed = 0

    [materials.corduroy_measured]   # the same material as a measured-like capture (synthetic only):
    synthetic = "corduroy"          # measured = true (the defaults) or a table of
    texels = 16                     # btfbench.data.synthetic.measured.MEASURED_KEYS, e.g.
    measured = true                 # measured = { jpeg_quality = 90, registration_px = 0.25 }

    [[models]]
    id = "klobe"
    lobes = 2

    plugins = ["my_pkg.models:MyModel"]   # optional: models from other packages (btfbench.models.plugins)

Unknown keys are errors (a typo must not silently change an experiment): :func:`load_config` checks every
section, key, value type and range (:mod:`btfbench.experiments.config_schema`), that every material path
exists, and every model id and option (``[[models]]`` and ``[real_data] models``), before anything is generated
or fitted.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from btfbench.data.errors import BTFFormatError
from btfbench.data.files import check_readable, safe_name
from btfbench.experiments.config_schema import check_config
from btfbench.experiments.ratedistortion import check_knobs
from btfbench.models import check_options, get_model, load_plugins
from btfbench.models.registry import spec_of

# btfbench.data.synthetic (scipy) is imported inside the function that needs it: reading and checking a config
# stays light.

__all__ = ["Config", "MaterialSpec", "ModelSpec", "load_config", "CONFIG_DIR"]

CONFIG_DIR = Path(__file__).resolve().parent

_TOP_KEYS = {"name", "description", "materials", "models", "fit", "figures", "renders", "stability", "budget",
             "real_data", "synthesis", "table1_models", "paper", "plugins", "image_eval",
             "rate_distortion"}


@dataclass(frozen=True)
class MaterialSpec:
    name: str
    synthetic: str | None = None
    path: str | None = None
    texels: int = 64
    seed: int = 0
    sampling: str = "ubo2003"
    #: None/False: the clean rendering; True or a table of settings: a measured-like capture
    #: (:func:`btfbench.data.synthetic.measured.measured_settings`), seeded by ``seed``.
    measured: Any = None

    def measured_settings(self):
        """The :class:`~btfbench.data.synthetic.measured.MeasuredSettings` of this material, or None (clean)."""
        from btfbench.data.synthetic.measured import measured_settings  # lazy: the data core imports numpy

        return measured_settings(self.measured)

    def key(self) -> dict:
        key = {"synthetic": self.synthetic, "path": self.path, "texels": self.texels, "seed": self.seed,
               "sampling": self.sampling}
        settings = self.measured_settings()
        if settings is not None:  # only then, so a clean material keeps the cache key it always had
            key["measured"] = settings.to_json()
        return key


@dataclass(frozen=True)
class ModelSpec:
    id: str
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """``id(k=v,...)``: the options as given, sorted, except those whose spec names the values a label leaves
        out (:meth:`btfbench.models.spec.ModelSpec.label_options`), shown by their value, the default included:
        klobe ``{lobes = 2}`` is ``klobe(lobes=2,select=cv)``, ``{lobes = 2, select = "fixed"}`` ``klobe(lobes=2)``."""
        try:
            options = spec_of(self.id).label_options(self.options)
        except ValueError:  # an unknown model: the config check names it
            options = self.options
        if not options:
            return self.id
        return self.id + "(" + ",".join(f"{k}={v}" for k, v in sorted(options.items())) + ")"


@dataclass
class Config:
    name: str
    description: str
    materials: list[MaterialSpec]
    models: list[ModelSpec]
    fit: dict[str, Any]
    figures: dict[str, Any]
    renders: dict[str, Any]
    stability: dict[str, Any]
    budget: dict[str, Any]
    real_data: dict[str, Any]
    synthesis: dict[str, Any]
    table1_models: list[str]
    paper: dict[str, Any]
    source: Path | None = None
    plugins: list[str] = field(default_factory=list)
    #: ``[image_eval]``: the image-space evaluation study (:mod:`btfbench.experiments.image_eval_study`); empty: off.
    image_eval: dict[str, Any] = field(default_factory=dict)
    #: ``[rate_distortion]``: the rate-distortion study (:mod:`btfbench.experiments.rd_study`); empty: off.
    rate_distortion: dict[str, Any] = field(default_factory=dict)


def _err(path, msg):
    return BTFFormatError(path, msg)


def load_config(name_or_path) -> Config:
    """Load ``name_or_path``: a TOML path, or the name of a config in ``experiments/`` (``quick``)."""
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = CONFIG_DIR / f"{name_or_path}.toml"
    check_readable(p, "a config")
    if not p.is_file():
        known = sorted(f.stem for f in CONFIG_DIR.glob("*.toml"))
        raise FileNotFoundError(f"{name_or_path}: no such config (known in experiments/: {known})")
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise _err(p, f"not UTF-8 text (byte {exc.start}: {exc.object[exc.start:exc.start + 1]!r}); TOML files "
                      f"are UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise _err(p, f"invalid TOML: {exc}") from None
    # Names become file names under --out (figures, tables, caches): none may lead outside it.
    if "name" in raw:
        safe_name(raw["name"], "the run name", p)
    for mname in raw.get("materials", {}) if isinstance(raw.get("materials"), dict) else ():
        safe_name(mname, "material name", p)
    unknown = set(raw) - _TOP_KEYS
    if unknown:
        raise _err(p, f"unknown top-level keys {sorted(unknown)}")
    check_config(p, raw)
    materials = []
    for mname, m in raw.get("materials", {}).items():
        bad = set(m) - {"synthetic", "path", "texels", "seed", "sampling", "measured"}
        if bad:
            raise _err(p, f"material {mname!r}: unknown keys {sorted(bad)}")
        if ("synthetic" in m) == ("path" in m):
            raise _err(p, f"material {mname!r}: give exactly one of 'synthetic' or 'path'")
        materials.append(MaterialSpec(name=mname, **m))
    if not materials:
        raise _err(p, "no [materials]")
    models = []
    for m in raw.get("models", []):
        m = dict(m)
        if "id" not in m:
            raise _err(p, f"model entry without id: {m}")
        mid = m.pop("id")
        models.append(ModelSpec(id=mid, options=m))
    if not models:
        raise _err(p, "no [[models]]")
    plugins = raw.get("plugins", [])
    if not isinstance(plugins, list) or not all(isinstance(s, str) for s in plugins):
        raise _err(p, "plugins must be a list of 'module:Class' strings")
    real_models = [ModelSpec(id=m["id"], options={k: v for k, v in m.items() if k != "id"})
                   for m in raw.get("real_data", {}).get("models", [])]
    _check_models(p, plugins, models + real_models)
    image_eval = raw.get("image_eval", {})
    for key, known in (("models", [m.label for m in models]), ("materials", [m.name for m in materials])):
        unknown = [x for x in image_eval.get(key, []) if x not in known]
        if unknown:
            raise _err(p, f"[image_eval] {key}: {unknown} not among the config's {key} ({', '.join(known)})")
    rate_distortion = raw.get("rate_distortion", {})
    _check_rate_distortion(p, rate_distortion, [m.name for m in materials])
    return Config(
        name=raw.get("name", p.stem),
        description=raw.get("description", ""),
        materials=materials,
        models=models,
        fit=raw.get("fit", {}),
        figures=raw.get("figures", {}),
        renders=raw.get("renders", {}),
        stability=raw.get("stability", {}),
        budget=raw.get("budget", {}),
        real_data=raw.get("real_data", {}),
        synthesis=raw.get("synthesis", {}),
        table1_models=raw.get("table1_models", ["lafortune(lobes=2)", "ptm", "klobe(lobes=2)"]),
        paper=raw.get("paper", {}),
        source=p,
        plugins=plugins,
        image_eval=image_eval,
        rate_distortion=rate_distortion,
    )


def _check_models(path, plugins, models) -> None:
    """Register the config's plugins and check every model id and option against the model's spec (then the
    model's own checks), before any work."""
    try:
        load_plugins(plugins)
    except ValueError as exc:
        raise _err(path, str(exc)) from None
    for spec in models:
        try:
            check_options(spec.id, spec.options)
            get_model(spec.id, **spec.options)
        except (TypeError, ValueError) as exc:
            raise _err(path, f"model {spec.label}: {exc}") from None


def _check_rate_distortion(path, section: dict, material_names) -> None:
    """``[rate_distortion]``: its materials among the config's, every family a known model and every knob value
    one the model's spec allows (:func:`btfbench.experiments.ratedistortion.check_knobs`), before any work."""
    unknown = [x for x in section.get("materials", []) if x not in material_names]
    if unknown:
        raise _err(path, f"[rate_distortion] materials: {unknown} not among the config's materials "
                         f"({', '.join(material_names)})")
    knobs = section.get("knobs", {})
    for family in list(section.get("families", [])) + list(knobs):
        try:
            spec_of(family)
        except ValueError as exc:
            raise _err(path, f"[rate_distortion] {exc}") from None
    for family, table in knobs.items():
        try:
            check_knobs(family, table)
        except ValueError as exc:
            raise _err(path, f"[rate_distortion] knobs: {exc}") from None
    for family, table in section.get("centre", {}).items():
        try:
            spec_of(family)
            check_knobs(family, {k: [v] for k, v in table.items()} if isinstance(table, dict) else table)
        except ValueError as exc:
            raise _err(path, f"[rate_distortion] centre: {exc}") from None
