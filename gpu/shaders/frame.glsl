// Tangent frame and surface lookups shared by the shading program (Meseth et al. 2003, 5.2-5.3).
// Frame: x = tangent (increasing u), z = normal, y = z cross x; directions point away from the surface.

uniform vec2 u_tiling;         // texture repetitions over the uv range, (along u, along v)
uniform ivec2 u_texels;        // (W, H) of the BTF sample
#if USE_INDEX
uniform isampler2D u_index;    // [H', W'] of (row, column) texel coordinates into the sample
#endif

// Orthonormal frame from the interpolated normal and tangent (Gram-Schmidt), columns (T, B, N).
mat3 tangent_frame(vec3 normal, vec3 tangent) {
    vec3 n = normalize(normal);
    vec3 t = normalize(tangent - n * dot(n, tangent));
    return mat3(t, cross(n, t), n);
}

// World vector -> tangent frame.
vec3 to_tangent(mat3 tbn, vec3 w) {
    return vec3(dot(w, tbn[0]), dot(w, tbn[1]), dot(w, tbn[2]));
}

// Texel-centred nearest lookup: uv -> integer texel (x = column, y = row) of the sample, wrapping (tiling).
// With an index texture (BTF texture synthesis) the uv first selects an index texel, whose stored
// (row, column) is the sample texel used (dependent lookup).
ivec2 texel_of(vec2 uv_tiled) {
    vec2 f = fract(uv_tiled);
#if USE_INDEX
    ivec2 isize = textureSize(u_index, 0);
    ivec2 it = min(ivec2(floor(f * vec2(isize))), isize - 1);
    ivec2 rc = texelFetch(u_index, it, 0).xy;
    return ivec2(rc.y, rc.x);
#else
    return min(ivec2(floor(f * vec2(u_texels))), u_texels - 1);
#endif
}

// Texel filter (build define TEXEL_FILTER): 0 = nearest, one tap; 1 = bilinear, the 4 texels around the
// uv with weights (1-fx)(1-fy), fx(1-fy), (1-fx)fy, fx fy, wrapping at the edges (texel i's centre at
// (i + 0.5) / n).  The program blends the model's OUTPUT at the taps, never its parameters (valid for
// non-linear models).  With an index texture the stencil is over the index texels, each tap the sample
// texel its index texel stores.  gpu/reference.py (bilinear_stencil) computes the same in float32.
#ifndef TEXEL_FILTER
#define TEXEL_FILTER 0
#endif
#if TEXEL_FILTER
const int N_TAPS = 4;
#else
const int N_TAPS = 1;
#endif

// (column, row) of the sample texel at texel t of the stencil's grid (the index, or the sample itself).
ivec2 stencil_texel(ivec2 t) {
#if USE_INDEX
    ivec2 rc = texelFetch(u_index, t, 0).xy;
    return ivec2(rc.y, rc.x);
#else
    return t;
#endif
}

void texel_taps(vec2 uv_tiled, out ivec2 taps[N_TAPS], out float weights[N_TAPS]) {
#if TEXEL_FILTER
    vec2 f = fract(uv_tiled);
#if USE_INDEX
    ivec2 size = textureSize(u_index, 0);
#else
    ivec2 size = u_texels;
#endif
    vec2 x = f * vec2(size) - 0.5;
    vec2 x0 = floor(x);
    vec2 fr = x - x0;
    ivec2 lo = (ivec2(x0) + size) % size;      // x0 >= -1: both operands non-negative
    ivec2 hi = (lo + 1) % size;
    taps[0] = stencil_texel(lo);
    taps[1] = stencil_texel(ivec2(hi.x, lo.y));
    taps[2] = stencil_texel(ivec2(lo.x, hi.y));
    taps[3] = stencil_texel(hi);
    weights[0] = (1.0 - fr.x) * (1.0 - fr.y);
    weights[1] = fr.x * (1.0 - fr.y);
    weights[2] = (1.0 - fr.x) * fr.y;
    weights[3] = fr.x * fr.y;
#else
    taps[0] = texel_of(uv_tiled);
    weights[0] = 1.0;
#endif
}
