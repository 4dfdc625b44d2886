import pytest

from btfbench.data.errors import BTFFormatError
from btfbench.experiments.config import load_config


@pytest.mark.parametrize("name", ["quick", "table1"])
def test_shipped_configs_load(name):
    cfg = load_config(name)
    assert {m.name for m in cfg.materials} == {"corduroy", "knitted_wool", "proposte"}
    labels = [m.label for m in cfg.models]
    for required in ("lafortune(lobes=2)", "ptm", "klobe(lobes=2)", "raw"):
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
