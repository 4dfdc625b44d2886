// ptm hook: Malzbender et al. 2001, a polynomial of degree PTM_ORDER in (u, v) = (lx, ly) per view and texel.
// coeffs [V, H, W, (PTM_ORDER + 1)(PTM_ORDER + 2) / 2] in PARAM_GROUPS RGBA layers per field (layer
// field * PARAM_GROUPS + g), highest degree first; degree d holds u^d, v^d, u^(d-1) v, ..., u v^(d-1)
// (btfbench.models.ptm.ptm_basis).  PTM_ORDER 2, the paper's biquadratic (the pinned layout coeffs [V, H, W, 6]):
// L = a0 u^2 + a1 v^2 + a2 u v + a3 u + a4 v + a5 in layers (a0, a1, a2, a3), (a4, a5, -, -).
#ifndef PTM_ORDER
#define PTM_ORDER 2
#endif

vec4 ptm_c[PARAM_GROUPS];

void model_load(int field, ivec2 texel) {
    for (int g = 0; g < PARAM_GROUPS; ++g) {
        ptm_c[g] = param_fetch(ivec3(texel, field * PARAM_GROUPS + g));   // any storage precision
    }
}

float ptm_pow(float x, int n) {   // x^n for 0 <= n <= PTM_ORDER (GLSL pow is undefined for x < 0)
    float r = 1.0;
    for (int k = 0; k < PTM_ORDER; ++k) {
        if (k < n) r *= x;
    }
    return r;
}

float ptm_coeff(int i) {
    vec4 c = ptm_c[i / 4];
    int k = i - 4 * (i / 4);
    return k == 0 ? c.x : (k == 1 ? c.y : (k == 2 ? c.z : c.w));
}

float model_luminance(vec3 l, vec3 v, ivec4 light_ids, vec4 light_w) {
    float u = l.x, w = l.y;
#if PTM_ORDER == 2
    return dot(ptm_c[0], vec4(u * u, w * w, u * w, u)) + ptm_c[1].x * w + ptm_c[1].y;
#else
    float y = 0.0;
    int i = 0;
    for (int d = PTM_ORDER; d >= 1; --d) {
        y += ptm_coeff(i) * ptm_pow(u, d) + ptm_coeff(i + 1) * ptm_pow(w, d);
        i += 2;
        for (int j = 1; j < d; ++j) {
            y += ptm_coeff(i) * ptm_pow(u, d - j) * ptm_pow(w, j);
            i += 1;
        }
    }
    return y + ptm_coeff(i);
#endif
}
