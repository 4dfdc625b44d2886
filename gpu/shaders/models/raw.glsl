// raw hook: the measured RGB itself, RF_v(x, l_j) = rgb[field, y, x, j], interpolated over the 4 measured
// lights nearest to l.  u_params layer = field; light j is the tile (j % RAW_TILES_X, j / RAW_TILES_X).
ivec2 raw_texel;
int raw_field;

void model_load(int field, ivec2 texel) {
    raw_field = field;
    raw_texel = texel;
}

vec3 model_rgb(vec3 l, vec3 v, ivec4 light_ids, vec4 light_w) {
    vec3 rgb = vec3(0.0);
    for (int q = 0; q < 4; ++q) {
        if (light_w[q] <= 0.0) continue;
        int j = light_ids[q];
        ivec2 tile = ivec2(j % RAW_TILES_X, j / RAW_TILES_X) * u_texels;
        rgb += light_w[q] * texelFetch(u_params, ivec3(raw_texel + tile, raw_field), 0).rgb;
    }
    return rgb;
}
