// neural hook: a per-texel latent code z decoded by one ReLU MLP shared by the material (models/neural.py),
//     Y(l, v) = w_out . h_L + b_out,   h_k = relu(W_k h_{k-1} + b_k),   h_0 = (z, l, v)
// with l, v the tangent-frame light and (exact, not interpolated: the decoder is continuous in v) view.
// u_params layers g = latent 4g..4g+3 (one field, PARAM_GROUPS = ceil(LATENT / 4)).
// u_shared: the decoder, texel (column g, row r) = row r of a weight matrix or bias, entries 4g..4g+3
// (Neural.decoder_rows): rows 0..LATENT+5 = W0 (latent, l xyz, v xyz), row LATENT+6 = b0; per hidden layer
// k >= 1: HIDDEN rows of W_k and one of b_k; then w_out (one row) and b_out (column 0, .x) in the last row.
// The latent part of the first layer does not depend on l or v: model_load folds it into nn_first once per
// texel tap, so each light costs 6 + HIDDEN * (HIDDEN_LAYERS - 1) + 1 rows of HIDDEN_GROUPS fetches.
// Build defines NN_FIRST and NN_DECODE (models/neural_glsl.py, for decoders up to its MAX_WRITTEN_WEIGHTS and
// MAX_WRITTEN_LAYERS): the same network written out as straight-line code with the weights as literals, used
// instead of the texture loops below (several times faster on llvmpipe, which neither unrolls these loops nor
// folds their reads into constants).
vec4 nn_first[HIDDEN_GROUPS];

#if defined(NN_FIRST) && defined(NN_DECODE)
void model_load(int field, ivec2 texel) {
    vec4 z[PARAM_GROUPS];
    for (int q = 0; q < PARAM_GROUPS; ++q) z[q] = param_fetch(ivec3(texel, field * PARAM_GROUPS + q));
    NN_FIRST
}

float model_luminance(vec3 l, vec3 v, ivec4 light_ids, vec4 light_w) {
    NN_DECODE
}
#else
uniform sampler2D u_shared;

const int NN_FIRST_BIAS = LATENT + 6;
const int NN_OUT_ROW = LATENT + 7 + (HIDDEN_LAYERS - 1) * (HIDDEN + 1);

vec4 nn_w(int row, int g) { return texelFetch(u_shared, ivec2(g, row), 0); }

void model_load(int field, ivec2 texel) {
    vec4 z[PARAM_GROUPS];
    for (int q = 0; q < PARAM_GROUPS; ++q) z[q] = param_fetch(ivec3(texel, field * PARAM_GROUPS + q));
    for (int g = 0; g < HIDDEN_GROUPS; ++g) {
        vec4 acc = nn_w(NN_FIRST_BIAS, g);
        for (int i = 0; i < LATENT; ++i) acc += z[i >> 2][i & 3] * nn_w(i, g);
        nn_first[g] = acc;
    }
}

float model_luminance(vec3 l, vec3 v, ivec4 light_ids, vec4 light_w) {
    vec4 h[HIDDEN_GROUPS];
    for (int g = 0; g < HIDDEN_GROUPS; ++g) {
        vec4 acc = nn_first[g];
        acc += l.x * nn_w(LATENT, g) + l.y * nn_w(LATENT + 1, g) + l.z * nn_w(LATENT + 2, g);
        acc += v.x * nn_w(LATENT + 3, g) + v.y * nn_w(LATENT + 4, g) + v.z * nn_w(LATENT + 5, g);
        h[g] = max(acc, vec4(0.0));
    }
    for (int k = 1; k < HIDDEN_LAYERS; ++k) {
        int base = LATENT + 7 + (k - 1) * (HIDDEN + 1);
        vec4 next[HIDDEN_GROUPS];
        for (int g = 0; g < HIDDEN_GROUPS; ++g) {
            vec4 acc = nn_w(base + HIDDEN, g);
            for (int i = 0; i < HIDDEN; ++i) acc += h[i >> 2][i & 3] * nn_w(base + i, g);
            next[g] = max(acc, vec4(0.0));
        }
        h = next;
    }
    float y = nn_w(NN_OUT_ROW + 1, 0).x;
    for (int g = 0; g < HIDDEN_GROUPS; ++g) y += dot(h[g], nn_w(NN_OUT_ROW, g));
    return y;
}
#endif
