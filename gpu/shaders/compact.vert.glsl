#version 430
// Third pass of the compaction: one point per entry of the old list; a valid
// entry is drawn at its output position in the new list, carrying its global index.
uniform isampler2D list;      // old list
uniform isampler2D posmap;    // output positions (-1: dropped)
uniform int list_w;
uniform int out_w;
uniform int out_h;
flat out int v_index;

void main() {
    ivec2 p = ivec2(gl_VertexID % list_w, gl_VertexID / list_w);
    int k = texelFetch(posmap, p, 0).r;
    v_index = texelFetch(list, p, 0).r;
    gl_PointSize = 1.0;
    if (k < 0) {
        gl_Position = vec4(2.0, 2.0, 2.0, 1.0);  // clipped
        return;
    }
    vec2 q = (vec2(k % out_w, k / out_w) + 0.5) / vec2(out_w, out_h);
    gl_Position = vec4(q * 2.0 - 1.0, 0.0, 1.0);
}
