"""The report's neural training curves: one line and one table row per neural fit, nothing without one."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from btfbench.experiments.config import ModelSpec
from btfbench.experiments.neural_training import curve_steps, neural_training, neural_training_section


def _ctx(tmp_path: Path, entries, materials):
    figures = {}

    def add_figure(section, path):
        figures.setdefault(section, []).append(Path(path).relative_to(tmp_path).as_posix())

    ctx = SimpleNamespace(entries=entries, materials=materials, out=tmp_path, figures=figures,
                          add_figure=add_figure, results=SimpleNamespace(neural_training=None))
    return ctx


@pytest.fixture(scope="module")
def trained():
    from btfbench.data import synthetic
    from btfbench.fitting.driver import fit_btf
    from btfbench.models import get_model

    btf = synthetic.generate("corduroy", texels=8, seed=0)
    return btf, fit_btf(get_model("neural", steps=192, batch=1024), btf)


def test_curves_and_table_of_every_neural_fit(tmp_path, trained):
    btf, fit = trained
    spec = ModelSpec("neural", {"steps": 192, "batch": 1024})
    other = SimpleNamespace(material="corduroy", spec=ModelSpec("ptm", {}), fit=SimpleNamespace(record={}))
    entry = SimpleNamespace(material="corduroy", spec=spec, fit=fit)
    ctx = _ctx(tmp_path, [other, entry], {"corduroy": btf})
    result = neural_training(ctx)
    training = fit.record["training"]
    t = result.table
    assert list(t["model"]) == [spec.label] and list(t["material"]) == ["corduroy"]   # PTM left out
    assert t.loc[0, "steps"] == 192 and t.loc[0, "batch"] == 1024
    assert t.loc[0, "first_window_mse"] == training["loss_curve"][0]
    assert t.loc[0, "last_window_mse"] == training["loss_curve"][-1]
    assert t.loc[0, "final_train_mse"] == training["final_train_mse"]
    fitted = btf.n_views * btf.n_lights * btf.height * btf.width
    assert abs(t.loc[0, "passes_over_samples"] - training["samples"] / fitted) < 1e-12
    assert t.loc[0, "last_window_mse"] < t.loc[0, "first_window_mse"]          # the loss falls as it trains
    assert (tmp_path / "neural_training.png").stat().st_size > 1000
    assert (tmp_path / "neural_training.csv").is_file()
    ctx.results.neural_training = result
    text = neural_training_section(ctx)
    assert text.startswith("## Neural training curves") and "![neural_training.png](neural_training.png)" in text
    assert "Highest final training MSE: corduroy" in text


def test_no_neural_fit_writes_nothing(tmp_path):
    ctx = _ctx(tmp_path, [], {})
    result = neural_training(ctx)
    assert result.table is None and not any(tmp_path.iterdir())
    ctx.results.neural_training = result
    assert neural_training_section(ctx) == ""


def test_curve_steps_are_window_centres():
    np.testing.assert_array_equal(curve_steps(3, 10), [5.0, 15.0, 25.0])
