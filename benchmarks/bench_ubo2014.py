"""Decode a UBO2014 DFMF file into the native store: decode time, fields/s and peak RSS.

Writes a DFMF file of the requested size with btfbench's own writer (:func:`btfbench.data.io.ubo2014_write.
write_factors`, random half-precision factors, YUV colour model: the UBO2014 distribution's shape), then
streams it view by view into a native store (:func:`btfbench.data.io.ubo2014.stream_to_native`) and prints::

    texels, views x lights, components, file MB, store GB, write s, decode s, fields/s, peak RSS MB

A "field" is one texel's value for one (view, light) pair (3 channels).  Two peaks: ``ru_maxrss`` of this
process, which counts the native store's memory-mapped pages it has touched (file-backed, reclaimable by the
kernel, so it grows with the store size), and the peak anonymous RSS (``RssAnon`` of ``/proc/self/status``,
sampled every 20 ms): the memory the decode itself holds (the target for the full case is <= 4 GiB).  No baseline ratio: there is no other UBO2014 decoder in
btfbench to compare with.

    python benchmarks/bench_ubo2014.py                       # small: 64^2 texels, 40 x 40 directions
    python benchmarks/bench_ubo2014.py --texels 128 --dome1  # 128^2 x 151 x 151 (4.5 GB store)
    python benchmarks/bench_ubo2014.py --texels 400 --dome1  # the full UBO2014 size (43.8 GB store)
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import harness  # noqa: E402  (machine, versions, peak RSS, --json)


def _rss_anon_kb() -> int:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("RssAnon:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


class AnonPeak:
    """Peak ``RssAnon`` (kB) sampled in a background thread while the ``with`` block runs."""

    def __enter__(self):
        self.peak, self._stop = _rss_anon_kb(), threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self):
        while not self._stop.wait(0.02):
            self.peak = max(self.peak, _rss_anon_kb())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_anon_kb())
        return False


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--texels", type=int, default=64, help="texture side (W = H)")
    ap.add_argument("--dome1", action="store_true", help="151 x 151 Dome 1 directions (else --directions)")
    ap.add_argument("--directions", type=int, default=40, help="views = lights count without --dome1")
    ap.add_argument("--components", type=int, nargs=3, default=[32, 16, 16], help="components per channel (Y U V)")
    ap.add_argument("--dir", default=None, help="scratch folder (default: a temporary folder, removed at the end)")
    ap.add_argument("--keep", action="store_true", help="keep the scratch files")
    ap.add_argument("--reference", action="store_true",
                    help="also time the reference decode (UBO2014Array.decode_reference, the step-by-step decode) "
                         "and its store write, in the same run, and print the ratio")
    ap.add_argument("--no-store", action="store_true", help="time the decode only (no native store written)")
    args = ap.parse_args(argv)

    from btfbench.data.directions import Sampling, ubo2014
    from btfbench.data.io.ubo2014 import read_ubo2014, stream_to_native
    from btfbench.data.io.ubo2014_write import write_factors

    dome = ubo2014()
    if args.dome1:
        views = lights = dome
    else:
        idx = np.linspace(0, len(dome) - 1, args.directions).round().astype(int)
        views = lights = Sampling("sub", dome.theta[idx], dome.phi[idx])
    n, w = len(views), args.texels
    scratch = Path(args.dir or tempfile.mkdtemp(prefix="bench_ubo2014_"))
    scratch.mkdir(parents=True, exist_ok=True)
    need = n * n * w * w * 3 * 4
    free = shutil.disk_usage(scratch).free
    if free < need * 1.05:
        raise SystemExit(f"{scratch}: the store needs {need / 1e9:.1f} GB, {free / 1e9:.1f} GB free")
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    factors = []
    for c, k in enumerate(args.components):
        u = rng.normal(0, 1 / np.sqrt(k), (n * n, k)).astype(np.float32)
        sxv = rng.normal(0, 0.05, (w * w, k)).astype(np.float32)
        if c == 0:
            u[:, 0], sxv[:, 0] = 1.0, 0.4  # a positive mean luminance
        factors.append((None, u, sxv))
    src = write_factors(scratch / "bench.btf", views, lights, w, w, factors, colour_model=1, scalar_size=2,
                        cosine_in_data=False, overwrite=True)
    t_write = time.perf_counter() - t0
    del factors
    fields = n * n * w * w
    print(f"texels {w}x{w}, {n} views x {n} lights, components {args.components}, "
          f"file {src.stat().st_size / 1e6:.1f} MB, store {need / 1e9:.2f} GB, file written in {t_write:.2f} s")
    rows = []
    paths = (["reference"] if args.reference else []) + ["fast"]
    for which in paths:
        btf = read_ubo2014(src)
        with AnonPeak() as anon:
            t_dec = _decode_only(btf, which)
        rows.append({"path": which, "step": "decode (no store)", "s": t_dec, "M fields/s": fields / t_dec / 1e6,
                     "anon peak MB": anon.peak / 1024})
        if args.no_store:
            continue
        os.sync()
        btf = read_ubo2014(src)
        t0 = time.perf_counter()
        with AnonPeak() as anon:
            out = (stream_to_native if which == "fast" else _stream_reference)(btf, scratch / "bench.btfn",
                                                                               overwrite=True)
        t_store = time.perf_counter() - t0
        rows.append({"path": which, "step": "decode + store + hash", "s": t_store,
                     "M fields/s": fields / t_store / 1e6, "anon peak MB": anon.peak / 1024})
        if not args.keep:
            shutil.rmtree(out, ignore_errors=True)
        os.sync()
    for r in rows:
        print(f"{r['path']:9s} {r['step']:22s} {r['s']:8.2f} s  {r['M fields/s']:6.2f} M fields/s  "
              f"peak anonymous RSS {r['anon peak MB']:.0f} MB")
    if args.reference:
        for step in ("decode (no store)", "decode + store + hash"):
            ref = [r["s"] for r in rows if r["path"] == "reference" and r["step"] == step]
            new = [r["s"] for r in rows if r["path"] == "fast" and r["step"] == step]
            if ref and new:
                print(f"{step}: fast / reference time = {new[0] / ref[0]:.3f} ({ref[0] / new[0]:.2f}x as fast)")
    cols = ["path", "step", "s", "M fields/s", "anon peak MB"]
    harness.table("decode", cols, [[r[c] for c in cols] for r in rows])
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB (incl. store pages)")
    if not args.keep:
        src.unlink(missing_ok=True)
        if args.dir is None:
            shutil.rmtree(scratch, ignore_errors=True)
    return 0


def _decode_only(btf, which: str) -> float:
    """Seconds to decode every view into one reused buffer (no store): the decode's own cost."""
    data = btf.data
    v_n, l_n, h, w, _ = data.shape
    idx = [np.arange(k) for k in (l_n, h, w)]
    buf = np.empty((1, l_n, h, w, 3), np.float32)
    t0 = time.perf_counter()
    for v in range(v_n):
        if which == "fast":
            data.decode([v], *idx, out=buf)
        else:
            buf[...] = data.decode_reference([v], *idx)
    return time.perf_counter() - t0


def _stream_reference(btf, path, overwrite=False):
    """The store write as it was before the fast decode: the reference decode of each view, a finiteness check,
    the memory-mapped assignment, then the content hash read back from the finished store."""
    from btfbench.data.io.native import NativeWriter

    data = btf.data
    v_n, l_n, h, w, _ = data.shape
    idx = [np.arange(k) for k in (l_n, h, w)]
    with NativeWriter(path, data.shape, btf.view_sampling, btf.light_sampling, btf.name, meta=dict(btf.meta),
                      overwrite=overwrite) as wr:
        for v in range(v_n):
            block = np.asarray(data.decode_reference([v], *idx)[0], dtype=np.float32)
            if not np.isfinite(block).all():
                raise SystemExit(f"view {v} decodes to non-finite values")
            wr.data[v] = block
    return Path(path)


if __name__ == "__main__":
    harness.run(main, "bench_ubo2014")
