"""GPU-test fixtures: the shared GL context (skipping cleanly without EGL) and small fits in the pinned
layouts (/tmp/common.md) built from known random parameters, so these tests need no fitting code.

Sizes are tiny (8 x 8 texels, the 81 x 81 UBO2003 sampling) to keep the suite fast on llvmpipe.
"""

from __future__ import annotations

import numpy as np
import pytest

from btfbench.data.colour import luminance
from btfbench.data.directions import ubo2003
from btfbench.data.fit import Fit

MODEL_IDS = ("klobe", "ptm", "lafortune", "pca", "raw")


@pytest.fixture(scope="session")
def gl():
    """The shared moderngl context, or skip the test when no EGL OpenGL 4.5 is available."""
    from btfbench.gpu.context import GLUnavailableError, get_context

    try:
        return get_context()
    except GLUnavailableError as exc:
        pytest.skip(str(exc))


def _colour(rng, shape):
    c = rng.uniform(0.5, 1.5, shape + (3,))
    return (c / luminance(c)[..., None]).astype(np.float32)   # Y(colour) = 1 (btfbench.models.base convention)


def _smooth(rng, shape, scale):
    """Spatially and view-smooth random maps: a few low-frequency cosines over the texel grid."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    out = np.zeros((h, w))
    for _ in range(3):
        fx, fy, ph = rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.0), rng.uniform(0, 2 * np.pi)
        out += np.cos(2 * np.pi * (fx * x + fy * y) + ph)
    return scale * out / 3


def make_fit(model_id: str, seed: int = 0, texels: int = 8, lobes: int = 2, components: int = 3,
             smooth: bool = False) -> Fit:
    """A Fit of ``model_id`` with random known parameters in the pinned layout (ubo2003 views and lights).

    ``smooth``: parameters vary slowly over texels and views (like real fits; used for golden images and the
    cube-map convergence test); otherwise every field and texel is independent.
    """
    rng = np.random.default_rng(seed)
    s = ubo2003()
    v_n, l_n, h, w = len(s), len(s), texels, texels
    views = s.vectors
    if smooth:
        # A lobe around the mirror-ish direction of each view: smooth over views, smooth maps over texels.
        base = _smooth(rng, (h, w), 0.2)
        wiggle = lambda: views[:, None, None, :] * 0.0 + base[None, :, :, None]  # noqa: E731
    else:
        wiggle = None
    colour = _colour(rng, (v_n, h, w))
    if model_id == "klobe":
        p = np.zeros((v_n, h, w, lobes, 4), np.float32)
        if smooth:
            for i in range(lobes):
                axis = np.array([-views[:, 0], -views[:, 1], views[:, 2] + 1.0]).T * (0.9 - 0.3 * i)
                p[:, :, :, i, :3] = axis[:, None, None, :] + 0.1 * wiggle()
                p[:, :, :, i, 3] = (4.0 + 8.0 * i) * (1 + base[None])
        else:
            p[..., :3] = rng.normal(0.0, 0.3, (v_n, h, w, lobes, 3))
            p[..., 2] += 0.8
            p[..., 3] = rng.uniform(1.0, 20.0, (v_n, h, w, lobes))
        return Fit("klobe", {"lobes": lobes}, {"lobes": p}, colour, s, s, True)
    if model_id == "ptm":
        if smooth:
            a = np.array([-0.2, -0.2, 0.05, 0.1, 0.05, 0.5])
            p = a + 0.1 * wiggle()[..., :1] + 0.05 * views[:, None, None, :1]
            p = np.broadcast_to(p, (v_n, h, w, 6)).astype(np.float32).copy()
        else:
            p = rng.normal(0.0, 0.2, (v_n, h, w, 6)).astype(np.float32)
            p[..., 5] += 0.5
        return Fit("ptm", {}, {"coeffs": p}, colour, s, s, True)
    if model_id == "lafortune":
        k = lobes
        rho_d = rng.uniform(0.05, 0.3, (h, w, 1)).astype(np.float32)
        lob = np.zeros((h, w, k, 5), np.float32)
        lob[..., 0] = rng.uniform(0.2, 1.0, (h, w, k))
        lob[..., 1:3] = -rng.uniform(0.6, 1.1, (h, w, k, 1))
        lob[..., 3] = rng.uniform(0.6, 1.1, (h, w, k))
        lob[..., 4] = rng.uniform(2.0, 30.0, (h, w, k))
        if smooth:
            rho_d[...] = (0.2 + 0.1 * _smooth(rng, (h, w), 1.0))[..., None]
            lob[..., 4] = 10.0 * (1 + base)[..., None]
        return Fit("lafortune", {"lobes": k}, {"rho_d": rho_d, "lobes": lob}, colour[0], s, s, False)
    if model_id == "pca":
        c = components
        weights = rng.normal(0.0, 0.3, (v_n, h, w, c)).astype(np.float32)
        basis = rng.normal(0.0, 1.0 / np.sqrt(l_n), (v_n, c, l_n)).astype(np.float32)
        mean = (0.3 + 0.2 * s.vectors[None, :, 2] + rng.uniform(0, 0.1, (v_n, l_n))).astype(np.float32)
        if smooth:
            weights = np.broadcast_to(0.3 * _smooth(rng, (h, w), 1.0)[None, :, :, None], weights.shape).copy()
            basis = np.broadcast_to(basis[:1], basis.shape).copy()
            mean = np.broadcast_to(mean[:1], mean.shape).copy()
        dirs = np.broadcast_to(s.vectors.astype(np.float32), (v_n, l_n, 3)).copy()
        params = {"weights": weights, "basis": basis, "mean": mean, "light_dirs": dirs}
        return Fit("pca", {"components": c}, params, colour, s, s, True, ("basis", "mean", "light_dirs"))
    if model_id == "raw":
        if smooth:
            lz = s.vectors[None, :, 2]
            vz = s.vectors[:, None, 2]
            y = 0.2 + 0.5 * lz * (0.5 + 0.5 * vz)                           # [V, L]
            rgb = y[:, None, None, :, None] * (1 + _smooth(rng, (h, w), 0.3))[None, :, :, None, None]
            rgb = rgb * colour[:, :, :, None, :]
        else:
            rgb = rng.uniform(0.0, 1.0, (v_n, h, w, l_n, 3))
        dirs = np.broadcast_to(s.vectors.astype(np.float32), (v_n, l_n, 3)).copy()
        return Fit("raw", {}, {"rgb": rgb.astype(np.float32), "light_dirs": dirs}, None, s, s, True, ("light_dirs",))
    raise ValueError(model_id)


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
