#version 330 core
// Third pass of the compaction, a gather: one fragment per entry of a child's
// new list. Output slot q holds the source entry i with the smallest inclusive
// prefix P(i) > q (the (q+1)-th entry that goes to the child), found by binary
// search over the prefix texture (row-major, non-decreasing), and carries its
// global index. With WITH_RAYS (the rays of a child that will be a leaf) it also
// writes the ray's data into the leaf-local textures the ray-disc kernel reads
// (with LOCAL_ENERGY, its power too). Defines: WITH_RAYS, LOCAL_ENERGY, GROUPS.
uniform sampler2D pre;        // inclusive prefixes of the child's set (4 children per texture)
uniform int chan;             // the child's channel in it
uniform isampler2D list;      // the source list
uniform int list_w;           // a power of two
uniform int list_shift;       // log2(list_w)
uniform int n_src;
uniform int out_w;
uniform int count;
layout(location = 0) out int idx;
#ifdef WITH_RAYS
uniform sampler2D ray_o;      // entry point + t_end
uniform sampler2D ray_d;      // direction + t_lo
uniform int data_w;
uniform int data_shift;
layout(location = 1) out vec4 o_out;
layout(location = 2) out vec4 d_out;
#if LOCAL_ENERGY
uniform sampler2D energy[GROUPS];
layout(location = 3) out vec4 e_out[GROUPS];
// @include sampler_index.glsl
vec4 energy_at(int g, ivec2 q) { FETCH_ANY(energy, GROUPS, g, q) return vec4(0.0); }
#endif
#endif

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    int q = p.y * out_w + p.x;
    if (q >= count) {
        idx = -1;
#ifdef WITH_RAYS
        o_out = vec4(0.0, 0.0, 0.0, -1.0);   // past the list: an empty parameter range
        d_out = vec4(0.0);
#if LOCAL_ENERGY
        for (int g = 0; g < GROUPS; ++g) e_out[g] = vec4(0.0);
#endif
#endif
        return;
    }
    float target = float(q) + 0.5;
    int lo = 0;
    int hi = n_src - 1;
    while (lo < hi) {
        int m = (lo + hi) >> 1;
        if (texelFetch(pre, ivec2(m & (list_w - 1), m >> list_shift), 0)[chan] > target) hi = m;
        else lo = m + 1;
    }
    idx = texelFetch(list, ivec2(lo & (list_w - 1), lo >> list_shift), 0).r;
#ifdef WITH_RAYS
    ivec2 r = ivec2(idx & (data_w - 1), idx >> data_shift);
    o_out = texelFetch(ray_o, r, 0);
    d_out = texelFetch(ray_d, r, 0);
#if LOCAL_ENERGY
    for (int g = 0; g < GROUPS; ++g) e_out[g] = energy_at(g, r);
#endif
#endif
}
