// hsh hook (btfbench-hsh plugin): hemispherical harmonics, Gautron et al. 2004, order 2 or 3.
// u_params layers field * PARAM_GROUPS + g hold coeffs [V, H, W, order^2] in RGBA groups, zero padded:
// PARAM_GROUPS = 1 for order 2 (4 coefficients), 3 for order 3 (9 coefficients).
vec4 hsh_c[3];

void model_load(int field, ivec2 texel) {
    for (int g = 0; g < PARAM_GROUPS; ++g) {
        hsh_c[g] = param_fetch(ivec3(texel, field * PARAM_GROUPS + g));   // any storage precision
    }
}

float model_luminance(vec3 l, vec3 v, ivec4 light_ids, vec4 light_w) {
    const float PI = 3.14159265358979;
    float z = clamp(l.z, 0.0, 1.0);
    float t = z / (1.0 + z);
    float s = sqrt(t);
    float c1 = 2.0 * z - 1.0;
    vec4 h0 = vec4(1.0 / sqrt(2.0 * PI), sqrt(6.0 / PI) * l.y * s, sqrt(3.0 / (2.0 * PI)) * c1, sqrt(6.0 / PI) * l.x * s);
    float y = dot(hsh_c[0], h0);
#if PARAM_GROUPS == 3
    float k = sqrt(30.0 / PI);
    vec4 h1 = vec4(k * 2.0 * l.x * l.y * t, k * l.y * c1 * s, sqrt(5.0 / (2.0 * PI)) * (6.0 * z * z - 6.0 * z + 1.0),
                   k * l.x * c1 * s);
    float h8 = k * (l.x * l.x - l.y * l.y) * t;
    y += dot(hsh_c[1], h1) + hsh_c[2].x * h8;
#endif
    return y;
}
