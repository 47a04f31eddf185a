#version 330 core
// A full-viewport quad from gl_VertexID (no vertex buffer): one fragment per texel of the target.
void main() {
    vec2 p = vec2(float(gl_VertexID & 1), float((gl_VertexID >> 1) & 1));
    gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}
