#version 450 core
// Vertex stage shared by the shading and G-buffer programs: passes the world position, the per-vertex
// tangent frame (normal, tangent; the bitangent is rebuilt per fragment) and the uv (Meseth et al. 2003, 5.2).
layout(location = 0) in vec3 in_position;
layout(location = 1) in vec3 in_normal;
layout(location = 2) in vec3 in_tangent;
layout(location = 3) in vec2 in_uv;

uniform mat4 u_view_projection;

out vec3 f_position;
out vec3 f_normal;
out vec3 f_tangent;
out vec2 f_uv;

void main() {
    f_position = in_position;
    f_normal = in_normal;
    f_tangent = in_tangent;
    f_uv = in_uv;
    gl_Position = u_view_projection * vec4(in_position, 1.0);
}
