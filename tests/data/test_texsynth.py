"""BTF texture synthesis (Tong et al. 2002 as in Meseth et al. 2003 sec. 6): index texture, memory, quality."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np
import pytest

from btfbench.data import texsynth as ts
from btfbench.cli import main as cli_main
from btfbench.data.container import BTF
from btfbench.data.directions import Sampling
from btfbench.data.errors import BTFFormatError
from btfbench.data.io import save_native
from btfbench.models.base import Model

VIEWS = Sampling(name="tiny-v", theta=[0.0, 30.0, 60.0], phi=[0.0, 90.0, 180.0])
LIGHTS = Sampling(name="tiny-l", theta=[0.0, 30.0, 45.0, 60.0], phi=[0.0, 0.0, 90.0, 180.0])


def random_btf(rng, size=24) -> BTF:
    return BTF(data=rng.random((3, 4, size, size, 3)).astype(np.float32), view_sampling=VIEWS,
               light_sampling=LIGHTS, name="random")


def periodic_btf(rng, period=4, tiles=6) -> BTF:
    """Appearance depends only on (y mod p, x mod p): p^2 distinct random appearance vectors."""
    pattern = rng.random((3, 4, period, period, 3)).astype(np.float32)
    return BTF(data=np.tile(pattern, (1, 1, tiles, tiles, 1)), view_sampling=VIEWS, light_sampling=LIGHTS,
               name="periodic")


def test_index_inside_sample_and_deterministic(rng):
    btf = random_btf(rng)
    a = ts.synthesize(btf, sample=12, size=(30, 40), seed=7, origin=(5, 9), dims=6, textons=16)
    b = ts.synthesize(btf, sample=12, size=(30, 40), seed=7, origin=(5, 9), dims=6, textons=16)
    c = ts.synthesize(btf, sample=12, size=(30, 40), seed=8, origin=(5, 9), dims=6, textons=16)
    assert a.index.shape == (30, 40, 2) and a.index.dtype == np.int16
    assert a.index.min() >= 0 and a.index.max() <= 11
    assert a.sample_origin == (5, 9) and a.sample_size == 12
    np.testing.assert_array_equal(a.index, b.index)
    assert not np.array_equal(a.index, c.index)


def test_periodic_texture_gives_a_seamless_tiling(rng):
    p = 4
    btf = periodic_btf(rng, period=p)
    t = ts.synthesize(btf, sample=16, size=(37, 45), seed=3, dims=8, textons=32)
    assert t.meta["n_textons"] == p * p  # one texton per distinct appearance vector
    idx = t.index.astype(np.int64)
    yy, xx = np.mgrid[0:37, 0:45]
    phase = ((idx[..., 0] - yy) % p, (idx[..., 1] - xx) % p)
    # Output = the pattern shifted by one global (dy, dx): the same phase offset everywhere.
    assert np.unique(phase[0]).size == 1 and np.unique(phase[1]).size == 1
    looked_up = ts.lookup(btf, t, 1, 2)
    dy, dx = int(phase[0][0, 0]), int(phase[1][0, 0])
    pattern = np.asarray(btf.data[1, 2, :p, :p])
    tiling = pattern[(yy + dy) % p, (xx + dx) % p]
    np.testing.assert_allclose(looked_up, tiling, atol=0.0)
    q = ts.quality_report(btf, t)
    assert q["continuation_error"] == pytest.approx(0.0, abs=1e-12)
    assert q["chi2"] < 0.02


def test_streamed_pca_matches_exact_svd(rng):
    n, d = 200, 90
    x = rng.standard_normal((n, 5)) @ rng.standard_normal((5, d)) * 3 + 0.01 * rng.standard_normal((n, d)) + 2.0
    blocks = [x[:, :40], x[:, 40:]]
    scores, explained, total = ts.streamed_pca(lambda: iter(blocks), m=5, seed=0)
    xc = x - x.mean(axis=0)
    s = np.linalg.svd(xc, compute_uv=False)
    np.testing.assert_allclose(total, float((xc ** 2).sum()), rtol=1e-10)
    np.testing.assert_allclose(explained, float((s[:5] ** 2).sum() / (s ** 2).sum()), rtol=1e-6)
    # Pairwise distances of the scores equal those of the projection on the exact top-5 subspace.
    _, _, vt = np.linalg.svd(xc, full_matrices=False)
    exact = xc @ vt[:5].T
    dist = lambda a: np.linalg.norm(a[:, None] - a[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(dist(scores), dist(exact), atol=1e-6 * dist(exact).max())


def test_the_sample_analysis_of_a_memmapped_store_equals_the_array(rng, tmp_path):
    """The sample crop of a store is read from its file (every light's image cut to the crop): the same textons."""
    from btfbench.data.io.native import load_native

    btf = random_btf(rng, size=20)
    back = load_native(save_native(btf, tmp_path / "r.btfn"))
    got = ts.analyse_sample(back, origin=(3, 5), size=12, dims=4, textons=6, seed=2)
    want = ts.analyse_sample(btf, origin=(3, 5), size=12, dims=4, textons=6, seed=2)
    np.testing.assert_array_equal(got.labels, want.labels)
    np.testing.assert_allclose(got.features, want.features, rtol=1e-12, atol=1e-12)


def test_kmeans_separates_clear_clusters(rng):
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    truth = np.repeat(np.arange(3), 50)
    pts = centres[truth] + 0.1 * rng.standard_normal((150, 2))
    c, labels = ts.kmeans(pts, 3, seed=0)
    # Labels are a permutation of the truth.
    assert all(np.unique(labels[truth == j]).size == 1 for j in range(3))
    assert np.unique(labels).size == 3
    np.testing.assert_allclose(np.sort(np.linalg.norm(c, axis=1)), [0.0, 10.0, 10.0], atol=0.1)


def test_non_wrapping_synthesis_keeps_neighbourhoods_inside_the_sample(rng):
    w, s = 2, 12
    t = ts.synthesize(random_btf(rng), sample=s, size=32, seed=1, dims=6, textons=16, half_width=w)
    # Every chosen source has its causal neighbourhood (rows y-w..y, columns x-w..x+w) inside the sample.
    assert t.index[..., 0].min() >= w
    assert t.index[..., 1].min() >= w and t.index[..., 1].max() <= s - 1 - w
    wrapped = ts.synthesize(random_btf(rng), sample=s, size=32, seed=1, dims=6, textons=16, half_width=w,
                            wrap=True)
    assert wrapped.index.min() >= 0 and wrapped.index.max() <= s - 1 and wrapped.meta["params"]["wrap"]


def test_coherence_sets_lead_with_self_and_skip_adjacent_positions(rng):
    analysis = ts.analyse_sample(random_btf(rng), size=12, dims=6, textons=16, seed=0)
    w = 2
    sets = ts.coherence_sets(analysis, k=5, half_width=w, wrap=True)
    assert sets.shape == (144, 5)
    np.testing.assert_array_equal(sets[:, 0], np.arange(144))
    sy, sx = np.divmod(sets, 12)
    dy = np.abs(sy[:, 1:] - sy[:, :1])
    dx = np.abs(sx[:, 1:] - sx[:, :1])
    far = (np.minimum(dy, 12 - dy) > w) | (np.minimum(dx, 12 - dx) > w)
    assert far.all()


def test_histogram_and_reuse_penalties_counter_garbage_growth(rng):
    # Sample: a small flat patch in a noisy texture.  Plain greedy matching lets the flat texton (which matches
    # itself at zero cost) spread; the histogram penalty keeps its share close to the sample's.
    data = rng.random((2, 3, 20, 20, 3)).astype(np.float32)
    data[:, :, 4:10, 4:10] = 0.5
    btf = BTF(data=data, view_sampling=Sampling(name="v", theta=[0.0, 40.0], phi=[0.0, 0.0]),
              light_sampling=Sampling(name="l", theta=[0.0, 30.0, 60.0], phi=[0.0, 90.0, 180.0]))
    flat_share = {}
    for weights in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)):
        t = ts.synthesize(btf, sample=20, size=64, seed=0, dims=6, textons=24, histogram_weight=weights[0],
                          reuse_weight=weights[1])
        y, x = t.index[..., 0], t.index[..., 1]
        flat_share[weights] = float(np.mean((y >= 4) & (y < 10) & (x >= 4) & (x < 10)))
    # Measured (seed 12345): 0.86 without penalties, 0.26 texton, 0.22 reuse, 0.18 both; the sample: 0.09.
    assert flat_share[0.0, 0.0] > 0.6, flat_share
    assert max(flat_share[1.0, 0.0], flat_share[0.0, 1.0], flat_share[1.0, 1.0]) < 0.4, flat_share


