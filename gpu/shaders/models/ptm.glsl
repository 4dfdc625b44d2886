// ptm hook: Malzbender et al. 2001, L(u, v) = a0 u^2 + a1 v^2 + a2 u v + a3 u + a4 v + a5, (u, v) = (lx, ly).
// u_params layers field * 2 + {0, 1} = (a0, a1, a2, a3), (a4, a5, -, -) (pinned layout coeffs [V, H, W, 6]).
vec4 ptm_a;
vec2 ptm_b;

void model_load(int field, ivec2 texel) {
    ptm_a = param_fetch(ivec3(texel, field * 2));
    ptm_b = param_fetch(ivec3(texel, field * 2 + 1)).xy;
}

float model_luminance(vec3 l, vec3 v, ivec4 light_ids, vec4 light_w) {
    float u = l.x, w = l.y;
    return dot(ptm_a, vec4(u * u, w * w, u * w, u)) + ptm_b.x * w + ptm_b.y;
}
