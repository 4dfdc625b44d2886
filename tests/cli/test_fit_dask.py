"""``btfbench fit --workers N`` / ``--scheduler ADDRESS`` through :func:`btfbench.cli.main`: the same fit as without,
the parts folder removed afterwards, one clear error for an unreachable scheduler."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("distributed")

from btfbench.cli import main  # noqa: E402
from btfbench.data import synthetic  # noqa: E402
from btfbench.data.fit import Fit  # noqa: E402
from btfbench.data.io import save_native  # noqa: E402


@pytest.fixture
def store(tmp_path):
    path = tmp_path / "small.btfn"
    save_native(synthetic.generate("klobe", texels=8, seed=3).subset(views=[0, 5, 20]), path)
    return path


@pytest.mark.parametrize("model_argv, tiles", [(["--model", "ptm"], 4), (["--model", "pca", "--components", "2"], 1)])
def test_fit_on_two_workers_equals_one_process(store, tmp_path, capsys, model_argv, tiles):
    """ptm: 4 tiles of 16 texels; pca couples its texels (shared basis): one task."""
    common = ["fit", str(store), *model_argv, "--chunk-texels", "16"]
    assert main([*common, "-o", str(tmp_path / "one"), "--quiet"]) == 0
    assert main([*common, "--workers", "2", "-o", str(tmp_path / "two")]) == 0
    out = capsys.readouterr().out
    assert "Dask: LocalCluster of 2 worker(s)" in out and "wrote" in out
    one, two = Fit.load(tmp_path / "one"), Fit.load(tmp_path / "two")
    for name in one.params:
        assert np.array_equal(one.params[name], two.params[name]), name
    for name in one.stats:
        assert np.array_equal(one.stats[name], two.stats[name]), name
    assert two.record["tiles"]["count"] == tiles
    assert not (tmp_path / "two.parts").exists()


def test_unreachable_scheduler_exits_with_one_line(store, tmp_path, capsys):
    t0 = time.perf_counter()
    code = main(["fit", str(store), "--model", "ptm", "--scheduler", "tcp://127.0.0.1:9", "-o", str(tmp_path / "f")])
    assert code == 3 and time.perf_counter() - t0 < 15
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in err[0]
    assert not (tmp_path / "f").exists()


def test_workers_and_scheduler_are_exclusive(store, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # argparse's usage error
        main(["fit", str(store), "--model", "ptm", "--workers", "2", "--scheduler", "tcp://127.0.0.1:9",
              "-o", str(tmp_path / "f")])
    assert exc.value.code == 2
    assert "not allowed with argument --workers" in capsys.readouterr().err
