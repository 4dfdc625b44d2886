"""``btfbench run --materials`` (a run restricted to some of a config's materials) and materials too large to
render in memory (the paper's 256^2), which the runner streams into its cache."""

import numpy as np
import pytest

import btfbench.data.synthetic as synthetic

from btfbench.cli import main
from btfbench.experiments.config import load_config
from btfbench.experiments.runner import run, select_materials


def test_select_keeps_the_named_materials_in_the_configs_order():
    cfg = load_config("quick")
    assert select_materials(cfg, ["proposte", "corduroy", "proposte"]) == ("proposte", "corduroy")
    assert [m.name for m in cfg.materials] == ["corduroy", "proposte"]
    cfg = load_config("quick")
    assert select_materials(cfg, None) is None
    assert [m.name for m in cfg.materials] == ["corduroy", "knitted_wool", "proposte"]


@pytest.mark.parametrize("names, expected", [(["corduroy", "velvet"], "no material 'velvet'"),
                                             ([], "no material named")])
def test_select_refuses_a_name_the_config_lacks(names, expected):
    with pytest.raises(ValueError, match=expected) as err:
        select_materials(load_config("quick"), names)
    assert "quick.toml" in str(err.value) and "corduroy, knitted_wool, proposte" in str(err.value)


def test_cli_refuses_an_unknown_material_before_running(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", "quick", "--materials", "velvet", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no material 'velvet'" in err and "Traceback" not in err
    assert not out.exists()


def test_run_on_one_material(tmp_path):
    out = tmp_path / "one"
    ctx = run("quick", out=out, materials_override={"texels": 8}, models_filter=["ptm"], sections=("table1",),
              materials=["knitted_wool"])
    assert list(ctx.materials) == ["knitted_wool"]
    assert [e.material for e in ctx.entries] == ["knitted_wool"]
    report = (out / "REPORT.md").read_text()
    assert "--materials knitted_wool" in report
    assert "corduroy" not in (out / "table1.csv").read_text()


def test_a_material_too_large_for_memory_is_streamed_into_the_cache(tmp_path, monkeypatch):
    """The runner renders a material above ``MAX_IN_MEMORY_TEXELS`` with ``generate_to`` (the paper's 256^2 failed
    with "does not fit in memory" before): the same values, content hash and meta as the in-memory rendering, and
    the run goes on from the memory-mapped store."""
    small = run("quick", out=tmp_path / "memory", materials_override={"texels": 8}, models_filter=["ptm"],
                sections=("table1",), materials=["corduroy"])
    calls = []
    real = synthetic.generate_to

    def spy(*args, **kwargs):
        calls.append(args[1])
        return real(*args, **kwargs)

    monkeypatch.setattr(synthetic, "MAX_IN_MEMORY_TEXELS", 4)
    monkeypatch.setattr(synthetic, "generate_to", spy)
    big = run("quick", out=tmp_path / "streamed", materials_override={"texels": 8}, models_filter=["ptm"],
              sections=("table1",), materials=["corduroy"])
    assert calls == ["corduroy"]
    a, b = small.materials["corduroy"], big.materials["corduroy"]
    assert isinstance(b.data, np.memmap)
    assert b.content_hash == a.content_hash and b.name == a.name == "corduroy"
    np.testing.assert_array_equal(np.asarray(b.data), np.asarray(a.data))
    assert big.entries[0].score["mean_abs_luminance_error"] == small.entries[0].score["mean_abs_luminance_error"]
