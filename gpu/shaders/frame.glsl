// Tangent frame and surface lookups shared by the shading program (Meseth et al. 2003, 5.2-5.3).
// Frame: x = tangent (increasing u), z = normal, y = z cross x; directions point away from the surface.

uniform float u_tiling;        // texture repetitions over the uv range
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
