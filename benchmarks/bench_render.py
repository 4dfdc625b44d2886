"""Frame time of the BTF shader per model and texture dtype (paper section 6: real-time rendering).

    python benchmarks/bench_render.py                       # 512 x 512, every model, f32 and f16
    python benchmarks/bench_render.py --size 1920x1080 --texels 256 --frames 200   # on a real GPU

Renders the sphere (or ``--scene``) filling most of the frame with random parameters of each model
(:func:`btfbench.models.testing.random_fit`; the cost does not depend on the values), ``--lights`` directional lights, the view/light cube maps at
``--cube`` texels per face.  Timing: ``--warmup`` frames first (shader compilation, texture upload), then
``--frames`` draws followed by one glFinish; ms/frame = elapsed / frames; with ``--repeat R`` every
(model, dtype, filter) is timed in R rounds over all of them in turn and ms/frame is its fastest round (each
round's time is listed), which keeps a change of the machine's load from falling on one model only.  Prints one
line per (model, dtype, filter) with ms/frame, frames/s and the texture memory in bytes.  On a machine shared with other jobs
(llvmpipe renders on the CPU) the numbers are noisy; run it twice, and compare with the ``bare-klobe``
calibration line of the same run.  ``--scene plane`` (the full frame at one view: coherent fetches) runs
faster per frame on llvmpipe than the sphere (view ids and texture layers change from pixel to pixel).
Texels: ``--filter nearest`` (the default, the paper's one texel per pixel) or ``bilinear`` (the renderer's own
default: the model evaluated at the 4 texels around each pixel and blended); ``--filter nearest,bilinear``
measures both.

Every model's frame time is also given as a ratio to klobe(k=``--lobes``) of the same dtype and filter in the
same run (column ``vs klobe``), the baseline the neural frame-time goal is stated against.  ``neural`` is timed
on the hook's default path (the decoder written out with its weights as literals,
:mod:`btfbench.models.neural_glsl`) and, as ``neural[loops]``, on its loops over the decoder texture (the path
of decoders too large to write out), unless ``--no-neural-loops``; its frames are compared with the CPU reference
(:func:`btfbench.gpu.reference.shade`, float64) and with each other (max absolute difference).

    python benchmarks/bench_render.py --size 256 --models klobe,neural --dtypes f32 --filter nearest,bilinear --repeat 3
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from btfbench.data.directions import ubo2003  # noqa: E402
from btfbench.gpu.context import get_context  # noqa: E402
from btfbench.gpu.reference import shade  # noqa: E402
from btfbench.gpu.renderer import GLRenderer, plane_view_projection  # noqa: E402
from btfbench.gpu.scene import Camera, Light, image_size  # noqa: E402
from btfbench.models import neural_glsl  # noqa: E402
from btfbench.models.testing import model_options, random_fit  # noqa: E402
import harness  # noqa: E402  (machine, versions, peak RSS, --json)


def bench_fit(model_id: str, texels: int, lobes: int, components: int, seed: int = 0):
    """A fit with random parameters of ``model_id`` (:func:`btfbench.models.testing.random_fit`; ubo2003 views and
    lights), ``lobes`` / ``components`` where the model has that option."""
    opts = model_options(model_id, lobes=lobes, components=components)
    return random_fit(model_id, ubo2003(), texels, texels, np.random.default_rng(seed), **opts)


# Calibration only (not a renderer): the bare 4-view, 2-lobe klobe fragment shader -- fixed view ids, no cube
# maps, no tangent frame -- to put the numbers of a busy, shared machine into proportion.
BARE_FRAGMENT = """#version 450 core
in vec2 f_uv;
out vec4 out_colour;
uniform sampler2DArray u_params;
uniform sampler2DArray u_colour;
void main() {
    ivec2 size = textureSize(u_params, 0).xy;
    ivec2 texel = min(ivec2(fract(f_uv) * vec2(size)), size - 1);
    vec3 l = normalize(vec3(0.3, 0.2, 0.9));
    vec3 acc = vec3(0.0);
    for (int k = 0; k < 4; ++k) {
        float y = 0.0;
        for (int i = 0; i < 2; ++i) {
            vec4 p = texelFetch(u_params, ivec3(texel, k * 2 + i), 0);
            y += pow(max(dot(p.xyz, l), 0.0), p.w);
        }
        acc += 0.25 * y * texelFetch(u_colour, ivec3(texel, k), 0).rgb;
    }
    out_colour = vec4(acc, 1.0);
}
"""


def bench_bare(renderer: GLRenderer, scene: str, camera: Camera, size, frames: int, warmup: int) -> float:
    """Seconds per frame of :data:`BARE_FRAGMENT` on ``renderer``'s klobe textures and mesh."""
    import moderngl

    from btfbench.gpu.program import load_source

    ctx = renderer.ctx
    prog = ctx.program(vertex_shader=load_source("btf.vert.glsl"), fragment_shader=BARE_FRAGMENT)
    prog["u_params"].value, prog["u_colour"].value = 0, 1
    renderer.textures["u_params"].use(0)
    renderer.textures["u_colour"].use(1)
    w, h = image_size(size)
    vp = plane_view_projection() if scene == "plane" else camera.view_projection(aspect=w / h)
    prog["u_view_projection"].write(vp.T.astype(np.float32).tobytes())
    vao = renderer._vao(scene, prog)
    fbo = renderer._fbo(size, "shade")
    fbo.use()
    ctx.enable(moderngl.DEPTH_TEST)

    def draw():
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        vao.render(moderngl.TRIANGLES)

    for _ in range(warmup):
        draw()
    ctx.finish()
    t0 = time.perf_counter()
    for _ in range(frames):
        draw()
    ctx.finish()
    sec = (time.perf_counter() - t0) / frames
    prog.release()
    return sec


