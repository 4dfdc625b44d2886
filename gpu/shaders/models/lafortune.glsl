// lafortune hook: McAllister et al. 2002, per texel over all views and lights,
// Y(l, v) = (rho_d + sum_i rho_s,i max(Cx lx vx + Cy ly vy + Cz lz vz, 0)^n_i) * max(lz, 0)   (luminance)
// (the light's cosine only with LAFORTUNE_COSINE = 1, models/lafortune.py's default; 0: fits made without it).
// u_params layers g of field 0: flat (rho_s, Cx, Cy, Cz, n) per lobe, then rho_d (gpu/packing.py).
#include "../lobe.glsl"

#ifndef LAFORTUNE_COSINE
#define LAFORTUNE_COSINE 1
#endif

vec4 laf_groups[PARAM_GROUPS];

float laf_param(int f) { return laf_groups[f >> 2][f & 3]; }

void model_load(int field, ivec2 texel) {
    for (int g = 0; g < PARAM_GROUPS; ++g) laf_groups[g] = param_fetch(ivec3(texel, g));
}

float model_luminance(vec3 l, vec3 v, ivec4 light_ids, vec4 light_w) {
    float y = laf_param(5 * LOBES);
    for (int i = 0; i < LOBES; ++i) {
        vec3 c = vec3(laf_param(5 * i + 1), laf_param(5 * i + 2), laf_param(5 * i + 3));
        y += laf_param(5 * i) * safe_pow(dot(c * l, v), laf_param(5 * i + 4));
    }
#if LAFORTUNE_COSINE
    y *= max(l.z, 0.0);
#endif
    return y;
}
