"""Random fits of any registered model, for tests, benchmarks and plugin authors.

``random_fit("klobe", ubo2003(), 8, 8, np.random.default_rng(0), lobes=2)`` is a :class:`btfbench.data.fit.Fit`
in the model's layout (the shapes it declares) with plausible random parameters
(:meth:`btfbench.models.base.Model.random_params`), renderable and checkable without any fitting code.

Random stream, in this order (so a seed always gives the same fit): with ``smooth`` the base map
(:func:`btfbench.models.base.smooth_map`, scale 0.2); the average colour of every view and texel
(``U(0.5, 1.5)`` RGB normalised to luminance 1, drawn for every view even for per-texel models, which keep
view 0, and for RGB-native models, which may use it); then the model's :meth:`random_params`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from btfbench.data.colour import luminance
from btfbench.data.fit import Fit
from btfbench.models.base import Model, smooth_map
from btfbench.models.registry import MODELS, get_model

__all__ = ["random_fit", "random_colour", "smooth_map", "model_options"]


def random_colour(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Average colours ``[*shape, 3]`` float32, ``U(0.5, 1.5)`` per channel scaled to luminance 1 (the
    :mod:`btfbench.models.base` colour convention)."""
    c = rng.uniform(0.5, 1.5, tuple(shape) + (3,))
    return (c / luminance(c)[..., None]).astype(np.float32)


def model_options(model_id: str, **candidates) -> dict:
    """The ``candidates`` that are options (dataclass fields) of model ``model_id``, e.g.
    ``model_options("pca", lobes=2, components=8) == {"components": 8}``."""
    cls = MODELS.get(model_id) or type(get_model(model_id))
    names = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
    return {k: v for k, v in candidates.items() if k in names}


def random_fit(model_or_id, sampling, height: int, width: int, rng: np.random.Generator, smooth: bool = False,
               **opts) -> Fit:
    """A :class:`Fit` of ``model_or_id`` (a :class:`Model` or a registered id, with options ``opts``) with random
    parameters of ``height x width`` texels.

    ``sampling``: the measured directions, one :class:`btfbench.data.directions.Sampling` for views and lights
    or a pair ``(views, lights)``.  ``smooth``: parameters vary slowly over texels and views (golden images,
    convergence tests); otherwise every field and texel is independent.  The random stream is the module
    docstring's.
    """
    if isinstance(model_or_id, Model):
        if opts:
            raise TypeError("random_fit: pass options with a model id, not with a model instance")
        model = model_or_id
    else:
        model = get_model(model_or_id, **opts)
    views, lights = sampling if isinstance(sampling, (tuple, list)) else (sampling, sampling)
    h, w = int(height), int(width)
    base = smooth_map(rng, (h, w), 0.2) if smooth else None
    colour = random_colour(rng, (len(views), h, w))
    params = model.random_params(rng, views.vectors, lights.vectors, h, w, smooth_base=base, colour=colour)
    shared_names = model.shared_shapes(len(lights))
    shared = tuple(k for k in params if k in shared_names)
    if model.rgb_native:
        colour = None
    elif not model.per_view:
        colour = colour[0]
    return Fit(model.id, model.options(), params, colour, views, lights, bool(model.per_view), shared)
