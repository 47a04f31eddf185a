#version 330 core
// A leaf's rays, copied into leaf-local textures in the order of its ray list
// (one fragment per entry), so the ray-disc kernel reads them at consecutive
// texels with no index indirection in its inner loop (with LOCAL_ENERGY, their
// power too). Defines: LOCAL_ENERGY, GROUPS.
uniform isampler2D list;
uniform int list_w;
uniform int count;
uniform int data_w;
uniform int data_shift;
uniform sampler2D ray_o;      // entry point + t_end
uniform sampler2D ray_d;      // direction + t_lo
layout(location = 0) out vec4 o_out;
layout(location = 1) out vec4 d_out;
#if LOCAL_ENERGY
uniform sampler2D energy[GROUPS];
layout(location = 2) out vec4 e_out[GROUPS];
// @include sampler_index.glsl
vec4 energy_at(int g, ivec2 q) { FETCH_ANY(energy, GROUPS, g, q) return vec4(0.0); }
#endif

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    o_out = vec4(0.0, 0.0, 0.0, -1.0);   // past the list: an empty parameter range
    d_out = vec4(0.0, 0.0, 0.0, 0.0);
#if LOCAL_ENERGY
    for (int g = 0; g < GROUPS; ++g) e_out[g] = vec4(0.0);
#endif
    if (p.y * list_w + p.x >= count) return;
    int i = texelFetch(list, p, 0).r;
    ivec2 q = ivec2(i & (data_w - 1), i >> data_shift);
    o_out = texelFetch(ray_o, q, 0);
    d_out = texelFetch(ray_d, q, 0);
#if LOCAL_ENERGY
    for (int g = 0; g < GROUPS; ++g) e_out[g] = energy_at(g, q);
#endif
}
