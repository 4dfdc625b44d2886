"""``btfbench run`` checks the whole config before any work: sections, keys, types, ranges, paths, models."""

from __future__ import annotations

import pytest

from .conftest import assert_one_error, run_cli

BASE = '''name = "t"
[materials.a]
synthetic = "flat"
texels = 8

[[models]]
id = "ptm"
'''


@pytest.mark.parametrize("extra, fragment", [
    ('[stability]\nbogus = 1\n', "[stability]: unknown keys ['bogus']"),
    ('[fit]\nmax_iter = "fifty"\n', "[fit] max_iter: expected an integer, got 'fifty'"),
    ('[fit]\nmax_itr = 5\n', "[fit]: unknown keys ['max_itr']"),
    ('[fit]\ntol = -1.0\n', "[fit] tol: must be > 0"),
    ('[renders]\nsize = 0\n', "[renders] size: 0 lies outside"),
    ('[renders]\nview = [95, 0]\n', "[renders] view: theta 95"),
    ('[renders]\nscenes = ["cube"]\n', "[renders] scenes"),
    ('[real_data]\nenabled = "yes"\n', "[real_data] enabled: expected true or false"),
    ('[real_data]\nmodels = [{ id = "klobe", lobbes = 2 }]\n', "lobbes"),
    ('[budget]\ndelta_e2000 = "1"\n', "[budget] delta_e2000: expected a number"),
    ('[[models]]\nid = "klobe"\nlobbes = 2\n', "lobbes"),
    ('[materials.b]\npath = "/no/such/btf"\n', "[materials.b] path: /no/such/btf does not exist"),
    ('[materials.c]\nsynthetic = "velvet"\n', "unknown material 'velvet'"),
    ('[materials.d]\nsynthetic = "flat"\ntexels = "16"\n', "[materials.d] texels: expected an integer"),
])
def test_bad_config_fails_before_any_work(tmp_path, capsys, monkeypatch, extra, fragment):
    import btfbench.data.synthetic as synthetic

    def no_work(*a, **k):
        raise AssertionError("data generated before the config was checked")

    monkeypatch.setattr(synthetic, "generate", no_work)
    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE + extra)
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, "run", cfg, "--out", out)
    assert code == 2
    assert_one_error(err, "run", "c.toml", fragment)
    assert not out.exists()


@pytest.mark.parametrize("name", ["quick", "table1"])
def test_shipped_configs_pass_the_checks(name):
    from btfbench.experiments.config import load_config

    assert load_config(name).models
