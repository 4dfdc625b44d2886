"""GPU-test fixtures: the shared GL context (skipping cleanly without EGL) and small fits of every model built
from known random parameters (:func:`btfbench.models.testing.random_fit`: the arrays each model declares in
``param_shapes`` / ``shared_shapes``, values from its ``random_params``), so these tests need no fitting code.

Sizes are tiny (8 x 8 texels, the 81 x 81 UBO2003 sampling) to keep the suite fast on llvmpipe.
"""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.directions import ubo2003
from btfbench.data.fit import Fit
from btfbench.models.testing import model_options, random_fit


@pytest.fixture(scope="session")
def gl():
    """The shared moderngl context, or skip the test when no EGL OpenGL 4.5 is available."""
    from btfbench.gpu.context import GLUnavailableError, get_context

    try:
        return get_context()
    except GLUnavailableError as exc:
        pytest.skip(str(exc))


def make_fit(model_id: str, seed: int = 0, texels: int = 8, lobes: int = 2, components: int = 3,
             smooth: bool = False) -> Fit:
    """A Fit of ``model_id`` with random known parameters (ubo2003 views and lights), ``lobes`` / ``components``
    where the model has that option.

    ``smooth``: parameters vary slowly over texels and views (like real fits; used for golden images and the
    cube-map convergence test); otherwise every field and texel is independent.
    """
    opts = model_options(model_id, lobes=lobes, components=components)
    return random_fit(model_id, ubo2003(), texels, texels, np.random.default_rng(seed), smooth=smooth, **opts)


@pytest.fixture(scope="session")
def fit_factory():
    """:func:`make_fit` (a fixture, because test modules cannot import a conftest by name)."""
    return make_fit


def evaluate_registered(fit, view: int, light, view_dir) -> np.ndarray:
    """``models.<id>.evaluate_rgb`` of every texel of field ``view`` at one light/view, ``[H, W, 3]``.

    The other engineers' jax code, vmapped over texels, for cross-checks (shared arrays stay unmapped).
    """
    import jax

    from btfbench.models import get_model

    model = get_model(fit.model_id, **fit.options)
    field = fit.field_params(view)
    shared = model.shared_shapes(len(fit.light_sampling))
    first = next(a for k, a in field.items() if k not in shared)
    h, w = (first.shape[0], first.shape[1])
    per_texel = {k: a.reshape((h * w,) + a.shape[2:]) for k, a in field.items() if k not in shared}
    common = {k: a for k, a in field.items() if k in shared}
    colour = None if fit.colour is None else (fit.colour[view] if fit.colour.ndim == 4 else fit.colour)
    colour = None if colour is None else colour.reshape(h * w, 3)
    light, view_dir = np.asarray(light, np.float32), np.asarray(view_dir, np.float32)
    out = jax.vmap(lambda p, c: model.evaluate_rgb({**p, **common}, c, light, view_dir))(per_texel, colour)
    return np.asarray(out).reshape(h, w, 3)


@pytest.fixture(scope="session")
def registered_rgb():
    """:func:`evaluate_registered` as a fixture."""
    return evaluate_registered
