import pytest

from btfbench.data.errors import BTFFormatError
from btfbench.experiments.config import CONFIG_DIR, load_config


@pytest.mark.parametrize("name", ["quick", "table1", "paper"])
def test_shipped_configs_load(name):
    cfg = load_config(name)
    if name == "paper":  # the paper's three materials at its size, its models plus PCA-8 and neural
        assert {m.texels for m in cfg.materials} == {256}
        assert [m.label for m in cfg.models] == ["lafortune(lobes=2)", "ptm", "klobe(lobes=2)", "pca(components=8)",
                                                 "neural(hidden=64,latent=32,steps=24000)"]
        assert cfg.table1_models == load_config("table1").table1_models
    clean = {"corduroy", "knitted_wool", "proposte"}
    assert {m.name for m in cfg.materials if not m.measured} == clean
    measured = {m.name: m for m in cfg.materials if m.measured}
    if name in ("quick", "paper"):
        assert measured == {}  # quick stays fast; paper leaves the captures to table1 (64^2)
    else:  # Table 1 side by side: every material also as a measured-like capture of the same rendering
        assert {m.synthetic for m in measured.values()} == clean
        for m in measured.values():
            twin = next(c for c in cfg.materials if c.name == m.synthetic)
            assert (m.texels, m.seed, m.sampling) == (twin.texels, twin.seed, twin.sampling)
            assert m.measured_settings() is not None and m.key() != twin.key()
    labels = [m.label for m in cfg.models]
    for required in ("lafortune(lobes=2)", "ptm", "klobe(lobes=2)") + (() if name == "paper" else ("raw",)):
        assert required in labels
    assert len(set(labels)) == len(labels)


def test_unknown_keys_are_errors(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('name = "x"\ntypo = 1\n[materials.a]\nsynthetic = "flat"\n[[models]]\nid = "ptm"\n')
    with pytest.raises(BTFFormatError, match="typo"):
        load_config(p)
    p.write_text('[materials.a]\nsynthetic = "flat"\ntexel = 8\n[[models]]\nid = "ptm"\n')
    with pytest.raises(BTFFormatError, match="texel"):
        load_config(p)


def test_material_needs_exactly_one_source(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[materials.a]\nsynthetic = "flat"\npath = "/x"\n[[models]]\nid = "ptm"\n')
    with pytest.raises(BTFFormatError, match="exactly one"):
        load_config(p)


def test_missing_config_names_known_ones():
    with pytest.raises(FileNotFoundError, match="quick"):
        load_config("no_such_config")


def test_plugins_are_registered_and_every_model_is_checked_before_any_work(tmp_path):
    p = tmp_path / "plugin.toml"
    body = '[materials.a]\nsynthetic = "flat"\ntexels = 4\n[[models]]\nid = "hsh"\norder = {order}\n'
    p.write_text('plugins = ["btfbench_hsh:HSH"]\n' + body.format(order=2))
    cfg = load_config(p)  # tests/conftest.py put examples/hsh-plugin on sys.path
    assert cfg.plugins == ["btfbench_hsh:HSH"] and cfg.models[0].options == {"order": 2}
    p.write_text('plugins = ["btfbench_hsh:HSH"]\n' + body.format(order=7))
    with pytest.raises(BTFFormatError, match=r"hsh\(order=7\).*order must be 2 or 3"):
        load_config(p)
    p.write_text('plugins = ["no_such_pkg_xyz:Model"]\n' + body.format(order=2))
    with pytest.raises(BTFFormatError, match="no_such_pkg_xyz"):
        load_config(p)
    p.write_text('[materials.a]\nsynthetic = "flat"\n[[models]]\nid = "no_such_model"\n')
    with pytest.raises(BTFFormatError, match="unknown model 'no_such_model'"):
        load_config(p)


@pytest.mark.parametrize("value, fragment", [
    ("{ jpeg_quality = 101 }", "[materials.a] measured: jpeg_quality: 101 lies outside [0, 100]"),
    ("{ photon = 3.0 }", "[materials.a] measured: unknown keys ['photon']"),
    ('"yes"', "[materials.a] measured: expected true, false or a table"),
    ('{ registration_per = "pixel" }', "measured: registration_per: 'pixel' is not one of"),
    ("{ exposure = 0.0 }", "measured: exposure: 0.0 lies outside"),
])
def test_measured_material_values_are_checked(tmp_path, value, fragment):
    p = tmp_path / "bad.toml"
    p.write_text(f'[materials.a]\nsynthetic = "corduroy"\ntexels = 8\nmeasured = {value}\n[[models]]\nid = "ptm"\n')
    with pytest.raises(BTFFormatError) as info:
        load_config(p)
    assert fragment in str(info.value) and str(p) in str(info.value) and "\n" not in str(info.value)


def test_measured_material_needs_a_synthetic_source_and_keys_its_cache(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(f'[materials.a]\npath = "{tmp_path}"\nmeasured = true\n[[models]]\nid = "ptm"\n')
    with pytest.raises(BTFFormatError, match="made from a synthetic material"):
        load_config(p)
    p.write_text('[materials.a]\nsynthetic = "corduroy"\nmeasured = { jpeg_quality = 90 }\n'
                 '[materials.b]\nsynthetic = "corduroy"\nmeasured = true\n'
                 '[materials.c]\nsynthetic = "corduroy"\nmeasured = false\n'
                 '[materials.d]\nsynthetic = "corduroy"\n[[models]]\nid = "ptm"\n')
    a, b, c, d = load_config(p).materials
    assert a.measured_settings().jpeg_quality == 90 and b.measured_settings().jpeg_quality == 75
    assert c.measured_settings() is None and c.key() == d.key() and "measured" not in d.key()
    assert len({str(a.key()), str(b.key()), str(d.key())}) == 3  # each capture has its own cache entry


def test_fit_section_reaches_the_lm_and_driver_options(tmp_path):
    """``[fit]`` keys of the LM lanes and the fit threads end up where they belong (they used to reach
    ``FitOptions`` as unknown keyword arguments)."""
    from btfbench.experiments.context import RunContext
    from btfbench.experiments.services import fit_options

    text = (CONFIG_DIR / "quick.toml").read_text().replace(
        "[fit]\nmax_iter = 50", "[fit]\nmax_iter = 50\nlanes = 256\ncompact_every = 2\nthreads = 1")
    (tmp_path / "c.toml").write_text(text)
    options = fit_options(RunContext(config=load_config(tmp_path / "c.toml"), store=None, out=tmp_path, quick=True))
    assert (options.threads, options.lm.lanes, options.lm.compact_every, options.lm.max_iter) == (1, 256, 2, 50)
    (tmp_path / "bad.toml").write_text(text.replace("threads = 1", "threads = -1"))
    with pytest.raises(BTFFormatError, match="threads"):
        load_config(tmp_path / "bad.toml")
