// klobe hook: Meseth et al. 2003 eq. 1, RF_v(x, l) = sum_i max(<(a_i, b_i, c_i), l>, 0)^n_i.
// u_params layer field * LOBES + i = (a, b, c, n) of lobe i (pinned layout lobes [V, H, W, k, 4]).
#include "../lobe.glsl"

vec4 klobe_lobes[LOBES];

void model_load(int field, ivec2 texel) {
    for (int i = 0; i < LOBES; ++i) klobe_lobes[i] = param_fetch(ivec3(texel, field * LOBES + i));
}

float model_luminance(vec3 l, vec3 v, ivec4 light_ids, vec4 light_w) {
    float y = 0.0;
    for (int i = 0; i < LOBES; ++i) y += safe_pow(dot(klobe_lobes[i].xyz, l), klobe_lobes[i].w);
    return y;
}
