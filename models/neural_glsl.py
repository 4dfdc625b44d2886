"""The ``neural`` decoder written out as straight-line GLSL, its weights as literals: the hook's fast path.

``gpu/shaders/models/neural.glsl`` evaluates the decoder of :mod:`btfbench.models.neural`,

    Y(l, v) = w_out . h_L + b_out,     h_k = relu(W_k h_{k-1} + b_k),     h_0 = (z, l, v),

either from the decoder texture ``u_shared`` in loops (any size), or, for a decoder of at most
:data:`MAX_WRITTEN_WEIGHTS` weights in at most :data:`MAX_WRITTEN_LAYERS` layers, from the code this module
writes: the build defines ``NN_FIRST`` (the latent part of the first layer, ``b_0 + W_0[latent rows] z``, once
per texel tap in ``model_load``) and ``NN_DECODE`` (the rest, per light).  Every multiply-add is one statement with its weights as a ``vec4``
literal, so the GLSL compiler sees no loop and no memory read: on llvmpipe (Mesa's CPU rasteriser, which
neither unrolls the nested loops nor folds a constant array indexed in them) this is several times faster than
the loops over a texture, a uniform array or a constant array (``benchmarks/bench_render.py``).  The arithmetic
is the loops' (float32, the same terms); only the order of the additions inside a layer may differ.

Literals: each float32 weight is written as its shortest decimal that reads back as the same float32
(``numpy.format_float_scientific(unique=True)``), so the program holds the stored weights exactly; the
weights are the fit's as the shader stores them (:func:`btfbench.gpu.packing.pack_fit` hands ``gpu_layout`` the
shared arrays rounded to half at ``f16`` and ``u8``).  A decoder with a non-finite weight (no literal exists
for it) is not written out: the hook falls back to the texture.  Zero weight groups (the padding of a width
that is not a multiple of 4, and exact zeros) are left out: adding ``0 * h`` for a finite ``h`` changes nothing.

Names the code uses (declared by the hook): ``z[PARAM_GROUPS]`` (the texel's latent, ``vec4``), ``nn_first``
``[HIDDEN_GROUPS]`` (``vec4``, written by ``NN_FIRST``, read by ``NN_DECODE``), ``l`` and ``v`` (``vec3``,
tangent frame, z = normal); ``NN_DECODE`` ends in ``return`` of the luminance.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAX_WRITTEN_WEIGHTS", "MAX_WRITTEN_LAYERS", "decoder_defines", "glsl_float"]

#: Decoders of at most this many weights and biases and at most :data:`MAX_WRITTEN_LAYERS` hidden layers are
#: written out (``NN_FIRST`` / ``NN_DECODE``); larger ones are read from the decoder texture in loops, whose
#: program is small at any size.  On llvmpipe (Mesa 22.3, LLVM 15) the written programs of the default decoder
#: (latent 8, 2 x 32: 1,569 weights) up to 3 x 64 compile about as fast as the loops, but LLVM's compile time
#: grows much faster than the code beyond that (4 x 64 takes minutes).
MAX_WRITTEN_WEIGHTS = 10_000
#: See :data:`MAX_WRITTEN_WEIGHTS`.
MAX_WRITTEN_LAYERS = 3

_COMPONENTS = "xyzw"


def glsl_float(x) -> str:
    """GLSL literal of float32 ``x``: the shortest decimal that reads back as the same float32 (``ValueError`` for
    a non-finite value)."""
    x = np.float32(x)
    if not np.isfinite(x):
        raise ValueError(f"no GLSL literal for {x}")
    return np.format_float_scientific(x, unique=True, trim="0")


def _vec4(a) -> str:
    return "vec4(" + ", ".join(glsl_float(x) for x in a) + ")"


def _groups(row: np.ndarray, groups: int) -> np.ndarray:
    """``[hidden]`` -> ``[groups, 4]`` float32, zero padded."""
    out = np.zeros(4 * groups, np.float32)
    out[:row.shape[0]] = row
    return out.reshape(groups, 4)


def decoder_defines(model, params: dict) -> dict[str, str]:
    """``{"NN_FIRST": code, "NN_DECODE": code}`` for ``model`` (a :class:`btfbench.models.neural.Neural`) with the
    decoder arrays ``params`` (``w0 [latent + 6, hidden]``, ``b0`` ... ``w_out [hidden]``, ``b_out [1]``, float32 as
    stored), or ``{}`` where the hook reads the texture instead (more than :data:`MAX_WRITTEN_WEIGHTS` weights or
    :data:`MAX_WRITTEN_LAYERS` layers, or a non-finite weight)."""
    c, width, depth = model.latent, model.hidden, model.layers
    names = [f"{kind}{k}" for k in range(depth) for kind in ("w", "b")] + ["w_out", "b_out"]
    arrays = {k: np.asarray(params[k], np.float32) for k in names}
    too_large = depth > MAX_WRITTEN_LAYERS or sum(a.size for a in arrays.values()) > MAX_WRITTEN_WEIGHTS
    if too_large or not all(np.isfinite(a).all() for a in arrays.values()):
        return {}
    groups = -(-width // 4)
    w0 = arrays["w0"].reshape(c + 6, width)

    def dense(target, bias, inputs) -> list[str]:
        """``target(g) = bias(g) + sum_i input_i * W[i, 4g:4g + 4]`` as statements, per group ``g``; ``target``,
        ``bias``: group -> GLSL; ``inputs``: (GLSL scalar, row ``W[i]``) pairs."""
        out = []
        for g in range(groups):
            out.append(f"{target(g)} = {bias(g)};")
            for scalar, row in inputs:
                w = _groups(row, groups)[g]
                if np.any(w != 0):
                    out.append(f"{target(g)} += {scalar} * {_vec4(w)};")
        return out

    def relu(name: str) -> list[str]:
        return [f"{name}[{g}] = max({name}[{g}], vec4(0.0));" for g in range(groups)]

    b0 = _groups(arrays["b0"].reshape(width), groups)
    first = dense(lambda g: f"nn_first[{g}]", lambda g: _vec4(b0[g]),
                  [(f"z[{i >> 2}].{_COMPONENTS[i & 3]}", w0[i]) for i in range(c)])
    directions = [f"{d}.{a}" for d in "lv" for a in "xyz"]
    decode = [f"vec4 nn_h0[{groups}];"]
    decode += dense(lambda g: f"nn_h0[{g}]", lambda g: f"nn_first[{g}]",
                    [(s, w0[c + j]) for j, s in enumerate(directions)])
    decode += relu("nn_h0")
    for k in range(1, depth):
        w = arrays[f"w{k}"].reshape(width, width)
        b = _groups(arrays[f"b{k}"].reshape(width), groups)
        decode.append(f"vec4 nn_h{k}[{groups}];")
        decode += dense(lambda g, k=k: f"nn_h{k}[{g}]", lambda g, b=b: _vec4(b[g]),
                        [(f"nn_h{k - 1}[{i >> 2}].{_COMPONENTS[i & 3]}", w[i]) for i in range(width)])
        decode += relu(f"nn_h{k}")
    w_out = _groups(arrays["w_out"].reshape(width), groups)
    last = depth - 1
    decode.append(f"float nn_y = {glsl_float(arrays['b_out'].reshape(-1)[0])};")
    decode += [f"nn_y += dot(nn_h{last}[{g}], {_vec4(w_out[g])});" for g in range(groups)
               if np.any(w_out[g] != 0)]
    decode.append("return nn_y;")
    return {"NN_FIRST": " ".join(first), "NN_DECODE": " ".join(decode)}
