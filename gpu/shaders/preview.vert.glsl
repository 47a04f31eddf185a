#version 330 core
// Preview of a baked scene: world-space triangles with per-vertex linear radiance.
uniform mat4 u_mvp;  // projection * view, world -> clip
in vec3 in_position;
in vec3 in_color;
out vec3 v_color;

void main() {
    v_color = in_color;
    gl_Position = u_mvp * vec4(in_position, 1.0);
}