def test_causal_offsets_are_causal():
    offs = ts.causal_offsets(2)
    assert len(offs) == 2 * 4 + 2 * 2
    assert all(dy < 0 or (dy == 0 and dx < 0) for dy, dx in offs)
    # The wavefront number t = x + (w + 1) y of every neighbour is smaller (the vectorisation's premise).
    assert np.all(offs[:, 1] + 3 * offs[:, 0] < 0)


@dataclasses.dataclass(frozen=True)
class _DummyModel(Model):
    id: ClassVar[str] = "dummy-texsynth"
    per_view: ClassVar[bool] = True
    citation: ClassVar[str] = "test only"

    def param_shapes(self, n_lights):
        return {"p": (2, 4)}

    def evaluate(self, params, light, view):
        raise NotImplementedError


def test_memory_report_exact_arithmetic():
    m = ts.memory_report(_DummyModel(), 256, 256, n_views=81, n_lights=81, sample=64, dtype="float32")
    per_texel = (8 + 3) * 4 * 81  # 2x4 params + 3 colour floats, 81 fields, float32
    assert m["full_bytes"] == 256 * 256 * per_texel
    assert m["sample_bytes"] == 64 * 64 * per_texel
    assert m["index_bytes"] == 256 * 256 * 2 * 2
    assert m["synthesis_bytes"] == 64 * 64 * per_texel + 256 * 256 * 4
    assert m["reduction"] == pytest.approx(m["full_bytes"] / m["synthesis_bytes"], rel=1e-15)
    half = ts.memory_report(_DummyModel(), 256, 256, sample=64, dtype="float16")
    assert half["sample_bytes"] * 2 == m["sample_bytes"] and half["index_bytes"] == m["index_bytes"]


