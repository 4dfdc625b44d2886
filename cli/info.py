"""``btfbench info PATH [--json]``: describe a BTF data source (native, UBO2003, UTIA, RTI folder, .ptm).

Prints one ``key  value`` line per field of :meth:`btfbench.data.container.BTF.describe` (plus ``layout``,
``content_hash`` and ``size_on_disk_bytes``), or one JSON object with ``--json``; a ``.ptm`` file is described
from its fit (``model``, ``ptm_format``, ``lights`` None).
"""

from __future__ import annotations

HELP = "describe a BTF data source (native, UBO2003, UTIA, RTI folder, .ptm)"


def add_arguments(p) -> None:
    p.add_argument("path")
    p.add_argument("--json", action="store_true", help="print a JSON object")


def _dir_size(path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def run(args) -> int:
    import json
    from pathlib import Path

    from btfbench.data.io import detect_layout, open_btf

    path = Path(args.path)
    layout = detect_layout(path)
    if layout == "ptm":
        from btfbench.data.io.ptm import load_ptm

        fit = load_ptm(path)
        info = {"layout": "ptm", "model": fit.model_id, "views": len(fit.view_sampling), "lights": None,
                "height": fit.height, "width": fit.width, "channels": 3,
                "ptm_format": fit.record.get("ptm_format")}
    else:
        btf = open_btf(path)
        info = dict(btf.describe(), layout=layout)
        info["content_hash"] = btf.content_hash
    info["size_on_disk_bytes"] = _dir_size(path)
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        width = max(len(k) for k in info)
        for k, v in info.items():
            print(f"{k:<{width}}  {v}")
    return 0