@contextlib.contextmanager
def neural_loops():
    """Renderers made inside read the neural decoder from its texture in loops (the written code off)."""
    limit = neural_glsl.MAX_WRITTEN_WEIGHTS
    neural_glsl.MAX_WRITTEN_WEIGHTS = 0
    try:
        yield
    finally:
        neural_glsl.MAX_WRITTEN_WEIGHTS = limit


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", default="512", help="N or WxH")
    p.add_argument("--models", default="klobe,ptm,lafortune,pca,raw,neural")
    p.add_argument("--dtypes", default="f32,f16")
    p.add_argument("--scene", default="sphere", choices=["plane", "sphere", "torus"])
    p.add_argument("--texels", type=int, default=64, help="BTF texels per side (raw uses --raw-texels)")
    p.add_argument("--raw-texels", type=int, default=16, help="raw stores 81 x 81 RGB per texel")
    p.add_argument("--lobes", type=int, default=2)
    p.add_argument("--components", type=int, default=8)
    p.add_argument("--lights", type=int, default=1)
    p.add_argument("--cube", type=int, default=128, help="cube-map texels per face")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--repeat", type=int, default=1,
                   help="timing rounds over every (model, dtype, filter) in turn; ms/frame is the fastest round")
    p.add_argument("--filter", default="nearest",
                   help="texel filter(s), comma separated: nearest (one texel per pixel, the paper's lookup; the "
                        "default) or bilinear (the model evaluated at 4 texels per pixel and blended)")
    p.add_argument("--no-neural-loops", action="store_true",
                   help="time neural on its default path only (not also on the texture loops)")
    a = p.parse_args(argv)
    filters = a.filter.split(",")
    for f in filters:
        if f not in ("nearest", "bilinear"):
            p.error(f"unknown --filter {f!r}; known: nearest, bilinear")
    models = a.models.split(",")
    size = image_size(a.size)
    ctx = get_context()
    print(f"GL: {ctx.info['GL_RENDERER']} ({ctx.info['GL_VERSION']}); {size[0]}x{size[1]} {a.scene}, "
          f"{a.lights} light(s), cube {a.cube}, {a.frames} frames after {a.warmup} warm-up, "
          f"{' and '.join(filters)} texels")
    camera = Camera(50.0, 30.0, distance=2.9)   # the sphere covers ~ 70 % of a square frame
    lights = [Light.directional(30.0 + 10 * i, 40.0 * i) for i in range(a.lights)]
    columns = ["model", "dtype", "filter", "texels", "ms/frame", "fps", "vs klobe", "texture bytes", "rounds (ms)"]
    print(f"{'model':<16}{'dtype':<7}{'filter':<10}{'texels':>7}{'ms/frame':>10}{'fps':>9}{'vs klobe':>10}"
          f"{'texture bytes':>16}")
    rows = []
    if a.lobes == 2 and "klobe" in models:
        r = GLRenderer(bench_fit("klobe", a.texels, 2, a.components), dtype="f16", cube_resolution=a.cube)
        sec = bench_bare(r, a.scene, camera, size, a.frames, a.warmup)
        print(f"{'bare-klobe(k=2)':<16}{'f16':<7}{'nearest':<10}{a.texels:>7}{sec * 1e3:>10.2f}{1.0 / sec:>9.1f}"
              f"{'':>10}{'(calibration)':>16}")
        rows.append(["bare-klobe(k=2)", "f16", "nearest", a.texels, sec * 1e3, 1.0 / sec, None, None, None])
        r.release()
    # klobe first: the ratios of the other models are to its time in the same dtype and filter
    order = (["klobe"] if "klobe" in models else []) + [m for m in models if m != "klobe"]
    entries = []                    # (name, model id, dtype, filter, texels, renderer)
    frames, references = {}, {}     # neural's frames per path, the CPU reference's (gpu/reference.py)
    for model_id in order:
        texels = a.raw_texels if model_id == "raw" else a.texels
        fit = bench_fit(model_id, texels, a.lobes, a.components)
        label = {"klobe": f"klobe(k={a.lobes})", "lafortune": f"lafortune(k={a.lobes})",
                 "pca": f"pca(c={a.components})"}.get(model_id, model_id)
        variants = [(label, contextlib.nullcontext)]
        if model_id == "neural" and not a.no_neural_loops:
            variants.append(("neural[loops]", neural_loops))
        for name, paths in variants:
            for dtype in a.dtypes.split(","):
                for filter in filters:
                    with paths():
                        r = GLRenderer(fit, dtype=dtype, cube_resolution=a.cube)
                    entries.append((name, model_id, dtype, filter, texels, r))
                    if model_id == "neural":
                        frames[name, dtype, filter] = r.render(a.scene, camera, lights, size, filter=filter)[0]
                        if name == label:
                            references[dtype, filter] = shade(fit, r.gbuffer(a.scene, camera, size), camera, lights,
                                                              dtype=dtype, cube_resolution=a.cube, filter=filter)
    # rounds over every entry in turn, so that a change of the machine's load reaches all of them alike
    times = [[] for _ in entries]
    for _ in range(a.repeat):
        for e, (_, _, _, filter, _, r) in enumerate(entries):
            times[e].append(1e3 * r.time_frames(a.scene, camera, lights, size, a.frames, a.warmup, filter=filter))
    klobe_ms = {(dtype, filter): min(t) for (_, m, dtype, filter, _, _), t in zip(entries, times) if m == "klobe"}
    for (name, _, dtype, filter, texels, r), t in zip(entries, times):
        ms = min(t)
        ratio = ms / klobe_ms[dtype, filter] if (dtype, filter) in klobe_ms else None
        shown = "" if ratio is None else f"{ratio:.2f}x"
        rounds = ", ".join(f"{x:.1f}" for x in t)
        print(f"{name:<16}{dtype:<7}{filter:<10}{texels:>7}{ms:>10.2f}{1e3 / ms:>9.1f}{shown:>10}"
              f"{r.texture_bytes:>16,}  {rounds if a.repeat > 1 else ''}", flush=True)
        rows.append([name, dtype, filter, texels, ms, 1e3 / ms, ratio, r.texture_bytes, rounds])
        r.release()
    for (dtype, filter), ref in references.items():
        written = frames["neural", dtype, filter]
        line = (f"neural {dtype} {filter}: max |GL - CPU reference| {np.abs(written - ref).max():.2e} "
                f"(radiance up to {np.abs(ref).max():.2f})")
        if ("neural[loops]", dtype, filter) in frames:
            line += f"; max |written - loops| {np.abs(written - frames['neural[loops]', dtype, filter]).max():.2e}"
        print(line)
    print(f"load average now {os.getloadavg()[0]:.2f} (1 min) on {os.cpu_count()} cores")
    harness.table(f"frame time, {size[0]}x{size[1]} {a.scene}; ms/frame: the fastest of {a.repeat} round(s); vs klobe "
                  f"= ms / klobe(k={a.lobes})'s ms of the same dtype and filter in this run", columns, rows)
    return 0


if __name__ == "__main__":
    harness.run(main, "bench_render")
