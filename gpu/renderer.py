"""The OpenGL BTF renderer: one program per (model, options, dtype), every scene and light set.

Usage::

    r = GLRenderer(fit, dtype="f16", cube_resolution=128)
    rgb, mask = r.render("sphere", Camera(60, 30), [Light.directional(45, 90)], size=512)

``rgb`` ``[size, size, 3]`` float32 linear radiance, row 0 = top of the image; ``mask`` ``[size, size]`` bool
(pixels covered by the surface).  ``filter``: ``"bilinear"`` (default) blends the model's radiance at the 4
texels around each pixel's uv (:func:`btfbench.gpu.reference.bilinear_stencil`), ``"nearest"`` shades the one
texel the uv falls in.  See ``gpu/shaders/btf.frag.glsl`` for the equation (paper eq. 3, the
cosine already inside the BTF) and :mod:`btfbench.gpu.packing` for the texture layouts.  The model's GLSL hook
comes from the model (``glsl_hook``, :func:`btfbench.gpu.program.model_hook`).
"""

from __future__ import annotations

import time

import numpy as np

from btfbench.gpu.context import get_context
from btfbench.gpu.cubemap import interpolation_cubemaps
from btfbench.gpu.packing import PackedFit, pack_fit
from btfbench.gpu.program import build_program
from btfbench.gpu.scene import Camera, Light, image_size, make_mesh, tiling_pair
from btfbench.models.base import TextureLayers
from btfbench.data.lightsets import light_sampling_of

# moderngl is imported inside the methods that need it: the module's checks (check_filter, check_index) import
# without OpenGL.

__all__ = ["GLRenderer", "MAX_LIGHTS", "FILTERS", "plane_view_projection", "check_index", "check_filter"]

MAX_LIGHTS = 8
#: Texel filters, as the shader's build define ``TEXEL_FILTER`` (``gpu/shaders/frame.glsl``).
FILTERS = {"nearest": 0, "bilinear": 1}

# Texture units of the shading program.
_UNITS = {"u_params": 0, "u_colour": 1, "u_view_a": 2, "u_view_b": 3, "u_light_a": 4, "u_light_b": 5,
          "u_shared": 6, "u_index": 7, "u_quant": 8}

#: moderngl texture dtype of each stored numpy dtype (uint8: UNORM, read as code / 255).
_GL_DTYPES = {np.dtype(np.float32): "f4", np.dtype(np.float16): "f2", np.dtype(np.uint8): "f1"}


def plane_view_projection() -> np.ndarray:
    """Orthographic, rectified: the unit square z = 0 fills clip space (x right, y up)."""
    m = np.eye(4)
    m[0, 0] = m[1, 1] = 2.0
    m[2, 2] = -1.0
    return m


def check_index(index, texels: tuple[int, int]) -> np.ndarray:
    """Validate an index texture ``[H', W', 2]`` of (row, column) sample texels; returns it as int32."""
    idx = np.asarray(index)
    if idx.ndim != 3 or idx.shape[-1] != 2 or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"index texture must be an integer array [H, W, 2], got {idx.dtype} {idx.shape}")
    h, w = texels
    if idx.size and (idx.min() < 0 or idx[..., 0].max() >= h or idx[..., 1].max() >= w):
        raise ValueError(f"index texture points outside the {h}x{w} sample")
    return np.ascontiguousarray(idx.astype(np.int32))


def check_filter(filter: str) -> str:
    """``filter`` if it is one of :data:`FILTERS`, else ``ValueError`` naming the known ones."""
    if filter not in FILTERS:
        raise ValueError(f"unknown texel filter {filter!r}; known: {', '.join(FILTERS)}")
    return filter


