"""``btfbench verify PATH [--json]``: check a native store's data against the content hash its sidecar records.

Recomputes :func:`btfbench.data.container.content_hash` over ``data.npy`` (streamed, SHA-256, about 1 s per GB
plus the read) and compares it with ``meta.json``'s ``content_hash`` (:func:`btfbench.data.io.native.
verify_content`).  A match prints one line (or a JSON object with ``--json``) and exits 0; a mismatch is one
error line and exit code 2 (:mod:`btfbench.cli`).  Only native stores record a hash: other sources are refused.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from btfbench.data.errors import BTFFormatError

# btfbench.data.io (numpy) is imported inside run(): `btfbench verify --help` imports no numpy.

HELP = "check a native store's data against its recorded content hash"

__all__ = ["HELP", "add_arguments", "run"]


def add_arguments(p) -> None:
    p.add_argument("path", help="a native BTF store (a folder with data.npy and meta.json)")
    p.add_argument("--json", action="store_true", help="print a JSON object")


def run(args) -> int:
    from btfbench.data.io import detect_layout
    from btfbench.data.io.native import load_native, recorded_hash, verify_content

    path = Path(args.path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: does not exist")
    layout = detect_layout(path)
    if layout != "native":
        raise BTFFormatError(path, f"a {layout} source records no content hash (only native stores can be verified)")
    btf = load_native(path)
    if recorded_hash(btf) is None:
        raise BTFFormatError(path / "meta.json", "the sidecar records no content_hash")
    t0 = time.perf_counter()
    digest = verify_content(btf)
    seconds = time.perf_counter() - t0
    nbytes = int(btf.data.nbytes)
    if args.json:
        print(json.dumps({"path": str(path), "ok": True, "content_hash": digest, "bytes": nbytes,
                          "seconds": round(seconds, 3)}, indent=1))
    else:
        print(f"{path}: ok, {digest} ({nbytes / 1e6:.1f} MB hashed in {seconds:.2f} s)")
    return 0
