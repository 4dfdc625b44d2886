// pca hook: per-field PCA of the reflectance field over the measured lights,
// Y(l_j) = mean[field, j] + weights . basis[field, :, j], interpolated over the 4 measured lights nearest to
// l (light cube maps).  u_params layers field * PARAM_GROUPS + g = weights 4g..4g+3; u_shared row
// field * (PARAM_GROUPS + 1) + g, column j = basis[field, 4g..4g+3, j]; row ... + PARAM_GROUPS = mean.
uniform sampler2D u_shared;

vec4 pca_weights[PARAM_GROUPS];
int pca_field;

void model_load(int field, ivec2 texel) {
    pca_field = field;
    for (int g = 0; g < PARAM_GROUPS; ++g)
        pca_weights[g] = param_fetch(ivec3(texel, field * PARAM_GROUPS + g));
}

float model_luminance(vec3 l, vec3 v, ivec4 light_ids, vec4 light_w) {
    int row = pca_field * (PARAM_GROUPS + 1);
    float y = 0.0;
    for (int q = 0; q < 4; ++q) {
        if (light_w[q] <= 0.0) continue;
        int j = light_ids[q];
        float value = texelFetch(u_shared, ivec2(j, row + PARAM_GROUPS), 0).x;
        for (int g = 0; g < PARAM_GROUPS; ++g) value += dot(pca_weights[g], texelFetch(u_shared, ivec2(j, row + g), 0));
        y += light_w[q] * value;
    }
    return y;
}