class GLRenderer:
    """Textures and programs of one fit on the shared GL context.

    ``fit``: a :class:`btfbench.data.fit.Fit` of a registered model; ``dtype``: texture storage ``f32`` | ``f16`` |
    ``u8`` (:mod:`btfbench.gpu.storage`);
    ``cube_resolution``: texels per face of the view/light interpolation cube maps; ``index``: optional
    index texture ``[H', W', 2]`` (int, (row, column) into the sample) for synthesised textures.
    """

    def __init__(self, fit, dtype: str = "f32", cube_resolution: int = 128, index=None):
        self.ctx = ctx = get_context()
        self.fit = fit
        self.dtype = dtype
        self.cube_resolution = int(cube_resolution)
        self.packed: PackedFit = pack_fit(fit, dtype)
        self._objects = []
        p = self.packed
        self.textures = {"u_params": self._array(p.params, _GL_DTYPES[np.dtype(p.params.dtype)])}
        if p.colour is not None:
            self.textures["u_colour"] = self._array(p.colour, _GL_DTYPES[p.colour.dtype])
        if p.shared is not None:
            rows, cols, comps = p.shared.shape
            self.textures["u_shared"] = self._texture((cols, rows), comps, p.shared, _GL_DTYPES[p.shared.dtype])
        if p.quant is not None:
            rows, cols, comps = p.quant.shape
            self.textures["u_quant"] = self._texture((cols, rows), comps, p.quant, "f4")
        view_maps = interpolation_cubemaps(fit.view_sampling, self.cube_resolution)
        self.textures["u_view_a"], self.textures["u_view_b"] = (self._cube(m) for m in view_maps)
        if p.defines.get("LIGHT_INTERP"):
            light_maps = interpolation_cubemaps(light_sampling_of(fit), self.cube_resolution)
            self.textures["u_light_a"], self.textures["u_light_b"] = (self._cube(m) for m in light_maps)
        self._defines = dict(p.defines, USE_INDEX=int(index is not None))
        if index is not None:
            idx = check_index(index, p.texels)
            self.textures["u_index"] = self._texture((idx.shape[1], idx.shape[0]), 2, idx, "i4")
        self.texture_bytes = int(p.nbytes + sum(m.nbytes for m in view_maps)
                                 + (sum(m.nbytes for m in light_maps) if p.defines.get("LIGHT_INTERP") else 0)
                                 + (idx.nbytes if index is not None else 0))
        """Bytes of all textures: parameters, colour, shared arrays, quantisation table, cube maps (float32),
        index."""
        self._programs = {}
        self.program = self._shading_program(1)
        self.gbuffer_program = self._keep(build_program(ctx, "btf.vert.glsl", "gbuffer.frag.glsl"))
        self._meshes = {}
        self._fbos = {}

    # --- GL objects -----------------------------------------------------------------------------------
    def _shading_program(self, n_lights: int, filter: str = "bilinear"):
        """The shading program for ``n_lights`` lights and texel ``filter`` (compiled once per pair, see
        btf.frag.glsl)."""
        key = (n_lights, check_filter(filter))
        if key not in self._programs:
            defines = dict(self._defines, N_LIGHTS=n_lights, TEXEL_FILTER=FILTERS[filter])
            prog = self._keep(build_program(self.ctx, "btf.vert.glsl", "btf.frag.glsl", defines,
                                            includes=self.packed.includes))
            for name, unit in _UNITS.items():
                if name in prog:
                    prog[name].value = unit
            if "u_texels" in prog:
                prog["u_texels"].value = (self.packed.texels[1], self.packed.texels[0])
            self._programs[key] = prog
        return self._programs[key]

    def _keep(self, obj):
        self._objects.append(obj)
        return obj

    def _nearest(self, tex):
        import moderngl

        tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        return self._keep(tex)

    def _array(self, data, dt: str):
        layers, h, w, comps = data.shape
        if isinstance(data, TextureLayers):  # made and uploaded one layer at a time (never whole on the host)
            tex = self._nearest(self.ctx.texture_array((w, h, layers), comps, None, dtype=dt))
            for i in range(layers):
                tex.write(data.layer(i), viewport=(0, 0, i, w, h, 1))
            return tex
        return self._nearest(self.ctx.texture_array((w, h, layers), comps, np.ascontiguousarray(data), dtype=dt))

    def _texture(self, size, comps, data, dt):
        # NEAREST everywhere: ids and texel parameters must not be blended (and integer textures cannot be)
        return self._nearest(self.ctx.texture(size, comps, np.ascontiguousarray(data), dtype=dt))

    def _cube(self, faces: np.ndarray):
        r = faces.shape[1]
        return self._nearest(self.ctx.texture_cube((r, r), 4, np.ascontiguousarray(faces, np.float32), dtype="f4"))

    def _set(self, name, value):
        if name in self.program:
            self.program[name].value = value

    def _vao(self, scene: str, program):
        key = (scene, id(program))
        if key not in self._meshes:
            mesh = make_mesh(scene)
            vbo = self._keep(self.ctx.buffer(mesh.interleaved().tobytes()))
            ibo = self._keep(self.ctx.buffer(mesh.indices.astype(np.int32).tobytes()))
            attrs = [a for a in ("in_position", "in_normal", "in_tangent", "in_uv") if a in program]
            fmt = " ".join(
                ("3f" if a != "in_uv" else "2f") if a in attrs else ("3x4" if a != "in_uv" else "2x4")
                for a in ("in_position", "in_normal", "in_tangent", "in_uv"))
            self._meshes[key] = self._keep(self.ctx.vertex_array(program, [(vbo, fmt, *attrs)], ibo))
        return self._meshes[key]

    def _fbo(self, size, kind: str):
        key = (image_size(size), kind)
        if key not in self._fbos:
            n = 3 if kind == "gbuffer" else 1
            colour = [self._keep(self.ctx.renderbuffer(key[0], 4, dtype="f4")) for _ in range(n)]
            depth = self._keep(self.ctx.depth_renderbuffer(key[0]))
            self._fbos[key] = self._keep(self.ctx.framebuffer(colour, depth))
        return self._fbos[key]

    # --- drawing --------------------------------------------------------------------------------------
    def _camera_uniforms(self, program, scene: str, camera: Camera, size):
        ortho = scene == "plane"
        w, h = image_size(size)
        vp = plane_view_projection() if ortho else camera.view_projection(aspect=w / h)
        if "u_view_projection" in program:  # GLSL matrices are column-major
            program["u_view_projection"].write(vp.T.astype(np.float32).tobytes())
        return ortho

    def draw(self, scene: str, camera: Camera, lights: list[Light], size, tiling: float = 1.0,
             filter: str = "bilinear"):
        """Render into this renderer's float framebuffer (no read-back; for timing).  Returns the framebuffer.

        ``size``: int (square) or ``(width, height)``; the plane scene is stretched to fill any aspect;
        ``tiling``: repetitions of the sample over the uv square, one number or ``(along u, along v)``
        (:func:`btfbench.gpu.scene.material_tiling` gives square texels at a fixed density); ``filter``: texel
        filter, ``"bilinear"`` | ``"nearest"`` (module docstring).
        """
        import moderngl

        if not 0 < len(lights) <= MAX_LIGHTS:
            raise ValueError(f"need 1..{MAX_LIGHTS} lights, got {len(lights)}")
        self.program = self._shading_program(len(lights), filter)
        ortho = self._camera_uniforms(self.program, scene, camera, size)
        self._set("u_orthographic", int(ortho))
        self._set("u_view_dir", tuple(camera.direction.astype(np.float32)))
        self._set("u_eye", tuple(camera.eye.astype(np.float32)))
        self._set("u_tiling", tiling_pair(tiling))
        pos = np.zeros((len(lights), 4), np.float32)
        rgb = np.zeros((len(lights), 3), np.float32)
        for i, light in enumerate(lights):
            pos[i], rgb[i] = light.packed()
        for name, arr in (("u_light_pos", pos), ("u_light_rgb", rgb)):
            if name in self.program:
                n = self.program[name].array_length  # the compiler may trim unused trailing elements
                self.program[name].write(arr[:n].tobytes())
        for name, tex in self.textures.items():
            tex.use(_UNITS[name])
        fbo = self._fbo(size, "shade")
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self._vao(scene, self.program).render(moderngl.TRIANGLES)
        return fbo

    def render(self, scene: str, camera: Camera, lights: list[Light], size=512, tiling: float = 1.0,
               filter: str = "bilinear"):
        """``(rgb [H, W, 3] float32, mask [H, W] bool)``, row 0 = top of the image (``size``, ``filter`` as in
        draw)."""
        fbo = self.draw(scene, camera, lights, size, tiling, filter)
        img = _read(fbo, 0, size)
        return img[..., :3].copy(), img[..., 3] > 0.5

    def gbuffer(self, scene: str, camera: Camera, size) -> dict:
        """Rasterised surface attributes for the CPU reference (same coverage as :meth:`render`).

        Returns ``mask`` ``[S, S]`` bool and, over all pixels, ``position``, ``normal``, ``tangent``
        ``[S, S, 3]`` (interpolated, not renormalised) and ``uv`` ``[S, S, 2]`` (untiled), float32.
        """
        import moderngl

        prog = self.gbuffer_program
        self._camera_uniforms(prog, scene, camera, size)
        fbo = self._fbo(size, "gbuffer")
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self._vao(scene, prog).render(moderngl.TRIANGLES)
        a, b, c = (_read(fbo, i, size) for i in range(3))
        return {"mask": c[..., 3] > 0.5, "position": a[..., :3], "normal": b[..., :3], "tangent": c[..., :3],
                "uv": np.stack([a[..., 3], b[..., 3]], axis=-1), "orthographic": scene == "plane"}

    def finish(self):
        self.ctx.finish()

    def time_frames(self, scene: str, camera: Camera, lights: list[Light], size, frames: int = 60,
                    warmup: int = 5, tiling: float = 1.0, filter: str = "bilinear") -> float:
        """Seconds per frame: ``warmup`` draws, then ``frames`` draws timed up to one glFinish."""
        for _ in range(warmup):
            self.draw(scene, camera, lights, size, tiling, filter)
        self.finish()
        t0 = time.perf_counter()
        for _ in range(frames):
            self.draw(scene, camera, lights, size, tiling, filter)
        self.finish()
        return (time.perf_counter() - t0) / max(frames, 1)

    def release(self):
        for obj in reversed(self._objects):
            obj.release()
        self._objects.clear()
        self._meshes.clear()
        self._fbos.clear()
        self.textures.clear()


def _read(fbo, attachment: int, size) -> np.ndarray:
    w, h = image_size(size)
    raw = fbo.read(components=4, attachment=attachment, dtype="f4")
    return np.frombuffer(raw, np.float32).reshape(h, w, 4)[::-1]
