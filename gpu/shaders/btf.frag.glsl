#version 450 core
// The one BTF shading program for every model (Meseth, Mueller, Klein 2003, eq. 3):
//
//     L_o(x, v) = sum_{v' in N(v)} w_v'(v) sum_{l in L} RF_v'(x, l) L_i(l) [n . l > 0]
//
// N(v): the 4 measured views nearest to v with bilinear weights w (view cube maps, view_interp.glsl).
// The cosine factor: measured BTF values -- and so every model's luminance fitted to them -- already
// contain the foreshortening of the incident light (a BTF is exitant radiance over the irradiance of the
// light at normal incidence).  Multiplying by (n . l) again would darken grazing lights twice, and a plane
// rendered at a measured view and light would no longer reproduce the data.  So (n . l) enters only as the
// paper's test "lights with n . l <= 0 contribute nothing" (5.3).  gpu/reference.py does the same.
//
// Colour: luminance models return Y, multiplied by the texel's average colour of that field (paper, 4);
// RGB_NATIVE models (raw) return RGB.  L_i: RGB irradiance at normal incidence (directional), or point
// light intensity / distance^2.
//
// Build-time defines (gpu/packing.py): MODEL (hook file models/{MODEL}.glsl), PER_VIEW, PARAM_GROUPS,
// N_LIGHT_SAMPLES, LIGHT_INTERP, RGB_NATIVE, USE_INDEX, N_LIGHTS and the hook's own (LOBES, COMPONENTS...);
// PARAM_QUANT, QUANT_COLOUR (8-bit storage: hooks read parameters through param_fetch, which dequantises);
// TEXEL_FILTER (frame.glsl: 0 nearest texel, 1 the model's outputs at the 4 nearest texels blended bilinearly).
// N_LIGHTS is compiled in (one program per light count): a loop bounded by a uniform runs ~4x slower
// on llvmpipe than the unrolled constant loop.
#ifndef LIGHT_INTERP
#define LIGHT_INTERP 0
#endif
#ifndef RGB_NATIVE
#define RGB_NATIVE 0
#endif
#ifndef USE_INDEX
#define USE_INDEX 0
#endif
#ifndef PARAM_QUANT
#define PARAM_QUANT 0
#endif

in vec3 f_position;
in vec3 f_normal;
in vec3 f_tangent;
in vec2 f_uv;
out vec4 out_colour;

uniform sampler2DArray u_params;      // per-field parameter groups, layer = field * PARAM_GROUPS + g
#if !RGB_NATIVE
uniform sampler2DArray u_colour;      // average colour per texel and field, layer = field
#endif
uniform samplerCube u_view_a;         // view interpolation (id0, w0, id1, w1)
uniform samplerCube u_view_b;         // view interpolation (id2, w2, id3, w3)
#if LIGHT_INTERP
uniform samplerCube u_light_a;        // the same over the measured light directions
uniform samplerCube u_light_b;
#endif

uniform int u_orthographic;           // plane scene: constant view direction u_view_dir
uniform vec3 u_view_dir;
uniform vec3 u_eye;
uniform vec4 u_light_pos[N_LIGHTS];   // w = 0: direction towards the light; w = 1: position
uniform vec3 u_light_rgb[N_LIGHTS];

#if PARAM_QUANT
// 8-bit storage (gpu/storage.py): UNORM codes c / 255, value = code * |scale| + offset, then exp2 where the
// scale is negative (a channel stored as log2, code 0 exactly 0).  Column = parameter layer, or QUANT_COLOUR + field for the
// colour; row 0 the scale, row 1 the offset.
uniform sampler2D u_quant;

vec4 dequantise(vec4 code, int column) {
    vec4 scale = texelFetch(u_quant, ivec2(column, 0), 0);
    vec4 x = code * abs(scale) + texelFetch(u_quant, ivec2(column, 1), 0);
    // a log2 channel (negative scale): exp2, and code 0 is exactly 0 (a null lobe)
    vec4 e = mix(vec4(0.0), exp2(x), greaterThan(code, vec4(0.0)));
    return mix(x, e, lessThan(scale, vec4(0.0)));
}
#endif

