"""Real-time BTF rendering (Meseth, Mueller, Klein 2003, section 5): one GLSL program for every model.

Modules:

* :mod:`btfbench.gpu.context` -- :func:`get_context`, the only place a GL context is created (headless EGL, OpenGL 4.5
  core); :class:`GLUnavailableError` when there is none.
* :mod:`btfbench.gpu.program` -- ``.glsl`` loader with ``#include`` (include-once, cycle guard) and build-time defines.
* :mod:`btfbench.gpu.cubemap` -- the two RGBA cube maps of 4-nearest (id, weight) pairs (paper 5.4), for the measured
  views and, for pca/raw, the measured lights.
* :mod:`btfbench.gpu.packing` -- a :class:`btfbench.data.fit.Fit` -> texture arrays (layer = field), generic: the
  layout comes from the model (:meth:`btfbench.models.base.Model.gpu_layout`).
* :mod:`btfbench.gpu.renderer` -- :class:`GLRenderer` (``render``, ``draw``, ``gbuffer``, ``time_frames``).
* :mod:`btfbench.gpu.reference` -- the numpy reference of the same equation (``render_cpu``, ``shade``,
  ``raycast_gbuffer``), used by ``--device cpu`` and the parity tests.
* :mod:`btfbench.gpu.scene` -- plane / sphere / torus meshes, :class:`Camera`, :class:`Light`.
* :mod:`btfbench.gpu.render` -- :func:`render` (one call, GL or CPU) and :func:`raw_fit_from_btf`.
* :mod:`btfbench.cli.render` -- ``btfbench render``.

Shaders (``gpu/shaders``): ``btf.vert.glsl``; ``btf.frag.glsl`` (eq. 3: view interpolation and light loop,
once); ``frame.glsl`` (tangent frame, texel and index-texture lookup); ``view_interp.glsl`` (cube-map ids
and weights); ``lobe.glsl`` (overflow-safe power); ``models/{klobe,ptm,lafortune,pca,raw}.glsl`` (the built-in
models' evaluation hooks: ``model_load(field, texel)`` + ``model_luminance(l, v, light_ids, light_w)``, raw:
``model_rgb``; a plugin model names its own file in ``glsl_hook``); ``gbuffer.frag.glsl`` (surface attributes
for the reference).

The cosine: BTF values, and the models fitted to them, already contain the light's foreshortening, so
(n . l) only removes lights below the horizon; a plane rendered at a measured view and light reproduces the
data exactly (see ``btf.frag.glsl``).
"""

if not __name__.startswith("btfbench."):
    raise ImportError(f"{__name__!r} is a subpackage of btfbench: import btfbench.{__name__}")
