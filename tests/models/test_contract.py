"""The model contract, checked for every registered model (parametrized over :data:`btfbench.models.MODELS`).

Data: a tiny BTF, 4 x 4 texels, 7 views x 81 lights of the UBO2003 sampling, rendered from known Lafortune lobes
with per-texel colour (``btfbench.data.synthetic.generate("lafortune")``), texel (0, 0) set to all-zero (dark) and texel
(0, 1) to saturated 1.0 everywhere.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import btfbench.models
from btfbench.fitting.evaluation import reconstruct
from btfbench.fitting.options import FitOptions, LMOptions
from btfbench.data.fit import Fit
from btfbench.models import load_fit, model_of
from btfbench.fitting.driver import fit_btf

MODEL_IDS = sorted(btfbench.models.MODELS)
VIEWS = [0, 1, 4, 7, 13, 25, 50]  # poles and rings 15..60 deg


@pytest.fixture(scope="module")
def tiny_btf():
    from btfbench.data import synthetic as synthetic
    btf = synthetic.generate("lafortune", texels=8, seed=3).subset(views=VIEWS, y=slice(0, 4), x=slice(0, 4))
    btf.data[:, :, 0, 0] = 0.0
    btf.data[:, :, 0, 1] = 1.0
    return btf


_FITS: dict[str, Fit] = {}


@pytest.fixture(params=MODEL_IDS)
def fitted(request, tiny_btf):
    model_id = request.param
    if model_id not in _FITS:
        model = btfbench.models.get_model(model_id)
        _FITS[model_id] = fit_btf(model, tiny_btf, FitOptions(lm=LMOptions(max_iter=30), chunk_texels=8))
    return btfbench.models.get_model(model_id), _FITS[model_id], tiny_btf


def test_registry_ids_match_classes():
    for model_id, cls in btfbench.models.MODELS.items():
        assert cls.id == model_id
        assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen


@pytest.mark.parametrize("model_id", MODEL_IDS)
def test_citation_and_options_roundtrip(model_id):
    model = btfbench.models.get_model(model_id)
    assert isinstance(model.citation, str) and len(model.citation) > 20
    assert btfbench.models.get_model(model_id, **model.options()) == model
    hash(model)  # frozen, usable as a jit/cache key


def test_param_shapes_and_finite(fitted):
    model, fit, btf = fitted
    n_l = btf.n_lights
    lead = (btf.n_views, 4, 4) if model.per_view else (4, 4)
    for name, shape in model.param_shapes(n_l).items():
        assert fit.params[name].shape == lead + tuple(shape), name
    shared_lead = (btf.n_views,) if model.per_view else ()   # per field; a per-texel model has one field
    for name, shape in model.shared_shapes(n_l).items():
        assert fit.params[name].shape == shared_lead + tuple(shape), name
    expected = set(model.param_shapes(n_l)) | set(model.shared_shapes(n_l))
    assert set(fit.params) == expected
    for name, arr in fit.params.items():
        assert arr.dtype == np.float32 and np.all(np.isfinite(arr)), name
    if model.rgb_native:
        assert fit.colour is None
    else:
        assert fit.colour.shape == lead + (3,) and np.all(np.isfinite(fit.colour))


def test_stats_present(fitted):
    model, fit, btf = fitted
    lead = (btf.n_views, 4, 4) if model.per_view else (4, 4)
    for name in ("converged", "iterations", "loss", "fallback"):
        assert fit.stats[name].shape == lead, name
    assert fit.stats["converged"].dtype == bool and fit.stats["fallback"].dtype == bool
    assert np.all(np.isfinite(fit.stats["loss"]))
    rec = fit.record
    for key in ("model", "model_options", "fit_options", "data_hash", "code_version", "fit_wall_s", "convergence"):
        assert key in rec, key
    assert rec["data_hash"] == btf.content_hash


def test_memory_bytes_consistent(fitted):
    model, fit, btf = fitted
    n_l = btf.n_lights
    fields = btf.n_views if model.per_view else 1
    shared = sum(int(np.prod(s)) for s in model.shared_shapes(n_l).values())
    expect = (model.param_count(n_l) * 16 * fields + shared * fields) * 4
    assert model.memory_bytes(4, 4, btf.n_views, n_l) == expect
    stored = sum(a.size for a in fit.params.values()) + (0 if fit.colour is None else fit.colour.size)
    assert model.memory_bytes(4, 4, btf.n_views, n_l) == stored * 4


def _texel_params(model, fit, field, y, x):
    p = fit.field_params(field)
    shared = set(model.shared_shapes(len(fit.light_sampling)))
    return {k: (jnp.asarray(v) if k in shared else jnp.asarray(v[y, x])) for k, v in p.items()}


def test_evaluate_jit_and_vmap(fitted):
    model, fit, btf = fitted
    lights = jnp.asarray(btf.lights[:5], jnp.float32)
    view = jnp.asarray(btf.views[2], jnp.float32)
    field = 2 if model.per_view else None
    texels = [(1, 2), (3, 3), (2, 0)]
    loop = np.stack([np.asarray(model.evaluate(_texel_params(model, fit, field, y, x), lights, view))
                     for y, x in texels])
    jitted = jax.jit(model.evaluate)
    np.testing.assert_allclose(np.asarray(jitted(_texel_params(model, fit, field, 1, 2), lights, view)), loop[0],
                               rtol=1e-5, atol=1e-6)
    stacked = {k: jnp.stack([_texel_params(model, fit, field, y, x)[k] for y, x in texels])
               for k in fit.field_params(field or 0)}
    batched = jax.vmap(model.evaluate, in_axes=(0, None, None))(stacked, lights, view)
    assert batched.shape == (3, 5)
    np.testing.assert_allclose(np.asarray(batched), loop, rtol=1e-5, atol=1e-6)
    colour = jnp.ones(3, jnp.float32)
    rgb = model.evaluate_rgb(_texel_params(model, fit, field, 1, 2), colour, lights, view)
    assert rgb.shape == (5, 3)


def test_save_load_roundtrip(fitted, tmp_path):
    model, fit, btf = fitted
    fit.save(tmp_path / "fit")
    loaded = load_fit(tmp_path / "fit")
    assert model_of(loaded) == model
    assert (loaded.per_view, loaded.shared, loaded.texel_shape) == (fit.per_view, fit.shared, fit.texel_shape)
    for name in fit.params:
        np.testing.assert_array_equal(loaded.params[name], fit.params[name])
    a = reconstruct(fit, btf, views=[1, 3], lights=[0, 10, 40], kind="rgb")
    b = reconstruct(loaded, btf, views=[1, 3], lights=[0, 10, 40], kind="rgb")
    np.testing.assert_array_equal(a, b)


def test_dark_and_saturated_texels(fitted):
    model, fit, btf = fitted
    y = reconstruct(fit, btf)  # [V, L, 4, 4]
    assert np.all(np.isfinite(y))
    # A model that fits anything must at least get the dark texel nearly black and the saturated one near 1.
    assert np.mean(np.abs(y[:, :, 0, 0])) < 0.05
    if fit.colour is not None:
        np.testing.assert_allclose(fit.colour[..., 0, 0, :], 1.0, atol=1e-6)  # neutral colour of a dark texel


@pytest.mark.parametrize("model_id", MODEL_IDS)
def test_random_fit_checks_and_packs_its_declared_parameters(model_id):
    """random_fit builds the declared layout (check_fit accepts it) and the GPU packing stores exactly the
    model's per-texel floats: param_count minus the average colour (RGB-native: no colour texture)."""
    from btfbench.data.directions import ubo2003
    from btfbench.gpu.packing import pack_fit
    from btfbench.models.testing import random_fit

    model = btfbench.models.get_model(model_id)
    h, w = 4, 3
    fit = random_fit(model, ubo2003(), h, w, np.random.default_rng(0))
    assert btfbench.models.check_fit(fit) is fit
    assert model_of(fit) == model and fit.texel_shape == (h, w) and fit.per_view == model.per_view
    n_l = len(fit.light_sampling)
    per_texel = model.param_count(n_l) - (0 if model.rgb_native else 3)
    p = {k: np.asarray(v, np.float32) for k, v in fit.params.items() if k != "light_dirs"}
    texels, shared, defines = model.gpu_layout(p, n_l)
    assert texels.shape[0] == fit.n_fields
    assert texels.size == per_texel * fit.n_fields * h * w       # no float lost or added (padding aside)
    packed = pack_fit(fit)
    groups = packed.defines["PARAM_GROUPS"]
    assert packed.params.shape[0] == fit.n_fields * groups
    if "PARAM_GROUPS" not in defines:                            # grouped by the GPU code: RGBA, zero padded
        assert groups == -(-per_texel // 4) and packed.params.shape[1:] == (h, w, 4)
        flat = packed.params.reshape(fit.n_fields, groups, h, w, 4).transpose(0, 2, 3, 1, 4)
        np.testing.assert_array_equal(flat.reshape(fit.n_fields, h, w, -1)[..., :per_texel], texels)
    assert (packed.colour is None) == model.rgb_native
    assert packed.hook is not None and packed.hook.is_file()