// A parameter texel as the model's hook reads it (layer = field * PARAM_GROUPS + g), in every precision.
vec4 param_fetch(ivec3 c) {
#if PARAM_QUANT
    return dequantise(texelFetch(u_params, c, 0), c.z);
#else
    return texelFetch(u_params, c, 0);
#endif
}

#if !RGB_NATIVE
vec3 colour_fetch(ivec3 c) {
#if PARAM_QUANT
    return dequantise(texelFetch(u_colour, c, 0), QUANT_COLOUR + c.z).rgb;
#else
    return texelFetch(u_colour, c, 0).rgb;
#endif
}
#endif

#include "frame.glsl"
#include "view_interp.glsl"
#include "models/{MODEL}.glsl"

void main() {
    mat3 tbn = tangent_frame(f_normal, f_tangent);
    ivec2 taps[N_TAPS];
    float tap_w[N_TAPS];
    texel_taps(f_uv * u_tiling, taps, tap_w);

    vec3 v_world = u_orthographic != 0 ? u_view_dir : normalize(u_eye - f_position);
    vec3 v = to_tangent(tbn, v_world);
    // Beyond the horizon (interpolated normals at silhouettes) the view is folded onto it.
    v.z = max(v.z, 0.0);
    v = length(v) > 1e-8 ? normalize(v) : vec3(0.0, 0.0, 1.0);

    // Lights in the tangent frame, their irradiance and (pca, raw) measured-light neighbours, once per
    // pixel.  N_LIGHTS is a compile-time constant, so these loops unroll and the arrays live in registers.
    vec3 l_dir[N_LIGHTS];
    vec3 l_rgb[N_LIGHTS];
    ivec4 l_ids[N_LIGHTS];
    vec4 l_w[N_LIGHTS];
    for (int i = 0; i < N_LIGHTS; ++i) {
        vec4 lp = u_light_pos[i];
        vec3 to_light = lp.w > 0.5 ? lp.xyz - f_position : lp.xyz;
        float falloff = lp.w > 0.5 ? 1.0 / max(dot(to_light, to_light), 1e-12) : 1.0;
        l_dir[i] = to_tangent(tbn, normalize(to_light));
        // n . l <= 0: no contribution (paper 5.3)
        l_rgb[i] = l_dir[i].z > 0.0 ? u_light_rgb[i] * falloff : vec3(0.0);
        l_ids[i] = ivec4(0);
        l_w[i] = vec4(0.0);
#if LIGHT_INTERP
        interp4(u_light_a, u_light_b, l_dir[i], l_ids[i], l_w[i]);
#endif
    }

#if PER_VIEW
    ivec4 view_ids;
    vec4 view_w;
    interp4(u_view_a, u_view_b, v, view_ids, view_w);
    const int n_views = 4;
#else
    // Per-texel models (lafortune) evaluate the continuous view direction in one field.
    ivec4 view_ids = ivec4(0);
    vec4 view_w = vec4(1.0, 0.0, 0.0, 0.0);
    const int n_views = 1;
#endif

    vec3 radiance = vec3(0.0);
    for (int k = 0; k < n_views; ++k) {
        // No skip of zero weights: the branch-free loop is ~15 % faster on llvmpipe, and a zero weight times
        // the (finite) value of a valid field id adds exactly 0.
        int field = view_ids[k];
        vec3 field_sum = vec3(0.0);
        // the model's radiance at each texel tap, blended with the filter's weights (one tap: nearest)
        for (int t = 0; t < N_TAPS; ++t) {
            model_load(field, taps[t]);
            vec3 tap_sum = vec3(0.0);
            for (int i = 0; i < N_LIGHTS; ++i) {
                if (l_dir[i].z <= 0.0) continue;
#if RGB_NATIVE
                tap_sum += model_rgb(l_dir[i], v, l_ids[i], l_w[i]) * l_rgb[i];
#else
                tap_sum += model_luminance(l_dir[i], v, l_ids[i], l_w[i]) * l_rgb[i];
#endif
            }
#if !RGB_NATIVE
            tap_sum *= colour_fetch(ivec3(taps[t], field));
#endif
            field_sum += tap_w[t] * tap_sum;
        }
        radiance += view_w[k] * field_sum;
    }
    out_colour = vec4(radiance, 1.0);
}
