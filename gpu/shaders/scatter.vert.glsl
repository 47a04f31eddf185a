#version 330 core
// Scatter: one point per disc of a leaf chunk. It sums the disc's partial fluxes
// over the pass's slices (ray_disc.frag.glsl's layout: disc x + d * n_groups of
// the chunk is group x of output d, slice s at rows s * group_h + x / tile_w) and
// lands on the disc's texel of the global result texture, where additive
// blending adds the passes and leaves. Defines: GROUPS, DPF.
uniform isampler2D disc_list;
uniform int dlist_w;          // the disc list texture's width (a power of two) and its log2
uniform int dlist_shift;
uniform int disc0;
uniform int n_groups;
uniform int tile_w;
uniform int group_h;
uniform int n_slices;         // slices drawn by the pass
uniform sampler2D partial[GROUPS * DPF];
// @include sampler_index.glsl
vec4 partial_at(int i, ivec2 q) { FETCH_ANY(partial, GROUPS * DPF, i, q) return vec4(0.0); }
uniform int out_w;
uniform int out_h;
flat out vec4 v_flux[GROUPS];

void main() {
    int k = gl_VertexID;
    int d = k / n_groups;
    int gi = k - d * n_groups;
    ivec2 gp = ivec2(gi % tile_w, gi / tile_w);
    int j = texelFetch(disc_list, ivec2((disc0 + k) & (dlist_w - 1), (disc0 + k) >> dlist_shift), 0).r;
    for (int g = 0; g < GROUPS; ++g) v_flux[g] = vec4(0.0);
    // The sampler index must be dynamically uniform: loop over the outputs, read only this disc's.
    for (int dd = 0; dd < DPF; ++dd) {
        if (dd == d) {
            for (int s = 0; s < n_slices; ++s) {
                for (int g = 0; g < GROUPS; ++g)
                    v_flux[g] += partial_at(dd * GROUPS + g, ivec2(gp.x, gp.y + s * group_h));
            }
        }
    }
    vec2 q = (vec2(j % out_w, j / out_w) + 0.5) / vec2(out_w, out_h);
    gl_PointSize = 1.0;
    gl_Position = vec4(q * 2.0 - 1.0, 0.0, 1.0);
}
