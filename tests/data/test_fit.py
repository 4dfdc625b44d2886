"""The fit container's on-disk format: round trip, version-1 files, and one clear error per bad file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from btfbench.data.directions import ubo2003
from btfbench.data.errors import BTFFormatError
from btfbench.data.fit import Fit
from btfbench.models import load_fit
from btfbench.models.testing import random_fit


@pytest.fixture
def saved(tmp_path, rng):
    fit = random_fit("klobe", ubo2003(), 4, 3, rng, lobes=2)
    return fit, fit.save(tmp_path / "k.fit")


def test_roundtrip_keeps_layout(saved):
    fit, path = saved
    loaded = Fit.load(path)
    assert (loaded.per_view, loaded.shared, loaded.texel_shape, loaded.n_fields) == (True, (), (4, 3), 81)
    np.testing.assert_array_equal(loaded.params["lobes"], fit.params["lobes"])


def test_version_1_files_get_their_layout_from_the_model(saved):
    _, path = saved
    meta = json.loads((path / "fit.json").read_text())
    meta["version"] = 1
    del meta["per_view"], meta["shared"]
    (path / "fit.json").write_text(json.dumps(meta))
    assert Fit.load(path).per_view is None
    with pytest.raises(ValueError, match="load it with btfbench.models.load_fit"):
        Fit.load(path).texel_shape
    assert load_fit(path).texel_shape == (4, 3)


def test_record_that_disagrees_with_the_arrays_is_one_clear_error(saved):
    _, path = saved
    meta = json.loads((path / "fit.json").read_text())
    meta["options"] = {"lobes": 3}  # the arrays hold 2 lobes
    (path / "fit.json").write_text(json.dumps(meta))
    with pytest.raises(BTFFormatError, match=r"lobes.*\(81, 4, 3, 2, 4\).*3, 4"):
        load_fit(path)


@pytest.mark.parametrize("damage, problem", [
    (lambda p: (p / "params.npz").write_bytes((p / "params.npz").read_bytes()[:100]), "params.npz: unreadable"),
    (lambda p: (p / "params.npz").unlink(), "params.npz: missing"),
    (lambda p: (p / "fit.json").write_text("{"), "fit.json: unreadable JSON"),
    (lambda p: (p / "fit.json").write_text('{"format": "other"}'), "is not 'btfbench-fit'"),
    (lambda p: (p / "fit.json").write_text('{"format": "btfbench-fit", "version": 99}'), "newer"),
])
def test_damaged_files_name_the_file(saved, damage, problem):
    _, path = saved
    damage(path)
    with pytest.raises(BTFFormatError, match=problem):
        load_fit(path)


@pytest.mark.parametrize("model_id, opts", [("klobe", {"lobes": 2}), ("lafortune", {}), ("pca", {"components": 3}),
                                            ("neural", {"latent": 4, "hidden": 8})])
def test_a_window_of_a_fit_evaluates_as_those_texels_of_the_whole(rng, model_id, opts):
    """``Fit.window`` keeps the shared arrays and cuts everything per texel; its prediction is the whole fit's
    at those texels (figure 5 evaluates one texel of a 256^2 fit at 3900 lights this way)."""
    from btfbench.fitting.evaluation import field_prediction
    from btfbench.models import model_of

    s = ubo2003()
    fit = random_fit(model_id, s, 6, 7, rng, **opts)
    model = model_of(fit)
    win = fit.window(slice(2, 4), slice(5, 6))
    assert win.texel_shape == (2, 1) and win.shared == fit.shared
    for k in fit.shared:
        np.testing.assert_array_equal(win.params[k], fit.params[k])
    for k, v in win.stats.items():
        assert v.shape == ((fit.n_fields,) if fit.per_view and fit.stats[k].ndim == 3 else ()) + (2, 1)
    lights = s.vectors[::9]
    field = 10 if fit.per_view else None
    want = field_prediction(fit, model, field, s.vectors[10], lights)
    got = field_prediction(win, model, field, s.vectors[10], lights)
    np.testing.assert_allclose(got[0], want[0][:, 2:4, 5:6], rtol=2e-6, atol=1e-7)
    np.testing.assert_allclose(got[1], want[1][:, 2:4, 5:6], rtol=2e-6, atol=1e-7)
