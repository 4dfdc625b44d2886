"""One call to render a fit on a scene, on GL or on the CPU, and the raw fit of a data source.

``render(fit, "sphere", Camera(60, 30), [Light.directional(45, 0)], size=512, dtype="f16", device="gl")``
returns ``(rgb [S, S, 3] float32 linear, mask [S, S] bool)``.
"""

from __future__ import annotations


from btfbench.gpu.scene import Camera, Light
from btfbench.fitting.driver import fit_btf
from btfbench.gpu.reference import render_cpu
from btfbench.gpu.renderer import GLRenderer, check_filter, check_index
from btfbench.models import get_model

__all__ = ["render", "raw_fit_from_btf"]


def raw_fit_from_btf(btf):
    """The ``raw`` model of a :class:`btfbench.data.container.BTF` (``btfbench.models.raw.Raw.fit``: the data, streamed, no fitting).

    ``params["rgb"]`` ``[V, H, W, L, 3]`` float32, ``params["light_dirs"]`` ``[V, L, 3]``; ``colour`` None.
    """
    return fit_btf(get_model("raw"), btf)


def render(fit, scene: str = "plane", camera: Camera | None = None, lights: list[Light] | None = None,
           size: int = 512, tiling: float = 1.0, dtype: str = "f32", device: str = "gl", index=None,
           cube_resolution: int = 128, filter: str = "bilinear"):
    """Render ``fit`` (a :class:`btfbench.data.fit.Fit`) -> ``(rgb [S, S, 3] float32, mask [S, S] bool)``.

    ``device="gl"``: the GLSL renderer (:class:`btfbench.gpu.renderer.GLRenderer`, needs EGL).  ``device="cpu"``: the
    numpy reference (:mod:`btfbench.gpu.reference`) on an analytic G-buffer, exact 4-nearest weights, no GL at all.
    ``filter``: texel filter, ``"bilinear"`` (the model's radiance at the 4 nearest texels, blended) or
    ``"nearest"``.  Defaults: camera and one light of intensity 1 at the pole.
    """
    check_filter(filter)
    camera = camera or Camera()
    lights = lights or [Light.directional(0.0, 0.0)]
    if device == "gl":
        r = GLRenderer(fit, dtype=dtype, cube_resolution=cube_resolution, index=index)
        try:
            return r.render(scene, camera, lights, size, tiling, filter)
        finally:
            r.release()
    if device == "cpu":
        idx = None if index is None else check_index(index, fit.texel_shape)
        return render_cpu(fit, scene, camera, lights, size, tiling, dtype, idx, filter=filter)
    raise ValueError(f"unknown device {device!r}; use gl or cpu")
