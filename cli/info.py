"""``btfbench info PATH [--json]``: describe a BTF data source (native, UBO2003, UBO2014 .btf, UTIA, RTI folder, .ptm)
or a fit folder.

Prints one ``key  value`` line per field of :meth:`btfbench.data.container.BTF.describe` (plus ``layout``,
``content_hash`` and ``size_on_disk_bytes``), or one JSON object with ``--json``; a ``.ptm`` file is described
from its fit (``model``, ``ptm_format``, ``lights`` None).  A fit folder (``btfbench fit -o``) is described by its
model, label, options, layout and storage; a klobe fit also by its lobe choice (``select``: ``cv``, the count per
field chosen by cross-validation, or ``fixed``) and the record's ``lobes_used``.

A native store's ``content_hash`` is the one its sidecar records (``content_hash_verified`` false); ``--verify``
recomputes it first and fails on a mismatch (as ``btfbench verify``).  ``stale_partial_output`` lists hidden
``.NAME.partial-*`` / ``.NAME.old-*`` siblings a killed writer left (:func:`btfbench.data.files.stale_siblings`;
the next write to ``PATH`` removes them).  An RTI capture lists ``failed_light_images``: images much darker than
their light direction predicts (:func:`btfbench.data.quality.photometric_outliers`), which the real-data study
leaves out.
"""

from __future__ import annotations

import json
from pathlib import Path

from btfbench.cli.checks import add_allow_subset

# btfbench.data (numpy) is imported inside run(): `btfbench info --help` imports no numpy.

HELP = "describe a BTF data source (native, UBO2003, UBO2014 .btf, UTIA, RTI folder, .ptm)"


def add_arguments(p) -> None:
    p.add_argument("path")
    p.add_argument("--json", action="store_true", help="print a JSON object")
    p.add_argument("--verify", action="store_true", help="recompute a native store's content hash and check it")
    add_allow_subset(p)


def _dir_size(path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _fit_info(path) -> dict:
    """A fit folder: its model, label and every option as stored (missing ones as the model reads them), a
    per-field choice (klobe's ``select``) spelt out, its layout, storage and the record's ``lobes_used``."""
    from btfbench.models import load_fit, model_of

    fit = load_fit(path)
    model = model_of(fit)
    options = model.options()
    info = {"layout": "fit", "model": fit.model_id, "label": model.label, "options": options,
            "views": len(fit.view_sampling), "lights": len(fit.record.get("fitted_lights") or fit.light_sampling),
            "height": fit.height, "width": fit.width, "per_view": bool(fit.per_view),
            "storage": fit.record.get("storage", "f32")}
    if "select" in options:
        info["select"] = (f"cv: per field at most {options.get('lobes')} lobes, the count chosen by "
                          f"{options.get('folds')}-fold cross-validation on the fitted lights"
                          if options["select"] == "cv" else f"fixed: {options.get('lobes')} lobes in every field")
    if "lobes_used" in fit.record:
        info["lobes_used"] = fit.record["lobes_used"]
    return info


def run(args) -> int:
    from btfbench.data.files import stale_siblings
    from btfbench.data.io import detect_layout, open_btf

    path = Path(args.path)
    stale = stale_siblings(path)
    if not path.exists():
        found = f" (stale partial output of a killed writer: {', '.join(p.name for p in stale)})" if stale else ""
        raise FileNotFoundError(f"{path}: does not exist{found}")
    from btfbench.data.fit import Fit

    layout = "fit" if Fit.is_fit(path) else detect_layout(path)
    if layout == "fit":
        info = _fit_info(path)
    elif layout == "ptm":
        from btfbench.data.io.ptm import load_ptm

        fit = load_ptm(path)
        info = {"layout": "ptm", "model": fit.model_id, "views": len(fit.view_sampling), "lights": None,
                "height": fit.height, "width": fit.width, "channels": 3,
                "ptm_format": fit.record.get("ptm_format")}
    else:
        btf = open_btf(path, **({"allow_subset": True} if args.allow_subset and layout in ("ubo2003", "utia")
                                else {}))
        info = dict(btf.describe(), layout=layout)
        if layout == "native":
            from btfbench.data.io.native import verify_content

            if args.verify:
                verify_content(btf)
            info["content_hash_verified"] = bool(args.verify)
        info["content_hash"] = btf.content_hash
        if layout == "ubo2014":  # the file's own facts and btfbench's reading of them (linear RGB, cosine in)
            u = btf.meta["ubo2014"]
            info.update(format=u["format"], signature=u["signature"], colour_model=u["colour_model"],
                        components_per_channel=u["components"], scalar_bytes=u["scalar_bytes"],
                        cosine_in_file=u["cosine_in_file"], cosine_applied_on_read=u["cosine_applied_on_read"],
                        dynamic_range_reduction=u["dynamic_range_reduction"])
        if layout == "rti":  # one view, every image in RAM already: name the images whose light failed
            from btfbench.data.quality import photometric_outliers

            info["failed_light_images"] = [Path(btf.meta["images"][i]).name
                                           for i in photometric_outliers(btf).lights()]
    info["size_on_disk_bytes"] = _dir_size(path)
    if stale:
        info["stale_partial_output"] = [str(p) for p in stale]
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        width = max(len(k) for k in info)
        for k, v in info.items():
            print(f"{k:<{width}}  {v}")
    return 0
