"""``btfbench models [ID ...] [--json]``: every model (built-in and plugin) from its spec, without jax.

Per model: its id and summary, citation, class path, parameter layout, size knobs with the range a
rate-distortion study sweeps, every option with its type, default and allowed values, the texture storage
precisions, the GLSL hook file and the Levenberg-Marquardt preferences.  ``--json`` prints the same as one JSON
list (:meth:`btfbench.models.spec.ModelSpec.describe`).  Installed plugins are listed through their entry points
(one naming a spec is read without importing the model); ``--plugin MODULE:CLASS`` adds one more.
"""

from __future__ import annotations

import json

# btfbench.models.registry (numpy) is imported inside run(): `btfbench models --help` imports no numpy.

HELP = "list the models with their size knobs, options, storage precisions and citations (no jax needed)"

__all__ = ["HELP", "add_arguments", "run", "model_text"]


def add_arguments(p) -> None:
    p.add_argument("ids", nargs="*", help="ids of the models to show (default: all)")
    p.add_argument("--json", action="store_true", help="print one JSON list of the models' specs")


def _sweep(opt) -> str:
    if opt.sweep is None:
        return opt.allowed()
    if opt.kind in ("int", "float") and opt.choices is None and len(opt.sweep) == 2:
        return f"{opt.sweep[0]}..{opt.sweep[1]}"
    return "|".join(str(v) for v in opt.sweep)


def model_text(spec) -> str:
    """The lines ``btfbench models`` prints for one model's spec."""
    kind = "per view and texel" if spec.per_view else "per texel"
    lines = [f"{spec.id}: {spec.summary}" if spec.summary else spec.id,
             f"  citation:   {spec.citation}",
             f"  class:      {spec.class_path} ({kind}{', texels coupled' if spec.couples_texels else ''})"]
    if spec.layout:
        lines.append(f"  layout:     {spec.layout}")
    lines.append("  knobs:      " + (", ".join(f"{o.name} {_sweep(o)}" for o in spec.knobs) or "none"))
    if spec.options:
        lines.append("  options:")
        width = max(len(o.name) for o in spec.options)
        for o in spec.options:
            lines.append(f"    {o.name:<{width}}  {o.kind:<5} default {o.default!r:<14} {o.allowed()}"
                         + (f"; {o.help}" if o.help else ""))
    else:
        lines.append("  options:    none")
    lines.append(f"  precisions: {', '.join(spec.precisions)}")
    lines.append(f"  shader:     {spec.shader_file()}")
    if spec.lm_defaults:
        lines.append("  LM:         " + ", ".join(f"{k} {v}" for k, v in spec.lm_defaults.items()))
    return "\n".join(lines)


def run(args) -> int:
    from btfbench.models.registry import all_specs, spec_of

    specs = [spec_of(i) for i in args.ids] if args.ids else list(all_specs().values())
    if args.json:
        print(json.dumps([s.describe() for s in specs], indent=2))
    else:
        print("\n\n".join(model_text(s) for s in specs))
    return 0