def test_save_load_roundtrip_and_rejections(tmp_path, rng):
    good = ts.TextureIndex(index=rng.integers(0, 8, size=(5, 6, 2)), sample_origin=(1, 2), sample_size=8,
                           meta={"seed": 3})
    path = ts.save_index(good, tmp_path / "idx.npz")
    back = ts.load_index(path)
    np.testing.assert_array_equal(back.index, good.index)
    assert back.index.dtype == np.int16 and back.sample_origin == (1, 2) and back.sample_size == 8
    assert back.meta["seed"] == 3 and back.meta["format"] == ts.INDEX_FORMAT
    with pytest.raises(FileExistsError):
        ts.save_index(good, path)

    bad = tmp_path / "bad.npz"
    np.savez(bad, index=np.full((4, 4, 2), 8, dtype=np.int16), sample_origin=np.array([0, 0]),
             sample_size=np.array(8), meta=np.array('{"format": "btfbench-index"}'))
    with pytest.raises(BTFFormatError, match="bad.npz.*outside the sample"):
        ts.load_index(bad)
    shape = tmp_path / "shape.npz"
    np.savez(shape, index=np.zeros((4, 4, 3), dtype=np.int16), sample_origin=np.array([0, 0]),
             sample_size=np.array(8), meta=np.array('{"format": "btfbench-index"}'))
    with pytest.raises(BTFFormatError, match=r"shape.npz.*\[H, W, 2\]"):
        ts.load_index(shape)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(BTFFormatError, match="junk.npz"):
        ts.load_index(junk)
    with pytest.raises(BTFFormatError, match="missing.npz"):
        ts.load_index(tmp_path / "missing.npz")


def test_cli_writes_and_refuses_to_overwrite(tmp_path, rng, capsys):
    data = tmp_path / "btf"
    save_native(random_btf(rng, size=12), data)
    out = tmp_path / "index.npz"
    argv = ["synthesize", str(data), "--sample", "8", "--size", "20", "--seed", "2", "--origin", "2,3",
            "--textons", "12", "-o", str(out)]
    assert cli_main(argv) == 0
    first = ts.load_index(out)
    assert first.index.shape == (20, 20, 2) and first.sample_size == 8 and first.meta["seed"] == 2
    assert first.sample_origin == (2, 3) and first.meta["params"]["textons"] == 12
    assert first.meta["source_hash"].startswith("sha256:")
    mtime = out.stat().st_mtime_ns
    assert cli_main(argv) == 2
    assert "already exists" in capsys.readouterr().err
    assert out.stat().st_mtime_ns == mtime
    assert cli_main(argv + ["--force"]) == 0
    np.testing.assert_array_equal(ts.load_index(out).index, first.index)


def test_quality_measures_on_known_images(rng):
    # A horizontal stripe image: one orientation, coherence ~1; isotropic noise: coherence ~0.
    yy, xx = np.mgrid[0:48, 0:48]
    stripes = np.sin(2 * np.pi * yy / 6.0)
    o = ts.orientation_coherence(stripes)
    assert o["coherence"] > 0.95
    assert abs(abs(o["angle_deg"]) - 90.0) < 1.0  # gradient along y
    assert ts.orientation_coherence(rng.random((64, 64)))["coherence"] < 0.1
    img = rng.random((16, 16))
    assert ts.histogram_distance(img, img)["chi2"] == 0.0
    assert ts.histogram_distance(img, img + 0.5)["chi2"] > 0.5
    # Identity index: no seams at all.
    ident = np.stack(np.mgrid[0:16, 0:16], axis=-1)
    s = ts.seam_statistics(img[None], ident)
    assert s["seam_fraction"] == 0.0 and s["pairs"] == 2 * 16 * 15


def test_figure6_writes_png(tmp_path, rng):
    btf = random_btf(rng, size=16)
    t = ts.synthesize(btf, sample=8, size=24, seed=0, dims=4, textons=8)
    from btfbench.experiments.texsynth_figure import figure6

    path = figure6(btf, t, [(0, 0), (2, 3)], tmp_path / "fig6.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_synthetic_corduroy_index_is_valid():
    from btfbench.data.synthetic import generate

    btf = generate("corduroy", texels=32, sampling="ubo2003", seed=0)
    sub = btf.subset(views=[0, 20, 40], lights=[0, 10, 30, 60])
    t = ts.synthesize(sub, sample=24, size=48, seed=0, dims=8, textons=32)
    assert t.index.min() >= 0 and t.index.max() < 24
    q = ts.quality_report(sub, t)
    assert 0.0 <= q["coherence_synth"] <= 1.0 and q["chi2"] < 0.5
