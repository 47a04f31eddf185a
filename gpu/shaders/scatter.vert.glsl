#version 430
// Scatter: one point per (leaf disc, slice); it lands on the disc's texel of the
// global result texture, where additive blending sums it. Defines: GROUPS.
uniform isampler2D disc_list;
uniform int disc_w;
uniform int disc_h;
uniform int dlist_w;          // the disc list texture's width (a power of two) and its log2
uniform int dlist_shift;
uniform int n_discs;
uniform sampler2D partial[GROUPS];
uniform int out_w;
uniform int out_h;
flat out vec4 v_flux[GROUPS];

void main() {
    int k = gl_VertexID % n_discs;
    int s = gl_VertexID / n_discs;
    ivec2 dp = ivec2(k % disc_w, k / disc_w);
    int j = texelFetch(disc_list, ivec2(k & (dlist_w - 1), k >> dlist_shift), 0).r;
    for (int g = 0; g < GROUPS; ++g) v_flux[g] = texelFetch(partial[g], ivec2(dp.x, dp.y + s * disc_h), 0);
    vec2 q = (vec2(j % out_w, j / out_w) + 0.5) / vec2(out_w, out_h);
    gl_PointSize = 1.0;
    gl_Position = vec4(q * 2.0 - 1.0, 0.0, 1.0);
}
