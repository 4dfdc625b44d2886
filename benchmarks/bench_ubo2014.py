"""A UBO2014 DFMF file: a fit straight from its factors, and its decode into the native store.

Writes a DFMF file of the requested size with btfbench's own writer (:func:`btfbench.data.io.ubo2014_write.
write_factors`, random half-precision factors, YUV colour model, cosine not in the data: the UBO2014
distribution's shape), then, each step optional:

* ``--fit pca`` (or ``raw``): fits the model through :func:`btfbench.fitting.driver.fit_btf` on the file as
  opened, i.e. from its factors (:mod:`btfbench.models.factor_fits`), and prints its wall time, fields/s, mean
  loss and the peak RSS of the process at that point (the fit runs first, so ``ru_maxrss`` is the fit's);
  ``--fit-reference`` also fits the decoded values (chunked texel rows, the path every non-linear file takes)
  and prints both losses and the time ratio;
* the decode of every view into one reused buffer (no store; one BLAS thread, as in the store pipeline): the
  decode's own cost;
* the decode into a native store (:func:`btfbench.data.io.ubo2014.stream_to_native`: decode, finiteness check,
  hash and write, pipelined), unless ``--no-store``.

``--reference`` also times the reference decode (:meth:`UBO2014Array.decode_reference`, btflib's step-by-step
order: channel products, inverse colour model, cosine, each over the whole view) in the same run: the decode-only
step alternates the two decoders view by view (so a change of machine load hits both alike) and checks that they
agree to float32 rounding; the store step runs the reference's store write (its decode, a finiteness pass, the
memory-mapped assignment, then the content hash over the finished store), then the fast one; it prints the
ratios fast / reference.

A "field" is one texel's value for one (view, light) pair (3 channels).  Two peaks: ``ru_maxrss`` of this
process, which counts the native store's memory-mapped pages it has touched (file-backed, reclaimable by the
kernel, so it grows with the store size), and the peak anonymous RSS (``RssAnon`` of ``/proc/self/status``,
sampled every 20 ms) of each step: the memory it holds itself.

    python benchmarks/bench_ubo2014.py                                   # small: 64^2 texels, 40 x 40 directions
    python benchmarks/bench_ubo2014.py --texels 128 --dome1 --reference  # 128^2 x 151 x 151 (4.5 GB store)
    python benchmarks/bench_ubo2014.py --texels 400 --dome1 --fit pca --no-decode  # fit at the full size
    python benchmarks/bench_ubo2014.py --texels 400 --dome1              # the full size (43.8 GB store)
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
    ap.add_argument("--fit", choices=["pca", "raw"], default=None, help="fit this model from the factors first")
    ap.add_argument("--pca-components", type=int, default=8, help="components of --fit pca")
    ap.add_argument("--fit-reference", action="store_true", help="also fit the decoded values (chunked path)")
    ap.add_argument("--reference", action="store_true",
                    help="also time the reference decode and its store write in the same run, print the ratios")
    ap.add_argument("--no-store", action="store_true", help="no native store (decode into a buffer only)")
    ap.add_argument("--no-decode", action="store_true", help="no decode steps (with --fit: the fit only)")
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
    if not (args.no_store or args.no_decode) and free < need * 1.05:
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
    try:
        if args.fit:
            _fit_steps(args, read_ubo2014(src), fields)
        if not args.no_decode:
            _decode_steps(args, src, scratch, fields, read_ubo2014, stream_to_native)
    finally:
        if not args.keep:
            src.unlink(missing_ok=True)
            if args.dir is None:
                shutil.rmtree(scratch, ignore_errors=True)
    return 0


class _Decoded:
    """The array of a UBO2014 BTF without its factor form: fits of it read decoded texel rows."""

    def __init__(self, array):
        self._array = array

    def __getattr__(self, name):
        if name == "linear_factors":
            raise AttributeError(name)
        return getattr(self._array, name)

    def __getitem__(self, key):
        return self._array[key]

    def __len__(self):
        return len(self._array)


def _fit_steps(args, btf, fields: int) -> None:
    from dataclasses import replace

    from btfbench.fitting.driver import fit_btf
    from btfbench.models import get_model

    model = get_model("pca", components=args.pca_components) if args.fit == "pca" else get_model("raw")
    rows = []
    cases = [("factors", btf)] + ([("decoded", replace(btf, data=_Decoded(btf.data)))] if args.fit_reference else [])
    for which, b in cases:
        t0 = time.perf_counter()
        with AnonPeak() as anon:
            fit = fit_btf(model, b)
        wall = time.perf_counter() - t0
        loss = float(np.mean(fit.stats["loss"], dtype=np.float64))
        rows.append([which, model.label, wall, fields / wall / 1e6, loss, anon.peak / 2**20,
                     resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20])
        print(f"fit {model.label} from {which}: {wall:.2f} s, {fields / wall / 1e6:.2f} M fields/s, mean loss "
              f"{loss:.6e}, peak anonymous RSS {anon.peak / 2**20:.2f} GiB, peak RSS so far "
              f"{rows[-1][-1]:.2f} GiB")
        del fit
    if len(rows) == 2:
        print(f"fit from factors / decoded fit: time {rows[0][2] / rows[1][2]:.3f}, mean loss "
              f"{rows[0][4]:.6e} vs {rows[1][4]:.6e} (relative difference {abs(rows[0][4] / rows[1][4] - 1):.2e})")
    harness.table("fit", ["input", "model", "s", "M fields/s", "mean loss", "anon peak GiB", "peak RSS GiB"], rows)


def _decode_steps(args, src, scratch: Path, fields: int, read_ubo2014, stream_to_native) -> None:
    rows = []
    from btfbench.data.blas import one_blas_thread

    btf = read_ubo2014(src)
    with AnonPeak() as anon, one_blas_thread():  # as in the store pipeline, for both decoders
        times, err = _decode_only(btf, args.reference)
    for which, t in times.items():
        rows.append([which, "decode (no store)", t, fields / t / 1e6, anon.peak / 1024])
    if err is not None:
        print(f"fast vs reference decode: max |difference| {err:.2e} of the largest value (float32 rounding)")
    if not args.no_store:
        for which in (["reference"] if args.reference else []) + ["fast"]:
            os.sync()
            btf = read_ubo2014(src)
            t0 = time.perf_counter()
            with AnonPeak() as anon:
                out = (stream_to_native if which == "fast" else _stream_reference)(btf, scratch / "bench.btfn",
                                                                                   overwrite=True)
            t = time.perf_counter() - t0
            rows.append([which, "decode + store + hash", t, fields / t / 1e6, anon.peak / 1024])
            if not args.keep:
                shutil.rmtree(out, ignore_errors=True)
    for r in rows:
        print(f"{r[0]:9s} {r[1]:22s} {r[2]:8.2f} s  {r[3]:6.2f} M fields/s  peak anonymous RSS {r[4]:.0f} MB")
    if args.reference:
        for step in ("decode (no store)", "decode + store + hash"):
            t = {r[0]: r[2] for r in rows if r[1] == step}
            if len(t) == 2:
                print(f"{step}: fast / reference time = {t['fast'] / t['reference']:.3f} "
                      f"({t['reference'] / t['fast']:.2f}x as fast)")
    harness.table("decode", ["path", "step", "s", "M fields/s", "anon peak MB"], rows)
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB (incl. store pages)")


def _decode_only(btf, reference: bool):
    """Seconds per decoder to decode every view into a reused buffer (no store), alternating view by view with
    ``reference``; and the largest |fast - reference| relative to the largest value (None without it)."""
    data = btf.data
    v_n, l_n, h, w, _ = data.shape
    idx = [np.arange(k) for k in (l_n, h, w)]
    buf = np.empty((1, l_n, h, w, 3), np.float32)
    times = {"reference": 0.0, "fast": 0.0} if reference else {"fast": 0.0}
    err = 0.0
    for v in range(v_n):
        t0 = time.perf_counter()
        data.decode([v], *idx, out=buf)
        times["fast"] += time.perf_counter() - t0
        if reference:
            t0 = time.perf_counter()
            ref = data.decode_reference([v], *idx)
            times["reference"] += time.perf_counter() - t0
            err = max(err, float(np.abs(buf - ref).max() / np.abs(ref).max()))
            del ref
    return times, (err if reference else None)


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
