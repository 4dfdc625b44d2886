#version 300 es
// Compositing pass of the browser viewer (btfbench.gpu.webgl): a panel's frame to the canvas.
// Image mode: exposure x linear radiance, sRGB-encoded (the same transfer as btfbench render's PNG).
// Heat map: |sRGB(panel) - sRGB(reference)| averaged over R, G, B, divided by u_heat_range, through a
// black -> violet -> red -> orange -> pale yellow ramp (0 black, >= u_heat_range pale yellow).
// u_encoded: the frames are already exposure-scaled sRGB (8-bit render target, see epilogue.frag.glsl).
precision highp float;
precision highp int;
precision highp sampler2D;

#include "srgb.glsl"

uniform sampler2D u_image;
uniform sampler2D u_reference;
uniform int u_encoded;
uniform int u_heat;
uniform float u_exposure;
uniform float u_heat_range;

in vec2 v_uv;
out vec4 out_colour;

vec3 displayed(vec4 c) {
    return u_encoded != 0 ? c.rgb : viewer_srgb_encode(c.rgb * u_exposure);
}

vec3 heat(float t) {
    float s = clamp(t, 0.0, 1.0) * 4.0;
    vec3 c0 = vec3(0.0), c1 = vec3(0.28, 0.0, 0.45), c2 = vec3(0.8, 0.08, 0.25), c3 = vec3(1.0, 0.6, 0.0),
         c4 = vec3(1.0, 1.0, 0.85);
    if (s < 1.0) return mix(c0, c1, s);
    if (s < 2.0) return mix(c1, c2, s - 1.0);
    if (s < 3.0) return mix(c2, c3, s - 2.0);
    return mix(c3, c4, s - 3.0);
}

void main() {
    vec4 a = texture(u_image, v_uv);
    if (u_heat == 0) {
        out_colour = vec4(displayed(a), 1.0);
        return;
    }
    vec3 d = abs(displayed(a) - displayed(texture(u_reference, v_uv)));
    out_colour = vec4(heat((d.r + d.g + d.b) / (3.0 * u_heat_range)), 1.0);
}
