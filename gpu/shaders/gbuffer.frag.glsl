#version 450 core
// G-buffer pass for the CPU reference (gpu/reference.py): the rasterised surface attributes only, so that
// the reference shades exactly the pixels GL covers without sharing any of the shading code.
in vec3 f_position;
in vec3 f_normal;
in vec3 f_tangent;
in vec2 f_uv;
layout(location = 0) out vec4 g_position_u;   // (world position, u)
layout(location = 1) out vec4 g_normal_v;     // (interpolated normal, v)
layout(location = 2) out vec4 g_tangent;      // (interpolated tangent, coverage 1)

void main() {
    g_position_u = vec4(f_position, f_uv.x);
    g_normal_v = vec4(f_normal, f_uv.y);
    g_tangent = vec4(f_tangent, 1.0);
}
